"""Training seeds: a train stage trains each policy under several seeds, every learned cell is
evaluated once per training seed, and the table gives the spread over the trainings."""
from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from endurl.experiments.reports.tables import format_cell, main_table, summarize_trainings
from endurl.experiments.sweeps.loading import parse_sweep
from endurl.experiments.sweeps.plan import build_plan
from endurl.rl.controller import resolve_policies
from endurl.rl.policy import ACTOR_FILE, POLICY_FILE


def _sweep(train_seeds=None, recipes=None):
    train = {"policies": ["endurl_safety"], "envs": ["ring"], "penetrations": [0.05, 0.2], "iterations": 2}
    if train_seeds is not None:
        train["train_seeds"] = train_seeds
    if recipes:
        train["recipes"] = recipes
    return parse_sweep({"name": "seeds", "stages": {
        "train": train,
        "evaluate": {"envs": {"ring": {"densities": [85]}}, "controllers": ["idm", "endurl_safety"],
                     "penetrations": [0.05, 0.4], "seeds": [0, 1]}}})


def _trials(sweep, stage):
    return [t for sp in build_plan(sweep, check_available=False) if sp.name == stage for t in sp.trials]


def test_each_policy_trains_under_every_seed_and_each_cell_runs_once_per_training():
    train = _trials(_sweep([0, 1, 2]), "train")
    assert sorted((t.params["penetration"], t.params["seed"]) for t in train) == \
        [(p, s) for p in (0.05, 0.2) for s in (0, 1, 2)]
    # seed 0 is the sweep's own training: the same trial as without train_seeds (and the same cached policy)
    single = {t.key for t in _trials(_sweep(), "train")}
    assert single == {t.key for t in train if t.params["seed"] == 0}
    evaluate = _trials(_sweep([0, 1, 2]), "evaluate")
    learned = [t for t in evaluate if t.params["controller"] == "endurl_safety"]
    assert sorted((t.params["penetration"], t.params["seed"], t.params["train_seed"]) for t in learned) == \
        [(p, s, t) for p in (0.05, 0.4) for s in (0, 1) for t in (0, 1, 2)]
    assert all("train_seed" not in t.params for t in evaluate if t.params["controller"] == "idm")
    assert len({t.key for t in evaluate}) == len(evaluate)
    # figures: the lowest evaluation seed of the first training only
    assert {(t.params["seed"], t.params["train_seed"]) for t in learned if t.figures} == {(0, 0)}


def test_a_recipe_trains_some_penetrations_under_more_seeds():
    sweep = _sweep(recipes={"endurl_safety": {"train_seeds": [0, 1, 2], "train_seeds_at": [0.05]}})
    train = _trials(sweep, "train")
    assert sorted((t.params["penetration"], t.params["seed"]) for t in train) == \
        [(0.05, 0), (0.05, 1), (0.05, 2), (0.2, 0)]
    learned = [t for t in _trials(sweep, "evaluate") if t.params["controller"] == "endurl_safety"]
    seeds = {p: sorted({t.params.get("train_seed") for t in learned if t.params["penetration"] == p},
                       key=lambda s: -1 if s is None else s) for p in (0.05, 0.4)}
    # the 5 % leader has three trainings; the 40 % platoon drives the one follower (seed 0) only
    assert seeds == {0.05: [0, 1, 2], 0.4: [None]}


def _trial_dir(root, name, role, penetration, seed):
    d = root / name / "policy"
    d.mkdir(parents=True)
    (d / POLICY_FILE).write_text(json.dumps({"controller": "endurl_safety", "role": role, "module_id": role,
                                             "obs_size": 9, "penetration": penetration, "spec": {"seed": seed}}))
    (d / ACTOR_FILE).write_bytes(b"")
    (root / name / "record.json").write_text(json.dumps({"status": "finished"}))
    return d


