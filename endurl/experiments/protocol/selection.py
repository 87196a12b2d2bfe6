"""Checkpoint selection of the learned RVs on validation seeds (docs/rl.md).

PPO's checkpoints of one run differ a lot in what the study measures (docs/rl.md: WAR swings
between 0.3 and 0.95 from one snapshot to the next). Like the CSC keeps its best validation
checkpoint (docs/csc.md), a ring leader trained with ``select_seeds`` keeps the checkpoint that does
best under the evaluation's own perturbed protocol (docs/method.md §7) on **validation seeds**, which the
sweep schema keeps apart from the evaluation's seeds (selecting on the test seeds would report
the selection, not the policy).

Criterion (:func:`selection_score`), settled on validation data before the evaluation seeds
of the final run were looked at:

- a checkpoint is **eligible** when, on every validation seed, one RV stabilises the ring, WAR is
  defined and the ring still moves (mean speed in the window ≥ 1 m/s: a halted ring is "stable"
  with WAR ≈ 1 and TTC ∞, the degenerate pass the paper's reward can lead to), and when the RV's
  worst TTC in the perturbed window, averaged over the seeds as the results table averages a
  cell (finite values; all ∞ passes), is above the IDM baseline's on the same seeds (the study's
  safety bar; the IDM runs are made once per validator). A per-seed TTC bar was tried first: on
  the prototype's validation seeds one seed's single event (the RV's leader perturbed to a
  standstill) rejected every checkpoint with WAR above 0.7 (docs/rl.md);
- its **score** is the mean WAR over the validation seeds, plus 1 when the checkpoint meets the
  study's bars on every validation seed (worst TTC above IDM's on each seed, mean WAR at least
  ``TARGET_WAR``): such a checkpoint beats any that is safe only on the mean. The best score is
  kept (ties: the later checkpoint). With no eligible checkpoint the run keeps its last one and
  says so.

A platoon's follower checkpoint (:func:`platoon_selection_score`) drives the platoon behind its
frozen leader and must also be clean (no collision, SUMO overrides on < 1 % of RV steps) and keep
every follower ≥ 1 m behind the RV ahead; its bonus also needs the platoon leader's worst TTC at
4 s or more on the mean (the study's bar for a platoon; with many followers and few HVs the leader
meets the HVs' waves sooner than alone). With ``select_penetrations`` a follower checkpoint drives
each of those platoon sizes (:func:`at_each_penetration`): eligible only when it is at every size,
scored by the mean of the sizes' scores. An efficiency checkpoint
(:func:`efficiency_selection_score`) is scored by its ring throughput over IDM's, when clean; so is
RL+L's, which must also stabilise the ring.

In the bottleneck (:func:`bottleneck_selection_score`, the perturbed protocol at the inflow it
trains at) a checkpoint with a collision is never eligible. An efficiency or RL+G checkpoint is
scored by its throughput over IDM's; a safety+stability checkpoint must keep the throughput at
0.9 × IDM's or more (standing still is the degenerate optimum there) and is scored by IDM's mean
worst DRAC over its own, plus 1 when its worst DRAC is below IDM's on every validation seed, plus
1 when its WAR is at least IDM's on every validation seed where both are defined (the stability
half of its reward; WAR: docs/method.md §6).
"""
from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from functools import partial
from pathlib import Path

from endurl.metrics.safety import CRITICAL_TTC_S
from endurl.metrics.stability import HALTED_RING_SPEED_MPS

TARGET_WAR = 0.8  # the wave-attenuation bar of the ring leader (docs/rl.md)


