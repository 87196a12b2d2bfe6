"""A sweep's plan as text (``jobs/launch.py --dry-run``): stages, trial counts and how many an
earlier run finished, resources, the SUMO runs and PPO env steps it makes (:func:`describe_plan`)."""
from __future__ import annotations

from endurl.experiments.sweeps.plan import StagePlan, Trial
from endurl.experiments.sweeps.schema import Sweep, SweepError


def _breakdown(trials: list[Trial]) -> list[str]:
    """``ring (density 84.615): idm 20, fs 20`` — trial counts per environment and controller."""
    by: dict[str, dict] = {}
    for t in trials:
        env = t.tags.get("env", "-")
        entry = by.setdefault(env, {"levels": {}, "counts": {}})
        for kind in ("density", "inflow"):
            if kind in t.tags:
                entry["levels"].setdefault(kind, []).append(float(t.tags[kind])) \
                    if float(t.tags[kind]) not in entry["levels"].get(kind, []) else None
        what = t.tags.get("controller", "runs")
        entry["counts"][what] = entry["counts"].get(what, 0) + 1
    lines = []
    for env, entry in by.items():
        levels = ""
        for kind, values in entry["levels"].items():
            unit = "veh/km" if kind == "density" else "veh/h"
            levels = (f" ({kind} {', '.join(f'{v:g}' for v in values)} {unit})" if len(values) <= 3 else
                      f" ({len(values)} {kind} levels, {min(values):g}–{max(values):g} {unit})")
        lines.append(f"{env}{levels}: " + ", ".join(f"{k} {v}" for k, v in entry["counts"].items()))
    return lines


def simulation_runs(plan: list[StagePlan]) -> dict[str, int]:
    """SUMO runs the plan makes, by kind (the paper's "1500+ simulation runs", docs/method.md §7):
    one per CSC collection and evaluation trial; per stabilisation trial up to one per RV count
    searched (one for IDM); per trained policy up to ``iterations × batch / horizon`` PPO training
    episodes (each a full SUMO run), counted once per distinct policy (RL+L at any rate is the
    one-RV policy)."""
    out = {"csc_collection": 0, "evaluation": 0, "stabilisation_min": 0, "stabilisation_max": 0,
           "training_episodes": sum(s.iterations * s.train_batch_size // s.horizon_steps
                                    for s in _trained_policies(plan))}
    for sp in plan:
        if sp.status in ("absent", "disabled") or sp.name in ("report", "train"):
            continue
        for ph in sp.phases:
            for t in ph.trials:
                p = t.params
                if sp.name == "csc" and ph.name == "collect":
                    out["csc_collection"] += 1
                elif sp.name == "evaluate":
                    out["evaluation"] += 1
                elif sp.name == "stability":
                    out["stabilisation_min"] += 1
                    out["stabilisation_max"] += 1 if p["controller"] == "idm" else p["rvs_to"] - p["rvs_from"] + 1
    return out


def _trained_policies(plan: list[StagePlan]) -> list:
    """The distinct policies (:class:`endurl.rl.config.TrainSpec`, one per policy key) the plan's
    train stage trains; several trials may share one (RL+L at any rate is the one-RV policy)."""
    from endurl.rl.config import TrainSpec

    specs: dict[str, TrainSpec] = {}
    for sp in plan:
        if sp.name != "train" or sp.status in ("absent", "disabled"):
            continue
        for t in (t for ph in sp.phases for t in ph.trials):
            p = t.params
            spec = TrainSpec(controller=p["policy"], env=p["env"], penetration=p["penetration"],
                             iterations=p["iterations"], seed=p["seed"],
                             **{k: p[k] for k in ("train_batch_size",) if k in p})
            specs[spec.key()] = spec
    return list(specs.values())


def training_env_steps(plan: list[StagePlan]) -> dict[str, int]:
    """PPO env steps the plan's train stage asks for, by role (each distinct policy once; a
    follower's 5 % leader is one of the plan's leaders or trained with it, and not counted again)."""
    out: dict[str, int] = {}
    for spec in _trained_policies(plan):
        out[spec.role] = out.get(spec.role, 0) + spec.iterations * spec.train_batch_size
    return out


