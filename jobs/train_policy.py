#!/usr/bin/env python
"""Train one learned-RV policy (docs/method.md §5) outside a sweep, and log it to MLflow.

    python jobs/train_policy.py --policy endurl_safety --iterations 200
    python jobs/train_policy.py --policy endurl_efficiency --penetration 0.2 --iterations 100   # followers
    python jobs/train_policy.py --policy rl_local --iterations 100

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


# flags kept beside the option's own (--ttc-penalty-below-s)
ALIASES = {"ttc_penalty_below_s": ("--ttc-penalty-below",)}
_TYPES = {"number": float, "integer": int, "string": str}


def add_option_flags(p: argparse.ArgumentParser) -> None:
    """One flag per training option (``endurl.rl.options.TrainOptions``: ``--reward-accel``, ...),
    from its type and text; an option is passed on only when given (absent: its default)."""
    from endurl.rl.options import TrainOptions

    for name, prop in TrainOptions.model_json_schema()["properties"].items():
        kind = next(k for k in prop.get("anyOf", [prop]) if k.get("type") != "null")
        default = prop.get("default")
        shown = " ".join(map(str, default)) if isinstance(default, list) else default
        kw = {"dest": name, "default": None, "help": prop.get("description", "").replace("%", "%%")}
        if kind.get("type") != "boolean":
            kw["help"] += f" (default: {shown if shown not in (None, '') else 'none'})"
        if "enum" in kind:
            kw["choices"] = kind["enum"]
        elif kind["type"] == "boolean":
            kw["action"] = "store_true"
        elif kind["type"] == "array":
            n = kind.get("minItems")
            kw.update(type=_TYPES[kind["items"]["type"]], nargs=n if n is not None and n == kind.get("maxItems") else "+")
        else:
            kw["type"] = _TYPES[kind["type"]]
        p.add_argument("--" + name.replace("_", "-"), *ALIASES.get(name, ()), **kw)


def parse(argv=None) -> argparse.Namespace:
    from endurl.drivers.registry import CONTROLLERS, TRAINABLE_CONTROLLERS
    from endurl.sim.networks import RING

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    # the ring's trainable policies (the defaults below are the ring's episode and batch)
    p.add_argument("--policy", required=True, choices=[n for n in TRAINABLE_CONTROLLERS if RING in CONTROLLERS[n].envs])
    p.add_argument("--env", default=RING, choices=(RING,))
    p.add_argument("--penetration", type=float, default=0.05)
    p.add_argument("--iterations", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--leader-iterations", type=int, default=None, metavar="N",
                   help="a follower (penetration > 5 %%): the iterations of its 5 %% leader (default: --iterations)")
    p.add_argument("--num-env-runners", type=int, default=0)
    p.add_argument("--num-envs-per-env-runner", type=int, default=16)
    p.add_argument("--train-batch-size", type=int, default=9000)
    p.add_argument("--minibatch-size", type=int, default=128)
    add_option_flags(p)
    p.add_argument("--csc", default=None, help="trained CSC (path or MLflow URI); default: ground-truth labels")
    p.add_argument("--warmup-steps", type=int, default=2500)
    p.add_argument("--horizon-steps", type=int, default=4500)
    p.add_argument("--no-reuse", action="store_true", help="train even if the same policy is in the cache")
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--cache-dir", type=Path, default=None)
    p.add_argument("--tracking-uri", default=None)
    p.add_argument("--experiment", default="train")
    p.add_argument("--no-mlflow", action="store_true")
    return p.parse_args(argv)




def main(argv=None) -> int:
    args = parse(argv)
    from endurl.experiments.training.policy import train_and_log
    from endurl.rl.config import TrainSpec
    from endurl.rl.options import TrainOptions

    options = {"num_envs_per_env_runner": args.num_envs_per_env_runner, "train_batch_size": args.train_batch_size,
                   "minibatch_size": args.minibatch_size, "csc": args.csc, "warmup_steps": args.warmup_steps,
                   "horizon_steps": args.horizon_steps}
    if args.leader_iterations is not None:
        options["leader_iterations"] = args.leader_iterations
    for name in TrainOptions.model_fields:  # only what was given: the TrainSpec defaults otherwise
        if getattr(args, name) is not None:
            options[name] = getattr(args, name)
    try:
        spec = TrainSpec(args.policy, env=args.env, penetration=args.penetration, iterations=args.iterations,
                         seed=args.seed, num_env_runners=args.num_env_runners, **options)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = args.out or ROOT / "results" / "policies" / spec.key()
    if spec.select_seeds:
        from endurl.experiments.protocol.selection import checkpoint_validator

        options["validator"] = checkpoint_validator
    uri = None
    if not args.no_mlflow:
        uri = args.tracking_uri or f"sqlite:///{(ROOT / 'mlruns' / 'mlflow.db').resolve()}"
        (ROOT / "mlruns").mkdir(exist_ok=True)
    result = train_and_log(args.policy, env=args.env, penetration=args.penetration, iterations=args.iterations,
                           num_env_runners=args.num_env_runners, seed=args.seed, reuse=not args.no_reuse,
                           out_dir=out, cache_dir=args.cache_dir, tracking_uri=uri, experiment=args.experiment,
                           artifact_root=(ROOT / "mlruns" / "artifacts") if uri and not args.tracking_uri else None,
                           echo=lambda m: print(m, flush=True), **options)
    print(json.dumps(result.metrics, indent=1, default=str))
    return 0


if __name__ == "__main__":
    from endurl.rl.envs import restart_with_fixed_hash_seed

    restart_with_fixed_hash_seed()  # so that a multi-agent policy is the same in every run (endurl/rl/envs.py)
    sys.exit(main())