def selection_score(runs: Sequence[dict], idm_runs: Sequence[dict], bonus_ttc_mean_s: float = 0.0) -> dict:
    """Score one checkpoint from its perturbed-protocol metrics on the validation seeds (one dict
    per seed with ``stable``, ``war``, ``ttc_worst_s``, ``mean_speed``) against the IDM baseline's
    on the same seeds (``idm_runs``, same order). Returns ``score`` (None if not eligible), the
    aggregates, ``safe_every_seed`` (worst TTC above IDM's on each seed) and a ``note`` saying why
    a checkpoint is not eligible. The bonus also needs a mean worst TTC of ``bonus_ttc_mean_s``."""
    if not runs:
        raise ValueError("runs: need the metrics of at least one validation seed")
    if len(idm_runs) != len(runs):
        raise ValueError(f"idm_runs: need one IDM run per validation seed ({len(runs)}), got {len(idm_runs)}")
    wars = [r.get("war") for r in runs]
    ttcs, idm_ttcs = _values(runs, "ttc_worst_s"), _values(idm_runs, "ttc_worst_s")
    speeds = _values(runs, "mean_speed")
    why = []
    if not all(r.get("stable") for r in runs):
        why.append(f"not stable on {sum(not r.get('stable') for r in runs)} of {len(runs)} seeds")
    if any(w is None or not math.isfinite(float(w)) for w in wars):
        why.append("WAR undefined")
    ttc_mean, idm_mean = _table_mean(ttcs), _table_mean(idm_ttcs)
    if not ttc_mean > idm_mean:
        why.append(f"mean worst TTC {ttc_mean:.2f} s not above IDM's {idm_mean:.2f} s")
    why += _stopped(runs)
    defined = [float(w) for w in wars if w is not None and math.isfinite(float(w))]
    war_mean = sum(defined) / len(defined) if defined else math.nan
    safe_every_seed = all(t > i for t, i in zip(ttcs, idm_ttcs))  # NaN compares False
    bonus = 1.0 if safe_every_seed and war_mean >= TARGET_WAR and ttc_mean >= bonus_ttc_mean_s else 0.0
    return {"score": None if why else war_mean + bonus, "war_mean": war_mean, "safe_every_seed": safe_every_seed,
            "war_min": min(defined) if defined else math.nan, "ttc_worst_mean_s": ttc_mean,
            "ttc_worst_min_s": min(ttcs), "idm_ttc_worst_mean_s": idm_mean,
            "mean_speed_min_mps": min(speeds), "stable_runs": sum(bool(r.get("stable")) for r in runs),
            "note": "; ".join(why) if why else "eligible"}


MAX_OVERRIDE_SHARE = 0.01  # of the RVs' steps on which SUMO's safe-speed check may correct them
MIN_PLATOON_GAP_M = 1.0  # the closest a follower may come to the RV ahead of it


def _stopped(runs: Sequence[dict]) -> list[str]:
    """Why ``runs`` do not count: the RVs brought the ring to a halt (window mean speed < 1 m/s)."""
    speeds = _values(runs, "mean_speed")
    if all(v >= HALTED_RING_SPEED_MPS for v in speeds):
        return []
    return [f"ring speed {min(speeds):.2f} m/s < {HALTED_RING_SPEED_MPS:g} m/s (stopped)"]


def _clean(runs: Sequence[dict]) -> list[str]:
    """Why ``runs`` are not clean: collisions, or SUMO correcting the RVs on ≥ 1 % of their steps."""
    why = []
    crashes = sum(int(r.get("collisions") or 0) for r in runs)
    if crashes:
        why.append(f"{crashes} collisions")
    shares = _values(runs, "override_share_rv")
    if any(not v < MAX_OVERRIDE_SHARE for v in shares if not math.isnan(v)):
        why.append(f"SUMO overrides the RVs on {max(shares):.1%} of their steps")
    return why


def platoon_selection_score(runs: Sequence[dict], idm_runs: Sequence[dict]) -> dict:
    """A safety+stability follower checkpoint, driving the platoon behind its leader: the
    leader's criterion (:func:`selection_score`, its bonus also needing a mean worst TTC of 4 s),
    and eligible only when the runs are clean (no collision, overrides < 1 % of RV steps) and no
    follower comes within 1 m of the RV ahead."""
    out = selection_score(runs, idm_runs, bonus_ttc_mean_s=CRITICAL_TTC_S)
    why = [] if out["score"] is not None else [out["note"]]
    why += _clean(runs)
    gaps = _values(runs, "min_gap_rv_behind_rv_m")
    if any(not g >= MIN_PLATOON_GAP_M for g in gaps):
        why.append(f"a follower {min(gaps):.2f} m behind the RV ahead (< {MIN_PLATOON_GAP_M:g} m)")
    out["min_gap_rv_behind_rv_m"] = min(gaps)
    if why:
        out.update(score=None, note="; ".join(why))
    return out


