#!/usr/bin/env python
"""One simulation run: trajectory.parquet, summary.json and time_space.png in --out.

    python jobs/simulate.py --env ring --controller idm --length 260 --seed 0 --steps 6100 --out out/ring
    python jobs/simulate.py --env bottleneck --controller idm --inflow 3600 --seed 0 --steps 1300 --out out/bn
    python jobs/simulate.py --env ring --perturb [--profile profile.yaml] ...   (real-world
        perturbations, docs/method.md §2.2, over the measurement window; the applied events go to perturbations.json)

The evaluation protocol of docs/method.md §7 (every metric of its §6 in summary.json, the
wave-attenuation figure in wave_attenuation.png):

    python jobs/simulate.py --env ring --controller fs --penetration 0.05 --protocol perturbed --out out/fs
    python jobs/simulate.py --env ring --density 81 --controller bcm --n-rv 3 --protocol stability --out out/bcm

Without --protocol the job is a plain run of --steps: RVs drive by IDM during the warm-up
(ring 2500, bottleneck 100 steps) and by --controller after; metrics over the last 3600 / 720 steps.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from endurl.drivers.perturbation import PerturbationProfile
from endurl.envs.scenario import BOTTLENECK_WARMUP_STEPS, RING_WARMUP_STEPS
from endurl.experiments.protocol.controllers import check_controller, controller_names, make_controller
from endurl.experiments.protocol.request import PROTOCOLS
from endurl.experiments.protocol.run import check_inputs, evaluate, run_steps
from endurl.metrics.safety import paper_basis
from endurl.metrics.ssm import cross_check
from endurl.sim.networks import (
    BOTTLENECK_INFLOW_VEH_PER_H,
    NETWORKS,
    RING_LENGTH_M,
    BottleneckNetwork,
    RingNetwork,
    check_network,
    validate_penetration,
)
from endurl.sim.ssm import SSM_FILE, read_ssm, ssm_sumo_args

CONTROLLERS = controller_names()
SUMMARY_WINDOW_STEPS = {"ring": 3600, "bottleneck": 720}
WARMUP_STEPS = {"ring": RING_WARMUP_STEPS, "bottleneck": BOTTLENECK_WARMUP_STEPS}


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", required=True, help=" or ".join(NETWORKS))
    p.add_argument("--controller", default="idm", help="RV controller: " + ", ".join(CONTROLLERS))
    g = p.add_mutually_exclusive_group()
    g.add_argument("--density", type=float, help="ring density in veh/km (ring length 22000/ρ)")
    g.add_argument("--length", type=float, help=f"ring length in m (default {RING_LENGTH_M:g})")
    g.add_argument("--inflow", type=float, help=f"bottleneck inflow in veh/h (default {BOTTLENECK_INFLOW_VEH_PER_H:g})")
    p.add_argument("--penetration", type=float, default=0.0, help="RV share in [0, 1)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=None, help="steps to simulate (ring 6100, bottleneck 1300)")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--perturb", action="store_true",
                   help="real-world perturbations of the HVs over the measurement window (docs/method.md §2.2)")
    p.add_argument("--profile", type=Path, default=None,
                   help="perturbation profile YAML (with --perturb; default: the paper's profile of --env)")
    p.add_argument("--protocol", default=None,
                   help="run the evaluation protocol of docs/method.md §7 instead of --steps: "
                        + " or ".join(PROTOCOLS))
    p.add_argument("--policy", default=None,
                   help="a learned controller's policy: a policy directory (a platoon follower's holds its "
                        "leader), an MLflow run id or models:/NAME@ALIAS")
    p.add_argument("--n-rv", type=int, default=None, help="ring RV count (instead of round(22·penetration))")
    p.add_argument("--warmup-steps", type=int, default=None, help="protocol warm-up (ring 2500, bottleneck 100)")
    p.add_argument("--horizon-s", type=float, default=None, help="protocol stabilisation horizon (s, default 1200)")
    p.add_argument("--window-s", type=float, default=None, help="protocol measured window (s, default 360)")
    p.add_argument("--ssm", action="store_true",
                   help=f"cross-check TTC/DRAC with SUMO's SSM device (its output: {SSM_FILE} in --out)")
    return p.parse_args(argv)


def build_network(args: argparse.Namespace) -> RingNetwork | BottleneckNetwork:
    """Validate the command line into a network, before SUMO starts (raises ValueError)."""
    check_network(args.env)
    check_controller(args.controller)
    validate_penetration(args.penetration)
    if args.steps is not None and args.steps <= 0:
        raise ValueError(f"steps: must be positive, got {args.steps}")
    if args.env == "ring":
        if args.inflow is not None:
            raise ValueError("inflow: only the bottleneck takes an inflow (use --density or --length)")
        if args.density is not None:
            return RingNetwork.from_density(args.density)
        return RingNetwork(length_m=RING_LENGTH_M if args.length is None else args.length)
    if args.density is not None or args.length is not None:
        raise ValueError("density: the bottleneck takes --inflow, not --density/--length")
    return BottleneckNetwork(inflow_veh_per_h=BOTTLENECK_INFLOW_VEH_PER_H if args.inflow is None else args.inflow,
                             penetration=args.penetration)


def protocol_call(args: argparse.Namespace) -> dict:
    """The keyword arguments of ``evaluate`` for ``--protocol`` (raises ValueError)."""
    check_network(args.env)
    if args.steps is not None:
        raise ValueError("steps: the protocol sets its own budgets (use --warmup-steps, --horizon-s, --window-s)")
    if args.perturb:
        raise ValueError("perturb: with --protocol, use --protocol perturbed for perturbations")
    call = {"env": args.env, "controller": args.controller, "penetration": args.penetration, "seed": args.seed,
                "density": args.density, "inflow": args.inflow, "protocol": args.protocol}
    for name, value in (("n_rv", args.n_rv), ("ring_length_m", args.length), ("profile", args.profile),
                        ("policy", args.policy),
                        ("warmup_steps", args.warmup_steps), ("stabilization_horizon_s", args.horizon_s),
                        ("window_s", args.window_s)):
        if value is not None:
            call[name] = value
    check_inputs(**call)
    return call


def ssm_args(args: argparse.Namespace) -> tuple[str, ...]:
    """SUMO options of ``--ssm`` (none without it): SSM's output goes to --out (docs/method.md §6)."""
    if not args.ssm:
        return ()
    args.out.mkdir(parents=True, exist_ok=True)
    return ssm_sumo_args((args.out / SSM_FILE).resolve())