def _training_line(steps: dict[str, int]) -> str:
    from endurl.rl.bench import MEASURED_TRAINING_STEPS_PER_S as rate

    core_h = sum(n / rate[role] for role, n in steps.items()) / 3600.0
    parts = ", ".join(f"{role} {n / 1e6:.2f} M at {rate[role]:g}/s" for role, n in steps.items())
    return (f"  PPO training: {sum(steps.values()) / 1e6:.2f} M env steps ({parts}: the env steps/s of one training "
            f"trial measured on a 2-core machine beside a second trial) ≈ {core_h:,.1f} core-hours")


def _span(lo: int, hi: int) -> str:
    return f"{lo:,}" if lo == hi else f"{lo:,}–{hi:,}"


def _runs_line(runs: dict[str, int]) -> str:
    lo = runs["csc_collection"] + runs["evaluation"] + runs["stabilisation_min"]
    hi = runs["csc_collection"] + runs["evaluation"] + runs["stabilisation_max"]
    ep = runs["training_episodes"]
    return (f"  simulation runs: CSC collection {runs['csc_collection']} + evaluation {runs['evaluation']} + "
            f"stabilisation {_span(runs['stabilisation_min'], runs['stabilisation_max'])} (RV counts searched) = "
            f"{_span(lo, hi)}; PPO training episodes {ep:,} → {_span(lo + ep, hi + ep)} in all")


def describe_plan(sweep: Sweep, plan: list[StagePlan], done: set[str], cpus: float | None,
                  address: str | None) -> str:
    """Stages, trial counts (and how many an earlier run already finished) and resources."""
    lines = [f"sweep {sweep.name}: {sweep.description}".rstrip(": ")]
    total = 0
    for sp in plan:
        n = len(sp.trials)
        if sp.status == "absent":
            lines.append(f"  {sp.name:<10} absent")
            continue
        if sp.status == "disabled":
            lines.append(f"  {sp.name:<10} skipped (enabled: false){f', would be {n} trials' if n else ''}")
            continue
        if sp.name == "report":
            lines.append(f"  {sp.name:<10} runs after the trials: runs.csv, table.md/csv, stabilization.md, figures")
            continue
        finished = sum(t.key in done for t in sp.trials)
        status = "" if sp.status == "run" else f"  NOT AVAILABLE: {sp.note}"
        lines.append(f"  {sp.name:<10} {n} trials ({finished} done, {n - finished} to run){status}")
        for ph in sp.phases:
            lines.append(f"      {ph.name:<10} {len(ph.trials):>4} trials")
            lines += [f"          {line}" for line in _breakdown(ph.trials)]
        total += n - finished
    where = f"Ray cluster at {address}" if address else "local Ray"
    per = sweep.ray.cpus_per_trial
    conc = sweep.ray.max_concurrent_trials or (max(1, int(cpus // per)) if cpus else None)
    lines.append(f"  {total} trials to run on {where}, {per:g} CPU each, "
                 f"{conc if conc else 'as many as the cluster has CPUs'} at a time"
                 + (f" ({cpus:g} CPUs)" if cpus and not address else ""))
    runs = simulation_runs(plan)
    if any(runs.values()):
        lines.append(_runs_line(runs))
    steps = training_env_steps(plan)
    if steps:
        lines.append(_training_line(steps))
    blocked = [sp for sp in plan if sp.status == "unavailable"]
    if blocked:
        lines.append("  this sweep cannot start yet: " + "; ".join(f"stages.{sp.name}: {sp.note}" for sp in blocked))
    return "\n".join(lines)


def unavailable_error(plan: list[StagePlan], source: str) -> SweepError | None:
    blocked = [sp for sp in plan if sp.status == "unavailable"]
    if not blocked:
        return None
    sp = blocked[0]
    return SweepError(f"{source}: stages.{sp.name}: {sp.note}; set stages.{sp.name}.enabled: false to skip it")