def efficiency_selection_score(runs: Sequence[dict], idm_runs: Sequence[dict], stable: bool = False) -> dict:
    """An efficiency checkpoint: score the ring throughput over IDM's on the same seeds (means),
    eligible only when its runs are clean (no collision, overrides < 1 % of RV steps) and, with
    ``stable`` (RL+L, a stabilising controller), when the RVs stabilise the ring on every seed."""
    if not runs or len(idm_runs) != len(runs):
        raise ValueError(f"idm_runs: need one IDM run per validation seed ({len(runs)}), got {len(idm_runs)}")
    flow, idm_flow = _values(runs, "throughput_veh_per_h"), _values(idm_runs, "throughput_veh_per_h")
    ratio = (sum(flow) / len(flow)) / (sum(idm_flow) / len(idm_flow))
    why = _clean(runs)
    if stable and not all(r.get("stable") for r in runs):
        why.insert(0, f"not stable on {sum(not r.get('stable') for r in runs)} of {len(runs)} seeds")
    if stable:
        why += _stopped(runs)
    return {"score": None if why or not math.isfinite(ratio) else ratio, "throughput_ratio": ratio,
            "throughput_mean": sum(flow) / len(flow), "idm_throughput_mean": sum(idm_flow) / len(idm_flow),
            "override_share_max": max(_values(runs, "override_share_rv")),
            "note": "; ".join(why) if why else "eligible"}


MIN_SAFETY_THROUGHPUT_RATIO = 0.9  # a bottleneck safety+stability checkpoint keeps ≥ 0.9 × IDM's outflow
BOTTLENECK_SCORES = ("throughput", "safety")


def bottleneck_selection_score(runs: Sequence[dict], idm_runs: Sequence[dict], kind: str = "throughput") -> dict:
    """A bottleneck checkpoint from its perturbed-protocol runs on the validation seeds against
    IDM's on the same seeds: ``kind`` "throughput" (EnduRL efficiency, RL+G) scores mean
    throughput over IDM's; "safety" (EnduRL safety+stability) scores IDM's mean worst DRAC over
    the checkpoint's (> 1: safer), + 1 when below IDM's on every seed, and needs throughput ≥
    ``MIN_SAFETY_THROUGHPUT_RATIO`` × IDM's; + 1 again when its WAR is at least IDM's on every
    seed where both are defined (and on one at least). A collision makes a checkpoint ineligible."""
    if kind not in BOTTLENECK_SCORES:
        raise ValueError(f"kind: must be one of {', '.join(BOTTLENECK_SCORES)}, got {kind!r}")
    if not runs or len(idm_runs) != len(runs):
        raise ValueError(f"idm_runs: need one IDM run per validation seed ({len(runs)}), got {len(idm_runs)}")
    flow, idm_flow = _values(runs, "throughput_veh_per_h"), _values(idm_runs, "throughput_veh_per_h")
    ratio = (sum(flow) / len(flow)) / (sum(idm_flow) / len(idm_flow))
    dracs, idm_dracs = _values(runs, "drac_worst"), _values(idm_runs, "drac_worst")
    drac_mean, idm_drac_mean = sum(dracs) / len(dracs), sum(idm_dracs) / len(idm_dracs)
    crashes = sum(int(r.get("collisions") or 0) for r in runs)
    why = [f"{crashes} collisions"] if crashes else []
    if not math.isfinite(ratio):
        why.append("throughput undefined")
    out = {"throughput_ratio": ratio, "throughput_mean": sum(flow) / len(flow),
           "idm_throughput_mean": sum(idm_flow) / len(idm_flow), "drac_worst_mean": drac_mean,
           "idm_drac_worst_mean": idm_drac_mean, "collisions": crashes}
    if kind == "throughput":
        return {**out, "score": None if why else ratio, "note": "; ".join(why) if why else "eligible"}
    if not ratio >= MIN_SAFETY_THROUGHPUT_RATIO:
        why.append(f"throughput {ratio:.2f} × IDM's < {MIN_SAFETY_THROUGHPUT_RATIO:g}")
    if not (math.isfinite(drac_mean) and drac_mean > 0):
        why.append("worst DRAC undefined")
    safer_every_seed = all(d < i for d, i in zip(dracs, idm_dracs))  # NaN compares False
    wars = [(w, i) for w, i in zip(_values(runs, "war"), _values(idm_runs, "war"))
            if math.isfinite(w) and math.isfinite(i)]
    attenuates = bool(wars) and all(w >= i for w, i in wars)
    score = (idm_drac_mean / drac_mean + (1.0 if safer_every_seed else 0.0) + (1.0 if attenuates else 0.0)
             if not why else None)
    return {**out, "score": score, "safer_every_seed": safer_every_seed, "war_at_least_idms": attenuates,
            "note": "; ".join(why) if why else "eligible"}


