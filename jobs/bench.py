#!/usr/bin/env python
"""Steps per second of the simulation core, all measured in this run on this machine.

(a) raw SUMO stepping with SUMO's own car-following, (b) this platform (Python IDM control
through libsumo), (c) the same Python control through TraCI with per-vehicle subscriptions
(the FLOW stack the paper ran on). Ring: 22 cars, dt 0.1. Bottleneck: 3600 veh/h, dt 0.5,
measured after the road has filled. Each measurement runs in a fresh process.

    python jobs/bench.py            # readable table
    python jobs/bench.py --json     # one JSON object
    python jobs/bench.py --training 120   # + PPO training throughput of the ring leader (endurl.rl.bench)
    python jobs/bench.py --training --env ring bottleneck --json   # + the bottleneck's RVs (120 s each)
    python jobs/bench.py --evaluation --json   # evaluation runs per hour of a small sweep, seconds per run split
    python jobs/bench.py --evaluation --code ../old-checkout   # the same grid on another checkout's launcher
"""
from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing as mp
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SCENARIOS = {
    # name: (warm-up steps before timing, timed steps for libsumo modes, timed steps for traci)
    # few timed steps in the bottleneck: SUMO's own car-following soon drives a different
    # traffic state (fewer vehicles) than the IDM, and the comparison is of the same state
    "ring": (500, 20000, 2000),
    "bottleneck": (700, 200, 100),
}


def _network(name: str):
    from endurl.sim.networks import BottleneckNetwork, RingNetwork

    return RingNetwork() if name == "ring" else BottleneckNetwork()  # the paper's (docs/method.md §1)


def _measure(name: str, mode: str, queue) -> None:
    """One timing in this (fresh) process; puts steps/s on ``queue``. Whatever the libraries print
    (TraCI's " Retrying in 1 seconds" while SUMO starts) goes to stderr, so that ``--json``
    prints one JSON object."""
    with contextlib.redirect_stdout(sys.stderr):
        _time_scenario(name, mode, queue)


def _time_scenario(name: str, mode: str, queue) -> None:
    from endurl.envs.scenario import Scenario

    fill, steps, traci_steps = SCENARIOS[name]
    backend = "traci" if mode == "traci" else "libsumo"
    scenario = Scenario(_network(name), 0.0, seed=0, backend=backend)
    try:
        scenario.reset()
        for _ in range(fill):  # every mode starts timing from the same filled traffic state
            scenario.step()
        if mode == "raw":
            sumo = scenario.session.sumo
            for vid in scenario.state.ids:  # hand every vehicle back to SUMO's car-following
                sumo.vehicle.setSpeed(vid, -1)
            t0 = time.perf_counter()
            for _ in range(steps):
                sumo.simulationStep()
            rate = steps / (time.perf_counter() - t0)
        else:
            n = traci_steps if mode == "traci" else steps
            t0 = time.perf_counter()
            for _ in range(n):
                scenario.step()
            rate = n / (time.perf_counter() - t0)
        queue.put(rate)
    finally:
        scenario.close()


def measure(name: str, mode: str) -> float:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_measure, args=(name, mode, q))
    p.start()
    rate = q.get(timeout=900)
    p.join()
    return rate


def bench_core() -> dict:
    out = {}
    for name in SCENARIOS:
        raw = measure(name, "raw")
        platform = measure(name, "platform")
        traci = measure(name, "traci")
        out[name] = {
            "raw_steps_per_s": round(raw, 1),
            "platform_steps_per_s": round(platform, 1),
            "traci_steps_per_s": round(traci, 1),
            "vs_raw": round(platform / raw, 3),
            "vs_traci": round(platform / traci, 2),
        }
    return out


TRAINING_KEYS = {"ring": "ring_leader_training", "bottleneck": "bottleneck_training"}


def _training(seconds: float, env: str, part: str, queue) -> None:
    from endurl.rl.bench import bench_bottleneck_env, bench_training, profile_env_step

    with contextlib.redirect_stdout(sys.stderr):  # as in _measure: stdout is the JSON's
        if part == "env_only":
            queue.put(bench_bottleneck_env(seconds))
            return
        profile = {"env_step_profile": profile_env_step()} if env == "ring" else {}
        queue.put({**profile, **bench_training(seconds, env=env, sampler=part)})


def _in_fresh_process(seconds: float, env: str, part: str) -> dict:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_training, args=(seconds, env, part, q))
    p.start()
    out = q.get(timeout=seconds + 900)
    p.join()
    return out


def bench_rl_training(seconds: float, env: str = "ring") -> dict:
    """PPO training env steps/s of the ring leader, or of the bottleneck's RVs, each measurement in
    a fresh process. The bottleneck's: the fleet runner (``env_steps_per_s``), RLlib's multi-agent
    runner on the same recipe (``multi_agent_env_steps_per_s``) and the env alone with zero actions
    in one process (``env_only_steps_per_s``), with the fleet's ratios to both."""
    out = _in_fresh_process(seconds, env, "fleet")
    if env == "bottleneck":
        multi = _in_fresh_process(seconds, env, "multi_agent")
        alone = _in_fresh_process(seconds, env, "env_only")
        out.update(multi_agent_env_steps_per_s=multi["env_steps_per_s"],
                   multi_agent_learn_s_per_iteration=multi["learn_s_per_iteration"],
                   env_only_steps_per_s=alone["env_steps_per_s"],
                   vs_multi_agent=round(out["env_steps_per_s"] / multi["env_steps_per_s"], 2),
                   vs_env_only=round(out["env_steps_per_s"] / alone["env_steps_per_s"], 2))
    return out


