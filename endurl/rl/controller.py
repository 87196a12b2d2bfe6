"""Learned policies as :class:`endurl.drivers.base.RVController` s, so the evaluation protocol
(``endurl.experiments.protocol.run.evaluate``) runs them like the classic controllers.

- ``endurl_safety`` / ``endurl_efficiency`` in the ring: the RVs form one platoon (docs/method.md §1.1);
  its leader acts with the 5 % leader policy on its 9-number observation (CSC included), the
  followers with the shared follower policy (docs/method.md §5). With one RV (5 %) only the leader
  policy is needed. RVs outside the platoon (none in the ring) act with the leader policy on
  their own observation, as the dispersed RVs of the bottleneck do with theirs.
- ``rl_local`` (RL+L): every RV acts with the one-RV policy on its local observation (docs/method.md §3;
  the ring spreads RL+L's RVs evenly, ``endurl.drivers.registry``).
- ``endurl_*`` in the bottleneck: every (dispersed) RV acts with the shared bottleneck policy on
  its own 9-number observation, the CSC with the bottleneck's thresholds.
- ``rl_global`` (RL+G, bottleneck): one policy sees the road by cells and changes each controlled
  cell's desired speed every step; the RVs there drive the IDM at that speed
  (:class:`endurl.envs.adapters.DesiredSpeedCells`).

Observations and commands are those of the training envs: the role adapters of
:mod:`endurl.envs.adapters` (the policy's normalised output mapped onto the action space once).

The ``policy`` option names the trained policy on disk: a policy directory (``policy.json``
inside, :mod:`endurl.rl.policy`), a sweep trial directory holding one (``<trial>/policy``), or
``train:<controller>`` — the policies the sweep's ``train`` stage produced, looked up among the
trial directories in ``trials_dir``: the 5 % leader and, for platoons, the follower policy of
the lowest penetration above 5 %; in the bottleneck the policy trained at the penetration nearest
the evaluated one; with ``train_seed``, those trained under that seed (else the lowest).
``csc`` (a ``csc_state.pt`` path) overrides the CSC the policy was trained with. A policy or CSC in an MLflow store (an MLflow run id, ``models:/NAME@ALIAS`` or
``models:/NAME/VERSION``, docs/sweeps.md "Model registry"; ``tracking_uri`` names the store) is
fetched to local files by :mod:`endurl.experiments.tracking.fetch` first, which the controller
factories of :mod:`endurl.experiments.protocol.controllers` do. ``policy_forward`` (``torch``,
the default, or ``numpy``) is the actor's forward pass (:class:`endurl.rl.policy.LoadedPolicy`).

``endurl_safety_shielded`` drives the ``endurl_safety`` policy with its leader's actions under
the hand-written safe-approach bound (:func:`endurl.drivers.base.safe_approach`): a row of its
own in the tables, never the policy's.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from endurl.drivers.base import RVInputs, safe_approach
from endurl.drivers.registry import CONTROLLERS, LEARNED_CONTROLLERS
from endurl.envs.adapters import DesiredSpeedCells, DispersedAdapter, FollowerAdapter, LeaderAdapter, LocalAdapter
from endurl.envs.observations import platoon_order
from endurl.rl.policy import (
    ACTOR_FILE,
    CHECKPOINT_DIR,
    POLICY_FILE,
    LoadedPolicy,
    load_policy,
    read_policy_info,
)

BOTTLENECK_ROLES = ("dispersed", "global")
OPTIONS = ("policy", "trials_dir", "csc", "tracking_uri", "policy_forward", "train_seed")
_RUN_ID = re.compile(r"^[0-9a-f]{32}$")  # an MLflow run id (fetched by endurl.experiments.tracking.fetch)


def _policy_dir(path: Path) -> Path | None:
    """``path`` itself, or the ``policy`` directory of a training output / trial directory: the
    first holding ``policy.json`` with its actor or checkpoint, else the first holding
    ``policy.json`` (read_policy_info then names the file it lacks)."""
    candidates = [d for d in (path, path / "policy") if (d / POLICY_FILE).is_file()]
    for d in candidates:
        if (d / ACTOR_FILE).is_file() or (d / CHECKPOINT_DIR).is_dir():
            return d
    return candidates[0] if candidates else None


def _from_trials(controller: str, env_name: str, trials_dir: Path, penetration: float | None = None,
                 train_seed: int | None = None) -> dict[str, Path]:
    """The policies of the sweep's train trials ``train-<env>-<controller>-p<pct>[-t<seed>]-<hash>``:
    those trained under ``train_seed`` when given, else the lowest training seed."""
    import json

    def rank(role: str, p: float, seed: int) -> tuple[float, int]:  # lower is preferred
        if role in BOTTLENECK_ROLES and penetration is not None:
            return abs(p - penetration) + 1e-9 * p, seed
        return p, seed

    found: dict[str, tuple[float, Path]] = {}
    for d in sorted(Path(trials_dir).glob(f"train-{env_name}-{controller}-p*")):
        pdir = _policy_dir(d)
        record = d / "record.json"
        if pdir is None or (record.is_file() and json.loads(record.read_text()).get("status") != "finished"):
            continue
        meta = json.loads((pdir / POLICY_FILE).read_text())
        role, p, seed = meta["role"], float(meta["penetration"]), int(meta.get("spec", {}).get("seed", 0))
        if train_seed is not None and seed != train_seed:
            continue
        r = rank(role, p, seed)
        if role not in found or r < found[role][0] or (r == found[role][0] and d.stat().st_mtime > found[role][1].stat().st_mtime):
            found[role] = (r, pdir)
    return {role: path for role, (_, path) in found.items()}


def resolve_policies(controller: str, env_name: str, policy, trials_dir=None,
                     penetration: float | None = None, train_seed: int | None = None) -> dict[str, Path]:
    """``{"leader"|"follower"|"local": policy directory}`` for ``policy`` (see the module doc)."""
    if policy is None or (isinstance(policy, str) and not policy.strip()):
        raise ValueError(f"policy: controller {controller!r} needs a trained policy (a policy directory, an MLflow "
                         f"run id, or train:{controller} in a sweep)")
    text = str(policy)
    if text.startswith("train:"):
        wanted = text.split(":", 1)[1]
        if wanted != controller:
            raise ValueError(f"policy: {text!r} names another controller than {controller!r}")
        if trials_dir is None:
            raise ValueError(f"trials_dir: {text!r} is resolved among a sweep's trial directories; give trials_dir")
        out = _from_trials(controller, env_name, Path(trials_dir), penetration, train_seed)
        if not out:
            seed = "" if train_seed is None else f" under training seed {train_seed}"
            raise ValueError(f"policy: no finished train trial of {controller} on the {env_name}{seed} in {trials_dir}")
        return out
    path = Path(text)
    if text.startswith("models:/") or (not path.exists() and _RUN_ID.match(text)):
        raise ValueError(f"policy: {text} is in an MLflow store: fetch it to a directory first "
                         f"(endurl.experiments.tracking.fetch.local_policy)")
    pdir = _policy_dir(path) if path.exists() else None
    if pdir is None:
        raise ValueError(f"policy: {text} is neither a policy directory, a trial directory with one, nor an MLflow run id")
    info = read_policy_info(pdir)
    if info.meta["controller"] != controller:
        raise ValueError(f"policy: {pdir} holds a {info.meta['controller']} policy, not {controller}")
    out = {info.role: pdir}
    if info.role == "follower" and info.meta.get("leader"):
        out["leader"] = (pdir / info.meta["leader"]).resolve()  # "leader" inside, or a sibling (policies/)
    return out


class LearnedRVController:
    """A trained policy (or the leader + follower pair of a platoon) driving the RVs, through the
    role adapters the training envs use (:mod:`endurl.envs.adapters`)."""

    def __init__(self, name: str, policies: dict[str, Path], ring_length_m: float | None, csc=None,
                 env_name: str = "ring", forward: str = "torch") -> None:
        if name not in LEARNED_CONTROLLERS:
            raise ValueError(f"controller: {name!r} is not a learned controller ({', '.join(LEARNED_CONTROLLERS)})")
        self.name = name
        self.env_name = env_name
        self.ring_length_m = ring_length_m
        self.policy_dirs = dict(policies)
        loaded = {role: load_policy(path, forward=forward) for role, path in policies.items()}
        self.local: LoadedPolicy | None = loaded.get("local")
        # the ring's 5 % leader, or the bottleneck's shared policy of the dispersed RVs
        self.leader: LoadedPolicy | None = loaded.get("leader") or loaded.get("dispersed")
        self.follower: LoadedPolicy | None = loaded.get("follower")
        # the shielded controller: the leader's actions under the safe-approach bound (drivers/base.py)
        self.leader_safe_approach = CONTROLLERS[name].drives is not None and self.leader is not None
        if name == "rl_local" and self.local is None:
            raise ValueError("policy: rl_local needs its one-RV (local) policy")
        if name != "rl_local" and self.leader is None:
            raise ValueError(f"policy: {name} needs the 5 % leader (ring) or the dispersed-RV (bottleneck) policy "
                             f"(none among {sorted(policies)})")
        if csc is None and self.leader is not None:  # the CSC the policy was trained with
            meta = self.leader.info.meta
            csc = self.leader.info.path / meta["csc_file"] if meta.get("csc_file") else meta.get("csc")
        self.adapters: dict = {}
        if name == "rl_local":
            self.adapters["local"] = LocalAdapter()
        else:
            self.adapters["leader"] = (LeaderAdapter(csc, ring_length_m) if env_name == "ring"
                                       else DispersedAdapter(csc))
            if env_name == "ring":
                self.adapters["follower"] = FollowerAdapter(ring_length_m)
        self.policies = {"local": self.local, "leader": self.leader, "follower": self.follower}
        self.stage_source = self.adapters["leader"].stage_source if "leader" in self.adapters else None
        self.csc_source = self.stage_source.name if self.stage_source is not None else None

    def reset(self) -> None:
        """Stateless: nothing to forget."""

    def observe(self, rv: RVInputs) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Per role, ``(positions in rv.ids, observations)`` of the RVs it drives: with RL+L every
        RV; else a platoon's followers (ring) and every other RV on the leader policy."""
        state = rv.state
        if state is None:
            raise RuntimeError(f"{self.name}: needs the full step state (RVInputs.state), e.g. from Scenario.rv_inputs()")
        idx = np.fromiter((state.index[v] for v in rv.ids), np.int64, rv.n)
        if self.name == "rl_local":
            return {"local": (np.arange(rv.n), self.adapters["local"].observe(state, idx))}
        out = {}
        slot = {int(i): k for k, i in enumerate(idx)}
        members = platoon_order(state) if self.env_name == "ring" else np.zeros(0, dtype=np.int64)
        in_platoon = set(members[1:].tolist())
        alone = np.array([i for i in idx if int(i) not in in_platoon], dtype=np.int64)
        if len(alone):
            leader = self.adapters["leader"]
            out["leader"] = (np.array([slot[int(i)] for i in alone], dtype=np.int64),
                             leader.observe(state, alone, leader.stages(state, alone)))
        if len(members) > 1:
            if self.follower is None:
                raise RuntimeError(f"{self.name}: a platoon of {len(members)} RVs needs the follower policy; only the "
                                   f"5 % leader policy was given ({self.policy_dirs.get('leader')})")
            out["follower"] = (np.array([slot[int(i)] for i in members[1:]], dtype=np.int64),
                               self.adapters["follower"].observe(state, members))
        return out

    def accelerations(self, rv: RVInputs) -> np.ndarray:
        out = np.zeros(rv.n)
        for role, (slots, obs) in self.observe(rv).items():
            a = self.adapters[role].accelerations(self.policies[role].normalized_actions(obs))
            if role == "leader" and self.leader_safe_approach:
                a = safe_approach(a, rv.speed[slots], rv.gap[slots], rv.leader_speed[slots])
            out[slots] = a
        return out