def _values(runs: Sequence[dict], key: str) -> list[float]:
    return [float(r[key]) if r.get(key) is not None else math.nan for r in runs]


def _table_mean(values: Sequence[float]) -> float:
    """The results table's cell mean (:func:`endurl.experiments.reports.tables.summarize`: finite
    values), ∞ when every value is ∞."""
    from endurl.experiments.reports.tables import summarize

    cell = summarize(values, "ttc_worst_s")
    return math.inf if cell["n"] and cell["n_inf"] == cell["n"] else cell["mean"]


def at_each_penetration(validators: Mapping[float, Callable[[Path], dict]]) -> Callable[[Path], dict]:
    """``validate(policy_dir)`` of a follower that drives several platoon sizes: each of
    ``validators`` (penetration → validator); eligible only when eligible at every size, scored by
    the mean of the sizes' scores. Each size's metrics are kept with the suffix ``_p<percent>``
    (``war_mean_p40``), its note prefixed by the size."""
    if not validators:
        raise ValueError("select_penetrations: give at least one platoon size")

    def validate(policy_dir: Path) -> dict:
        out: dict = {}
        scores, notes = [], []
        for rate, one in validators.items():
            pct = f"{round(rate * 100, 6):g}"
            got = one(policy_dir)
            scores.append(got.get("score"))
            if got.get("note") != "eligible":
                notes.append(f"{pct} %: {got.get('note')}")
            out.update({f"{k}_p{pct}": v for k, v in got.items() if k != "note"})
        eligible = all(v is not None and math.isfinite(float(v)) for v in scores)
        return {"score": sum(scores) / len(scores) if eligible else None, **out,
                "note": "; ".join(notes) if notes else "eligible"}

    return validate


def checkpoint_validator(spec) -> Callable[[Path], dict]:
    """The scorer of ``spec``'s checkpoints (a :class:`endurl.rl.config.TrainSpec` with
    ``select_seeds``): :func:`ring_checkpoint_validator` or :func:`bottleneck_checkpoint_validator`
    on its validation seeds at the penetration it trains for, or for a ring follower with
    ``select_penetrations`` at each of those platoon sizes (:func:`at_each_penetration`).
    ``endurl.rl.train.train_policy(validator=checkpoint_validator)``."""
    if spec.env == "bottleneck":
        return bottleneck_checkpoint_validator(spec.controller, spec.select_seeds, spec.inflow_veh_per_h,
                                               spec.trained_penetration)
    if not spec.select_penetrations:
        return ring_checkpoint_validator(spec.controller, spec.select_seeds, spec.ring_length_m,
                                         spec.trained_penetration)
    return at_each_penetration({p: ring_checkpoint_validator(spec.controller, spec.select_seeds, spec.ring_length_m, p)
                                for p in spec.select_penetrations})