def bench_csc() -> dict:
    """µs per RV-step of the CSC at run time (zone observation + classification, docs/method.md §4)."""
    from endurl.csc.bench import bench_csc_inference

    return {f"us_per_rv_step_{n}_rv": round(bench_csc_inference(n), 2) for n in (1, 4, 13)}


def _evaluation(args) -> int:
    import tempfile

    from endurl.experiments.sweeps.bench import bench_evaluation

    if not (args.code / "jobs" / "launch.py").is_file():
        sys.exit(f"error: --code: {args.code} has no jobs/launch.py (not a checkout of this project)")
    with tempfile.TemporaryDirectory(prefix="bench-evaluation-") as tmp:
        out = bench_evaluation(args.code, args.work or Path(tmp), ROOT / "policies")
    if args.json:
        print(json.dumps({"evaluation": out}))
        return 0
    split = out["seconds_per_run"]
    print(f"evaluation: {out['runs']} runs in {out['evaluate_stage_wall_s']:.0f} s, {out['trials_at_a_time']} at a time: "
          f"{out['runs_per_hour']:.0f} runs/h ({out['code']})")
    print("  seconds per run: " + ", ".join(f"{k[:-2]} {v}" for k, v in split.items() if v is not None))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--training", type=float, metavar="SECONDS", nargs="?", const=120.0, default=None,
                    help="also measure PPO training throughput for SECONDS (default 120) per --env")
    ap.add_argument("--env", nargs="+", choices=tuple(TRAINING_KEYS), default=["ring"],
                    help="with --training: the ring leader, the bottleneck's dispersed RVs (20 %%), or both")
    ap.add_argument("--only", choices=("core", "csc"), help="run one part only")
    ap.add_argument("--evaluation", action="store_true",
                    help="only the evaluation throughput: a small sweep (ring and bottleneck, classic and learned, "
                         "18 runs) through jobs/launch.py (endurl.experiments.sweeps.bench)")
    ap.add_argument("--code", type=Path, default=ROOT, metavar="DIR",
                    help="with --evaluation: the checkout whose launcher runs it (default: this one)")
    ap.add_argument("--work", type=Path, default=None, metavar="DIR",
                    help="with --evaluation: where its results and store go (default: a temporary directory)")
    args = ap.parse_args(argv)
    if args.evaluation:
        return _evaluation(args)
    if args.training is not None and not args.training > 0:
        ap.error(f"--training: SECONDS must be positive, got {args.training:g}")
    if args.env != ["ring"] and args.training is None:
        ap.error("--env: says which training to measure; give --training with it")
    result = bench_core() if args.only in (None, "core") else {}
    if args.only in (None, "csc"):
        result["csc"] = bench_csc()
    for env in args.env if args.training else ():
        result[TRAINING_KEYS[env]] = bench_rl_training(args.training, env)
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"{'scenario':<12}{'raw SUMO':>12}{'platform':>12}{'TraCI':>12}{'vs raw':>9}{'vs TraCI':>10}")
    for name, r in result.items():
        if name not in SCENARIOS:
            continue
        print(f"{name:<12}{r['raw_steps_per_s']:>12.0f}{r['platform_steps_per_s']:>12.0f}"
              f"{r['traci_steps_per_s']:>12.0f}{r['vs_raw']:>9.2f}{r['vs_traci']:>10.1f}")
    print("(steps per second; vs raw = platform / raw, vs TraCI = platform / TraCI)")
    if "csc" in result:
        print("CSC inference, µs per RV-step: " + ", ".join(f"{k.split('_')[-2]} RVs {v}" for k, v in result["csc"].items()))
    for env in args.env if args.training else ():
        t = result[TRAINING_KEYS[env]]
        what = "ring leader" if env == "ring" else f"bottleneck RVs at {t['penetration']:.0%}"
        print(f"PPO training, {what}: {t['env_steps_per_s']:.0f} env steps/s over {t['wall_s']:.0f} s "
              f"({t['env_steps']} steps, {t['num_envs_per_env_runner']} sub-envs, load {t['load_average_1min_before']}); "
              f"reference {t['reference_steps_per_s']:.0f} steps/s → ratio {t['ratio_to_reference']:.2f}")
        if "multi_agent_env_steps_per_s" in t:
            print(f"  multi-agent runner, same recipe: {t['multi_agent_env_steps_per_s']:.0f} env steps/s "
                  f"(fleet {t['vs_multi_agent']:.1f}×); the env alone, zero actions, one process: "
                  f"{t['env_only_steps_per_s']:.0f} env steps/s (fleet {t['vs_env_only']:.2f}×)")
        if "env_step_profile" in t:
            prof = t["env_step_profile"]
            print("  one env step (µs): " + ", ".join(f"{k[:-3]} {v}" for k, v in prof.items() if k.endswith("_us")))
    return 0


if __name__ == "__main__":
    sys.exit(main())