class GlobalSpeedController:
    """RL+G at run time (docs/method.md §3): the global policy's desired-speed changes per cell, applied
    each step; RVs in controlled cells drive the IDM at their cell's desired speed."""

    name = "rl_global"

    def __init__(self, policy_dir: Path, network, forward: str = "torch") -> None:
        self.policy_dirs = {"global": policy_dir}
        self.policy = load_policy(policy_dir, forward=forward)
        # the action space it was trained on (policies from before the option: FLOW's)
        self.cells = DesiredSpeedCells(network, self.policy.info.meta.get("spec", {}).get("global_action", "flow"))
        if self.policy.obs_size != self.cells.obs_size:
            raise ValueError(f"policy: {policy_dir} observes {self.policy.obs_size} numbers, the bottleneck's cells "
                             f"{self.cells.obs_size}")
        self.csc_source = None
        self.reset()

    def reset(self) -> None:
        self.cells.reset()
        self._seen: set[str] = set()

    def accelerations(self, rv: RVInputs) -> np.ndarray:
        state = rv.state
        if state is None:
            raise RuntimeError("rl_global: needs the full step state (RVInputs.state), e.g. from Scenario.rv_inputs()")
        ids = set(state.ids)
        if self._seen:  # vehicles only leave at the end of the road (no teleports)
            self.cells.record_outflow(len(self._seen - ids))
        self._seen = ids
        output = self.policy.normalized_actions(self.cells.observe(state)[None, :])[0]
        self.cells.apply(self.cells.from_policy(output))
        idx = np.fromiter((state.index[v] for v in rv.ids), np.int64, rv.n)
        return self.cells.rv_accelerations(state, idx)


