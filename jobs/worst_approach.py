#!/usr/bin/env python
"""The RV's worst approach (lowest TTC) in the perturbed protocol, a learned ring leader with and
without the safe-approach bound (endurl/drivers/base.py), against the IDM baseline's worst TTC:

    python jobs/worst_approach.py --policy results/ring-leader/trials/train-ring-endurl_safety-p5-<hash>/policy \
        --seed 1 --out worst_approach.png

Prints the worst TTC and WAR of each run; the figure shows gap, speed and TTC around the moment.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from endurl.experiments.protocol import evaluate
from endurl.metrics.safety import paper_basis, time_to_collision
from endurl.sim.networks import RING_LENGTH_M
from endurl.viz.figures import approach_figure


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", required=True, help="policy directory of an endurl_safety ring leader")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--length", type=float, default=RING_LENGTH_M, help="ring length (m)")
    p.add_argument("--out", type=Path, default=Path("worst_approach.png"))
    args = p.parse_args(argv)
    if not Path(args.policy).exists():
        print(f"error: --policy: {args.policy} does not exist", file=sys.stderr)
        return 2
    runs = {}
    for label, controller in (("policy alone", "endurl_safety"), ("policy + safe-approach bound", "endurl_safety_shielded")):
        r = evaluate("ring", controller, 0.05, args.seed, protocol="perturbed", ring_length_m=args.length,
                     policy=args.policy)
        t = r.trajectory
        w = r.segments.window
        rows = paper_basis(t[(t["step"] >= w.start_step) & (t["step"] < w.end_step)])
        runs[label] = rows.assign(ttc_s=time_to_collision(rows))
        print(f"{label}: worst TTC {r.metrics.window.ttc_worst_s:.2f} s, WAR {r.metrics.war}")
    idm = evaluate("ring", "idm", 0.05, args.seed, protocol="perturbed",
                   ring_length_m=args.length).metrics.window.ttc_worst_s
    print(f"IDM: worst TTC {idm:.2f} s")
    approach_figure(runs, args.out, f"endurl_safety, ring {args.length:g} m, seed {args.seed}: the RV's worst "
                    "approach with and without the bound", idm_worst_ttc_s=idm)
    print(f"figure: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
