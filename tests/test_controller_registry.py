"""The one controller registry (endurl.drivers.registry): the docs' table, the sweep schema, the
factories and the report's rows all follow it. No SUMO, no Ray."""
from __future__ import annotations

import re
import subprocess
import sys
import typing

from conftest import ROOT

from endurl.drivers.registry import CONTROLLER_NAMES, CONTROLLERS, TRAINABLE_CONTROLLERS
from endurl.experiments.protocol.controllers import FACTORIES, controller_names
from endurl.experiments.reports import tables as reports
from endurl.experiments.sweeps import schema
from endurl.sim.networks import NETWORKS


def doc_table() -> dict[str, tuple[str, tuple[str, ...], str]]:
    """docs/developing.md's controller table: name → (row label, networks, learned)."""
    rows = {}
    for line in (ROOT / "docs" / "developing.md").read_text().splitlines():
        m = re.fullmatch(r"\| `(\w+)` \| (.+?) \| (.+?) \| (.+?) \|", line.strip())
        if m:
            rows[m[1]] = (m[2], tuple(e.strip() for e in m[3].split(",")), m[4])
    return rows


def test_the_docs_table_lists_exactly_the_registry():
    expected = {c.name: (c.label, c.envs, f"drives `{c.drives}`" if c.drives else "yes" if c.learned else "no")
                for c in CONTROLLERS.values()}
    assert doc_table() == expected


def test_schema_factories_and_cli_follow_the_registry():
    assert typing.get_args(schema.ControllerName) == CONTROLLER_NAMES
    assert typing.get_args(schema.TrainableName) == TRAINABLE_CONTROLLERS
    assert typing.get_args(schema.EnvName) == NETWORKS
    assert set(FACTORIES) == set(CONTROLLERS) and controller_names() == CONTROLLER_NAMES
    assert schema.StabilityStage().controllers == ["idm", "fs", "piws", "bcm", "lacc"]


def test_report_rows_keep_the_paper_layout():
    assert tuple(reports.ROW_NAMES) == ("idm", "fs", "piws", "bcm", "lacc", "rl", "endurl", "endurl_shielded")
    assert reports.ROW_NAMES["rl"] == "RL+L / RL+G"
    assert tuple(reports.ROW_OF) == ("idm", "fs", "piws", "bcm", "lacc", "rl_local", "rl_global", "endurl_safety",
                                     "endurl_efficiency", "endurl_safety_shielded")
    assert reports.ROW_OF["endurl_efficiency"] == ("endurl", ("fuel_mpg", "throughput_veh_per_h"))
    assert reports.TABLE_I_ORDER[5:] == ("endurl_safety", "endurl_safety_shielded", "endurl_efficiency", "rl_local",
                                         "rl_global")


def test_the_schema_stays_light():
    """Validating a sweep imports no Ray, torch or SUMO (the registry lives in drivers/)."""
    code = ("import sys, endurl.experiments.sweeps.loading; "
            "print(sorted(m for m in ('ray', 'torch', 'libsumo', 'traci', 'mlflow') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT,
                         env={"PYTHONPATH": str(ROOT), "PATH": ""})
    assert out.stdout.strip() == "[]"