def check_learned_options(name: str, env_name: str, options) -> None:
    """``ValueError`` for an option learned controller ``name`` does not take, or a network it
    does not drive (docs/method.md §3), before anything is read."""
    unknown = [k for k in options if k not in OPTIONS]
    if unknown:
        raise ValueError(f"{unknown[0]}: unknown option for controller {name!r} (choose from {', '.join(OPTIONS)})")
    allowed = CONTROLLERS[name].envs
    if env_name not in allowed:
        raise ValueError(f"env: {name} runs in the {' / '.join(allowed)} only (docs/method.md §3), got {env_name!r}")


def make_learned_controller(name: str, env_name: str, network, **options) -> LearnedRVController:
    """Registry factory of the learned controllers (``endurl.experiments.protocol.controllers``),
    from local files: ``policy`` and ``csc`` as the module doc says."""
    check_learned_options(name, env_name, options)
    entry = CONTROLLERS[name]
    forward = options.get("policy_forward", "torch")  # checked where it is used: LoadedPolicy
    policies = resolve_policies(entry.policy, env_name, options.get("policy"), options.get("trials_dir"),
                                getattr(network, "penetration", None), options.get("train_seed"))
    if name == "rl_global":
        if "global" not in policies:
            raise ValueError(f"policy: rl_global needs its global policy (got {sorted(policies)})")
        return GlobalSpeedController(policies["global"], network, forward=forward)
    return LearnedRVController(name, policies, getattr(network, "length_m", None), csc=options.get("csc"),
                               env_name=env_name, forward=forward)
