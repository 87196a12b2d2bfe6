"""The RV controllers of docs/method.md §3 and §5: what every layer knows about each one without
building it (its name, table rows, networks, policy). Their factories are in
``endurl.experiments.protocol.controllers``; the table in docs/developing.md lists these entries.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

from endurl.sim.networks import BOTTLENECK, NETWORKS, RING

# the main-table cells an EnduRL RV supplies to its row (docs/method.md §7)
SAFETY_CELLS = ("ttc_worst_s", "drac_worst", "cav", "war")
EFFICIENCY_CELLS = ("fuel_mpg", "throughput_veh_per_h")


class TableRow(NamedTuple):
    """A row of the main table (docs/method.md §7): its key in table_values.csv and its name."""

    key: str
    name: str


@dataclass(frozen=True)
class Controller:
    """One RV controller. ``label`` names its own row (companion table, Table I); ``row`` is the
    main-table row it shares with others (None: its own) and ``cells`` the metrics it gives there
    (None: all). ``drives`` names the trained policy a hand-written filter drives (None: its own)."""

    name: str
    label: str
    envs: tuple[str, ...] = NETWORKS
    learned: bool = False
    drives: str | None = None
    platoon: bool = False  # EnduRL: above 5 % its RVs form a platoon of a leader and followers (§5)
    ring_rv_layout: str = "platoon"  # where its RVs start on the ring (endurl.envs.scenario.ring_rv_slots)
    row: TableRow | None = None
    cells: tuple[str, ...] | None = None

    @property
    def policy(self) -> str:
        """The trained policy it drives (its own name for a classic or a trainable controller)."""
        return self.drives or self.name

    @property
    def trainable(self) -> bool:
        return self.learned and self.drives is None

    @property
    def table_row(self) -> TableRow:
        return self.row or TableRow(self.name, self.label)


RL_ROW = TableRow("rl", "RL+L / RL+G")  # RL+L (ring) and RL+G (bottleneck) share a row
ENDURL_ROW = TableRow("endurl", "EnduRL")

CONTROLLERS: dict[str, Controller] = {c.name: c for c in (
    Controller("idm", "IDM"),  # no RV controller: the RV slots drive by IDM
    Controller("fs", "FS"),
    Controller("piws", "PIwS"),
    Controller("bcm", "BCM"),
    Controller("lacc", "LACC"),
    Controller("endurl_safety", "EnduRL safety+stability", learned=True, platoon=True, row=ENDURL_ROW,
               cells=SAFETY_CELLS),
    Controller("endurl_efficiency", "EnduRL efficiency", learned=True, platoon=True, row=ENDURL_ROW,
               cells=EFFICIENCY_CELLS),
    # Wu et al. evaluate RL+L with its RVs spread evenly over the ring
    Controller("rl_local", "RL+L", envs=(RING,), learned=True, ring_rv_layout="spread", row=RL_ROW),
    Controller("rl_global", "RL+G", envs=(BOTTLENECK,), learned=True, row=RL_ROW),
    # the ring safety leader under the safe-approach bound (drivers.base.safe_approach): its own row
    Controller("endurl_safety_shielded", "EnduRL safety + safe-approach bound", envs=(RING,), learned=True,
               drives="endurl_safety", platoon=True,
               row=TableRow("endurl_shielded", "EnduRL + safe-approach bound"), cells=SAFETY_CELLS),
)}

CONTROLLER_NAMES = tuple(CONTROLLERS)
CLASSIC_CONTROLLERS = tuple(n for n, c in CONTROLLERS.items() if not c.learned)
LEARNED_CONTROLLERS = tuple(n for n, c in CONTROLLERS.items() if c.learned)
TRAINABLE_CONTROLLERS = tuple(n for n, c in CONTROLLERS.items() if c.trainable)
PLATOON_CONTROLLERS = tuple(n for n, c in CONTROLLERS.items() if c.platoon)


def controller_envs(name: str) -> tuple[str, ...]:
    """The networks controller ``name`` runs on (docs/method.md §3)."""
    c = CONTROLLERS.get(name)
    return c.envs if c is not None else NETWORKS


def policy_of(name: str) -> str:
    """The trained policy controller ``name`` drives (``name`` itself unless it is a filter)."""
    c = CONTROLLERS.get(name)
    return c.policy if c is not None else name
