#!/usr/bin/env python
"""Train one learned-RV policy (SPEC §5) outside a sweep, and log it to MLflow.

    python jobs/train_policy.py --policy endurl_safety --iterations 200
    python jobs/train_policy.py --policy endurl_efficiency --penetration 0.2 --iterations 100   # followers
    python jobs/train_policy.py --policy rl_local --iterations 200 --time-budget-s 1800

The policy directory lands in ``--out`` (default ``results/policies/<key>``); the same
configuration trained before is reused from the policy cache unless ``--no-reuse``. A
follower policy first gets (reuses or trains) its 5 % leader. MLflow: ``--tracking-uri``
(default the repository's ``sqlite:///…/mlruns/mlflow.db``), experiment ``--experiment``
(default ``train``), one run with tags stage=train, env, policy.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", required=True, choices=("endurl_safety", "endurl_efficiency", "rl_local"))
    p.add_argument("--env", default="ring", choices=("ring",))
    p.add_argument("--penetration", type=float, default=0.05)
    p.add_argument("--iterations", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--num-env-runners", type=int, default=0)
    p.add_argument("--num-envs-per-env-runner", type=int, default=16)
    p.add_argument("--train-batch-size", type=int, default=9000)
    p.add_argument("--minibatch-size", type=int, default=128)
    p.add_argument("--lr", type=float, default=None, help="PPO learning rate (default SPEC §5: 5e-5)")
    p.add_argument("--entropy-coeff", type=float, nargs=2, default=None, metavar=("START", "END"),
                   help="entropy coefficient annealed linearly over the budget (default SPEC §5: 0.1 0.01)")
    p.add_argument("--initial-action-std", type=float, default=None, metavar="M_S2",
                   help="the policy's action std before training, m/s² (default RLlib's: 3)")
    p.add_argument("--perturb", action="store_true",
                   help="train under SPEC §2.2 real-world perturbations of the HVs")
    p.add_argument("--reward-accel", choices=("commanded", "realised", "larger"), default=None,
                   help="the a_n the ring leader's reward charges (default commanded)")
    p.add_argument("--forming-penalty", choices=("always", "accelerating"), default=None,
                   help="ring safety+stability leader: Forming penalty always (SPEC §5, default) or only when a_n >= 0")
    p.add_argument("--ttc-penalty", action="store_true",
                   help="ring leader: add -max(0, T - TTC) to the reward, T = --ttc-penalty-below (not in SPEC §5)")
    p.add_argument("--ttc-penalty-below", type=float, default=None, metavar="S",
                   help="the TTC penalty's threshold T in seconds (default 4, SPEC §6's critical TTC)")
    p.add_argument("--select-seeds", type=int, nargs="+", default=None, metavar="SEED",
                   help="ring leader: keep the checkpoint that scores best under the perturbed protocol on these "
                        "validation seeds (endurl/experiments/selection.py)")
    p.add_argument("--checkpoint-every", type=int, default=None, metavar="N",
                   help="iterations between checkpoints (default 10); with --select-seeds each one is validated")
    p.add_argument("--csc", default=None, help="trained CSC (path or MLflow URI); default: ground-truth labels")
    p.add_argument("--warmup-steps", type=int, default=2500)
    p.add_argument("--horizon-steps", type=int, default=4500)
    p.add_argument("--time-budget-s", type=float, default=None, help="stop training after this many seconds")
    p.add_argument("--no-reuse", action="store_true", help="train even if the same policy is in the cache")
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--cache-dir", type=Path, default=None)
    p.add_argument("--tracking-uri", default=None)
    p.add_argument("--experiment", default="train")
    p.add_argument("--no-mlflow", action="store_true")
    return p.parse_args(argv)


# command-line argument → TrainSpec field, passed on only when given
OPTIONAL = {"lr": "lr", "entropy_coeff": "entropy_coeff", "initial_action_std": "initial_action_std",
            "perturb": "perturb", "reward_accel": "reward_accel", "forming_penalty": "forming_penalty",
            "ttc_penalty": "ttc_penalty", "ttc_penalty_below": "ttc_penalty_below_s",
            "select_seeds": "select_seeds", "checkpoint_every": "checkpoint_every"}


def main(argv=None) -> int:
    args = parse(argv)
    from endurl.rl.config import TrainSpec
    from endurl.rl.train import train_policy

    options = {"num_envs_per_env_runner": args.num_envs_per_env_runner, "train_batch_size": args.train_batch_size,
                   "minibatch_size": args.minibatch_size, "csc": args.csc, "warmup_steps": args.warmup_steps,
                   "horizon_steps": args.horizon_steps}
    for arg, option in OPTIONAL.items():  # only what was given: the TrainSpec defaults otherwise
        value = getattr(args, arg)
        if value is not None and value is not False and value != []:
            options[option] = tuple(value) if isinstance(value, list) else value
    try:
        spec = TrainSpec(args.policy, env=args.env, penetration=args.penetration, iterations=args.iterations,
                         seed=args.seed, num_env_runners=args.num_env_runners, **options)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = args.out or ROOT / "results" / "policies" / spec.key()
    if spec.select_seeds:
        from endurl.experiments.selection import ring_leader_validator

        options["validator"] = ring_leader_validator(spec.controller, spec.select_seeds, spec.ring_length_m)
    uri = None
    if not args.no_mlflow:
        uri = args.tracking_uri or f"sqlite:///{(ROOT / 'mlruns' / 'mlflow.db').resolve()}"
        (ROOT / "mlruns").mkdir(exist_ok=True)
    result = train_policy(args.policy, env=args.env, penetration=args.penetration, iterations=args.iterations,
                          num_env_runners=args.num_env_runners, seed=args.seed, reuse=not args.no_reuse,
                          out_dir=out, cache_dir=args.cache_dir, time_budget_s=args.time_budget_s,
                          mlflow_tracking_uri=uri, mlflow_experiment=args.experiment,
                          mlflow_artifact_root=(ROOT / "mlruns" / "artifacts") if uri and not args.tracking_uri else None,
                          echo=lambda m: print(m, flush=True), **options)
    print(json.dumps(result.metrics, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