def ssm_check(args: argparse.Namespace, window_rows: pd.DataFrame, dt: float) -> dict:
    """SSM's worst TTC/DRAC over the platform's scored rows of the window, beside the platform's
    (docs/method.md §6); empty without ``--ssm``."""
    if not args.ssm:
        return {}
    rows = paper_basis(window_rows, every_vehicle=args.controller == "idm")
    return cross_check(read_ssm(args.out / SSM_FILE), rows, dt)


def run_protocol(args: argparse.Namespace) -> int:
    try:
        call = protocol_call(args)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    result = evaluate(**call, out_dir=args.out, sumo_args=ssm_args(args))
    traj, window = result.trajectory, result.segments.window
    rows = traj[(traj["step"] >= window.start_step) & (traj["step"] < window.end_step)]
    ssm = ssm_check(args, rows, result.request.dt)
    result.trajectory.to_parquet(args.out / "trajectory.parquet", index=False)
    result.write_summary(args.out / "summary.json", extra=ssm)
    if window.perturbations:
        (args.out / "perturbations.json").write_text(json.dumps({"applied": list(window.perturbations)}, indent=1))
    print(json.dumps(result.summary(extra=ssm), indent=2))
    return 0


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    if args.protocol is not None:
        return run_protocol(args)
    try:
        for name in ("n_rv", "warmup_steps", "horizon_s", "window_s"):
            if getattr(args, name) is not None:
                raise ValueError(f"{name}: only used with --protocol")
        network = build_network(args)
        controller = make_controller(args.controller, args.env, network,
                                     **({"policy": args.policy} if args.policy is not None else {}))
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    steps = args.steps or (6100 if args.env == "ring" else 1300)
    try:  # the profile is validated before SUMO starts
        if args.profile is not None and not args.perturb:
            raise ValueError("profile: --profile is only used with --perturb")
        profile = (PerturbationProfile.from_yaml(args.profile) if args.profile is not None
                   else PerturbationProfile.for_network(args.env)) if args.perturb else None
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)

    def progress(k: int, scenario) -> None:
        if (k + 1) % max(1, steps // 10) == 0:
            print(f"  step {k + 1}/{steps}  t={scenario.session.time_s:.1f}s  vehicles={scenario.state.n}", flush=True)

    # perturbations and metrics over the last 3600 (ring) / 720 (bottleneck) steps
    result = run_steps(network, args.controller, controller, args.penetration, args.seed, steps, WARMUP_STEPS[args.env],
                       SUMMARY_WINDOW_STEPS[args.env], profile=profile, sumo_args=ssm_args(args), progress=progress)
    traj, last, metrics, perturber = result.trajectory, result.window, result.metrics, result.perturber
    summary = {
        "env": args.env, "controller": args.controller, "penetration": args.penetration, "seed": args.seed,
        "ring_length_m": getattr(network, "length_m", None) if args.env == "ring" else None,
        "inflow_veh_per_h": network.inflow_veh_per_h if args.env == "bottleneck" else None,
        **metrics.as_dict(),
        "collisions": result.collisions, "overrides": result.overrides,
        "perturbed": perturber is not None,
        "perturbation_events": len(perturber.applied) if perturber is not None else 0,
        "steps": steps, "wall_s": result.wall_s, "flags": metrics.flags(),
        "window_start_step": int(last["step"].min()), "window_end_step": int(last["step"].max()) + 1,
        "vehicle_types": result.vehicle_types,
        **ssm_check(args, last, network.step_length_s),
    }
    summary = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in summary.items()}
    traj.to_parquet(args.out / "trajectory.parquet", index=False)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    if perturber is not None:
        (args.out / "perturbations.json").write_text(json.dumps(
            {"profile": perturber.profile.model_dump(), "window_start_step": perturber.window_start_step,
             "window_steps": perturber.window_steps, "applied": perturber.applied}, indent=1))
    from endurl.viz.figures import time_space_diagram

    time_space_diagram(traj, args.out / "time_space.png",
                       f"{args.env}, {args.controller}, p={args.penetration:.0%}, seed {args.seed}")
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