def _metrics_of_runs(jobs: list[dict]) -> list[dict]:
    """``evaluate(**job).metrics`` of each job as its flat record, in this process."""
    from endurl.experiments.protocol.run import evaluate

    return [evaluate(**job).metrics.as_dict() for job in jobs]


def _run_elsewhere(jobs: list[dict]) -> list[dict]:
    """:func:`_metrics_of_runs` in a fresh Python process (its own libsumo), JSON in and out."""
    import json
    import subprocess
    import sys

    code = ("import json, sys; from endurl.experiments.protocol.selection import _metrics_of_runs; "
            "print(json.dumps(_metrics_of_runs(json.load(sys.stdin))))")
    done = subprocess.run([sys.executable, "-c", code], input=json.dumps(jobs), capture_output=True, text=True,
                          check=False)
    if done.returncode != 0:
        raise RuntimeError(f"validation runs failed: {done.stderr.strip()[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def ring_checkpoint_validator(controller: str, seeds: Sequence[int], ring_length_m: float,
                          penetration: float = 0.05, **protocol_options) -> Callable[[Path], dict]:
    """``validator(policy_dir)`` for :func:`endurl.rl.train.train_policy`: the perturbed protocol
    on each of ``seeds`` with the checkpoint as the RVs' policy at ``penetration``, scored by
    :func:`selection_score` (one RV), :func:`platoon_selection_score` (a platoon) or, for the
    efficiency controller, :func:`efficiency_selection_score`. ``protocol_options`` (e.g. a
    shorter ``window_s`` in tests) go to ``evaluate``.

    The runs are made in a child process (one per validation; ``protocol_options`` must be JSON
    values): libsumo holds one simulation per process, and a follower's training env runs its
    SUMO in the training process."""
    from endurl.envs.scenario import ring_rv_count

    if controller == "endurl_efficiency":
        score = efficiency_selection_score
    elif controller == "rl_local":
        score = partial(efficiency_selection_score, stable=True)
    else:
        score = selection_score if ring_rv_count(penetration) == 1 else platoon_selection_score
    return _validator(score, {"env": "ring", "ring_length_m": ring_length_m}, controller, seeds, penetration,
                      protocol_options)


def bottleneck_checkpoint_validator(controller: str, seeds: Sequence[int], inflow_veh_per_h: float,
                                    penetration: float, **protocol_options) -> Callable[[Path], dict]:
    """``validator(policy_dir)`` of a bottleneck policy: the perturbed protocol at
    ``inflow_veh_per_h`` and ``penetration`` on each of ``seeds``, scored by
    :func:`bottleneck_selection_score` (safety for EnduRL safety+stability, throughput otherwise);
    runs in a child process as :func:`ring_checkpoint_validator`'s."""
    kind = "safety" if controller == "endurl_safety" else "throughput"
    return _validator(partial(bottleneck_selection_score, kind=kind),
                      {"env": "bottleneck", "inflow": inflow_veh_per_h}, controller, seeds, penetration,
                      protocol_options)


def _validator(score, network: dict, controller: str, seeds: Sequence[int], penetration: float,
               protocol_options: dict) -> Callable[[Path], dict]:
    """``validate(policy_dir)``: ``score`` of the checkpoint's runs on ``seeds`` against IDM's
    (run at the first call) in the ``network`` options of ``evaluate``."""
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("select_seeds: give at least one validation seed")

    idm: list[dict] = []  # the baseline on the validation seeds, run at the first call

    def validate(policy_dir: Path) -> dict:
        def run(name: str, options: dict) -> list[dict]:
            return _run_elsewhere([{**network, "controller": name, "penetration": penetration, "seed": seed,
                                    "protocol": "perturbed", **options} for seed in seeds])

        if not idm:
            idm.extend(run("idm", protocol_options))
        return score(run(controller, {**protocol_options, "policy": str(policy_dir)}), idm)

    return validate
