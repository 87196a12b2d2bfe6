#!/usr/bin/env python
"""One simulation run: trajectory.parquet, summary.json and time_space.png in --out.

    python jobs/simulate.py --env ring --controller idm --length 260 --seed 0 --steps 6100 --out out/ring
    python jobs/simulate.py --env bottleneck --controller idm --inflow 3600 --seed 0 --steps 1300 --out out/bn
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from endurl.envs.rollout import rollout  # noqa: E402
from endurl.envs.scenario import Scenario, validate_penetration  # noqa: E402
from endurl.metrics.traffic import (exit_throughput_veh_per_h, mean_speed,  # noqa: E402
                                    ring_throughput_veh_per_h, speed_std_across_vehicles, window)
from endurl.sim.networks import BottleneckNetwork, RingNetwork  # noqa: E402

ENVS = ("ring", "bottleneck")
CONTROLLERS = ("idm",)
SUMMARY_WINDOW_STEPS = {"ring": 3600, "bottleneck": 720}


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", required=True, help="ring or bottleneck")
    p.add_argument("--controller", default="idm", help="RV controller: " + ", ".join(CONTROLLERS))
    g = p.add_mutually_exclusive_group()
    g.add_argument("--density", type=float, help="ring density in veh/km (ring length 22000/ρ)")
    g.add_argument("--length", type=float, help="ring length in m (default 260)")
    g.add_argument("--inflow", type=float, help="bottleneck inflow in veh/h (default 3600)")
    p.add_argument("--penetration", type=float, default=0.0, help="RV share in [0, 1)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=None, help="steps to simulate (ring 6100, bottleneck 1300)")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    return p.parse_args(argv)


def build_network(args: argparse.Namespace) -> RingNetwork | BottleneckNetwork:
    """Validate the command line into a network, before SUMO starts (raises ValueError)."""
    if args.env not in ENVS:
        raise ValueError(f"env: unknown environment {args.env!r} (choose from {', '.join(ENVS)})")
    if args.controller not in CONTROLLERS:
        raise ValueError(f"controller: unknown controller {args.controller!r} (choose from {', '.join(CONTROLLERS)})")
    validate_penetration(args.penetration)
    if args.steps is not None and args.steps <= 0:
        raise ValueError(f"steps: must be positive, got {args.steps}")
    if args.env == "ring":
        if args.inflow is not None:
            raise ValueError("inflow: only the bottleneck takes an inflow (use --density or --length)")
        if args.density is not None:
            return RingNetwork.from_density(args.density)
        return RingNetwork(length_m=260.0 if args.length is None else args.length)
    if args.density is not None or args.length is not None:
        raise ValueError("density: the bottleneck takes --inflow, not --density/--length")
    return BottleneckNetwork(inflow_veh_per_h=3600.0 if args.inflow is None else args.inflow,
                             penetration=args.penetration)


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    try:
        network = build_network(args)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    steps = args.steps or (6100 if args.env == "ring" else 1300)
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with Scenario(network, args.penetration, seed=args.seed) as scenario:
        def progress(k: int) -> None:
            if (k + 1) % max(1, steps // 10) == 0:
                print(f"  step {k + 1}/{steps}  t={scenario.session.time_s:.1f}s  vehicles={scenario.state.n}", flush=True)

        result = rollout(scenario, steps, progress=progress)
    wall = time.perf_counter() - t0
    traj = result.trajectory
    last = window(traj, SUMMARY_WINDOW_STEPS[args.env])
    if args.env == "ring":
        throughput = ring_throughput_veh_per_h(last, network.length_m, network.step_length_s)
    else:
        throughput = exit_throughput_veh_per_h(last, network.step_length_s)
    summary = {
        "env": args.env, "controller": args.controller, "penetration": args.penetration, "seed": args.seed,
        "ring_length_m": getattr(network, "length_m", None) if args.env == "ring" else None,
        "inflow_veh_per_h": network.inflow_veh_per_h if args.env == "bottleneck" else None,
        "mean_speed": mean_speed(last),
        "speed_std_across_vehicles": speed_std_across_vehicles(last),
        "throughput_veh_per_h": throughput,
        "collisions": result.collisions, "overrides": result.overrides,
        "steps": steps, "wall_s": wall,
    }
    traj.to_parquet(args.out / "trajectory.parquet", index=False)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    from endurl.viz.figures import time_space_diagram

    time_space_diagram(traj, args.out / "time_space.png",
                       f"{args.env}, {args.controller}, p={args.penetration:.0%}, seed {args.seed}")
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