def test_a_cell_drives_the_policies_of_its_training_seed(tmp_path):
    dirs = {(role, s): _trial_dir(tmp_path, f"train-ring-endurl_safety-p{pct}{'' if s == 0 else f'-t{s}'}-x",
                                  role, p, s)
            for role, p, pct in (("leader", 0.05, 5), ("follower", 0.2, 20)) for s in (0, 1)}
    for seed in (0, 1):
        got = resolve_policies("endurl_safety", "ring", "train:endurl_safety", tmp_path, 0.4, train_seed=seed)
        assert got == {"leader": dirs["leader", seed], "follower": dirs["follower", seed]}
    lowest = resolve_policies("endurl_safety", "ring", "train:endurl_safety", tmp_path, 0.4)
    assert lowest == {"leader": dirs["leader", 0], "follower": dirs["follower", 0]}
    with pytest.raises(ValueError, match="under training seed 2"):
        resolve_policies("endurl_safety", "ring", "train:endurl_safety", tmp_path, 0.4, train_seed=2)


def test_the_table_gives_the_spread_over_trainings_with_the_seeds_nested():
    # three trainings, two evaluation seeds each: means 1.0, 2.0, 4.0 over the trainings
    rows = [{"env": "ring", "density": 85.0, "controller": "endurl_safety", "penetration": 0.05, "seed": s,
             "train_seed": t, "ttc_worst_s": m + d, "collisions": 0}
            for t, m in ((0, 1.0), (1, 2.0), (2, 4.0)) for s, d in ((0, -0.5), (1, 0.5))]
    df = pd.DataFrame(rows)
    s = summarize_trainings(df, "ttc_worst_s")
    assert s["n"] == 6 and s["n_trainings"] == 3
    assert s["mean"] == pytest.approx(7 / 3) and s["std"] == pytest.approx(np.std([1.0, 2.0, 4.0], ddof=1))
    assert format_cell(s, "ttc_worst_s", 2) == f"2.33 ± {np.std([1.0, 2.0, 4.0], ddof=1):.2f} (3 trainings × 2 seeds)"
    table = main_table(df, {"ttc_worst_s": ("TTC (s)", 2)}, merge_rows=False)[0]
    assert "(3 trainings × 2 seeds)" in table.iloc[0].iloc[2]
    one = main_table(df[df["train_seed"] == 0], {"ttc_worst_s": ("TTC (s)", 2)}, merge_rows=False)[0]
    assert one.iloc[0].iloc[2] == "1.00 ± 0.71 (2)"  # one training: the spread over the seeds, as before


def test_vs_paper_counts_the_cells_that_go_the_papers_way_per_network():
    from endurl.experiments.reports.published import direction_summary

    def row(env, pen, name, metric, ours, paper):
        return {"Environment": env, "Penetration": pen, "Row": name, "Metric": metric, "Ours": "x",
                "Ours vs IDM": ours, "Ours network-wide": "", "Paper": "1.03",
                "Paper vs IDM": paper}
    main = pd.DataFrame([
        row("Ring 84.6 veh/km", "5 %", "EnduRL", "Throughput (veh/h)", "+23% (better)", "+29% (better)"),
        row("Ring 84.6 veh/km", "40 %", "EnduRL", "Throughput (veh/h)", "-3% (worse)", "+47% (better)"),
        row("Ring 84.6 veh/km", "5 %", "BCM", "TTC (s)", "-16% (worse)", "—"),
        row("Bottleneck 3600 veh/h", "5 %", "EnduRL", "FE (mpg)", "-5% (worse)", "+10% (better)"),
        row("Bottleneck 3600 veh/h", "5 %", "EnduRL", "DRAC (m/s²)", "-87% (better)", "-55% (better)"),
        {**row("Bottleneck 3600 veh/h", "5 %", "FS", "CAV (m/s²)", "-8% (better)", "—"), "Paper": "—"},  # not published
    ])
    text = direction_summary(main)
    assert "**Ring**: 1 of 2 cells go the paper's way" in text and "3 cells published here, 1 of them without" in text
    assert "40 % EnduRL Throughput (veh/h): ours -3% (worse), the paper +47% (better)" in text
    assert "**Bottleneck**: 1 of 2 cells" in text and "speed limit" in text  # a known reason is given
