"""Pure logic of the sweep platform: progress/ETA, result records, report tables (no SUMO, no Ray)."""
from __future__ import annotations

import json
import math
import shutil

import pandas as pd
import pytest

from endurl.experiments.protocol.request import budget_options
from endurl.experiments.reports.tables import format_cell, main_table, stabilization_table, summarize
from endurl.experiments.reports.write import write_report
from endurl.experiments.sweeps.describe import describe_plan
from endurl.experiments.sweeps.loading import parse_sweep
from endurl.experiments.sweeps.plan import build_plan
from endurl.experiments.sweeps.progress import Progress, format_duration, training_work
from endurl.experiments.sweeps.recorder import short_error
from endurl.experiments.sweeps.records import ResultStore
from endurl.experiments.sweeps.trials import check_metrics


# -- progress -------------------------------------------------------------------------------
def test_format_duration():
    assert format_duration(None) == "?"
    assert format_duration(7.4) == "7s"
    assert format_duration(75) == "1m15s"
    assert format_duration(3700) == "1h01m"


def test_progress_counts_and_eta():
    p = Progress("evaluate", total=10, concurrency=2, previous=2)
    p.start("a", 0.0)
    p.start("b", 0.0)
    assert p.eta_s(1.0) is None  # nothing finished yet: no estimate
    p.finish("a", 10.0, ok=True)
    p.finish("b", 20.0, ok=False)
    p.start("c", 20.0)
    p.start("d", 20.0)
    # remaining = 10 - 2 - 1 - 1 = 6 trials, mean duration (10 + 20)/2 = 15 s, 2 at a time:
    # ceil(6/2) = 3 waves · 15 s = 45 s, minus (5 + 5)/2 = 5 s already spent by c and d → 40 s
    assert p.eta_s(25.0) == pytest.approx(40.0)
    assert p.line(25.0) == "[evaluate] 3/10 done (2 from an earlier run), 2 running, 1 failed, ETA 40s"
    p.rate = True  # 2 runs ended (one failed) in the 25 s since the first start: 4.8 per minute
    assert p.line(25.0).endswith(", ETA 40s, 4.8 runs/min")


def test_progress_of_long_trials_from_their_reports():
    p = Progress("train", total=3, concurrency=2)
    p.start("leader", 0.0)
    p.start("rl_local", 0.0)
    assert p.eta_s(60.0) is None
    fraction, what = training_work({"iterations_done": 10, "iterations": 50, "env_steps": 90_000,
                                    "env_steps_budget": 450_000, "policy_key": "ring-leader"})
    assert fraction == pytest.approx(0.2) and what == "iteration 10/50, 90k/450k env steps (ring-leader)"
    p.advance("leader", fraction, what)
    # 20 % in 60 s: 240 s left for the leader; its projected 300 s stand in for the mean duration
    assert p.trial_eta_s("leader", 60.0) == pytest.approx(240.0)
    assert p.trial_eta_s("rl_local", 60.0) is None  # no report yet
    # 1 trial not started + 2 running: ceil(3/2) = 2 waves · 300 s − (60 + 60)/2 s spent = 540 s
    assert p.eta_s(60.0) == pytest.approx(540.0)
    assert p.line(60.0).splitlines()[1] == "  leader: iteration 10/50, 90k/450k env steps (ring-leader), ETA 4m00s"
    p.finish("leader", 300.0, ok=True)
    assert "leader" not in p.line(300.0)


# -- records and runs.csv -----------------------------------------------------------------------
def _record(key, status="finished", **metrics):
    return {"key": key, "stage": "evaluate", "phase": "evaluate", "status": status,
            "params": {"env": "ring", "density": 85.0, "controller": "fs", "penetration": 0.05, "seed": 0},
            "tags": {}, "metrics": metrics, "run_id": "r-" + key}


def test_result_store_keeps_one_record_per_trial(tmp_path):
    store = ResultStore(tmp_path)
    store.write(_record("a", "failed"))
    store.write(_record("a", fuel_mpg=10.0))  # the retry replaces the failed record
    store.write(_record("b", fuel_mpg=12.0))
    (store.out_dir("c")).mkdir(parents=True)
    store.record_path("c").write_text("{half a json")  # a torn record counts as missing
    recs = store.load_all(["a", "b", "c"])
    assert set(recs) == {"a", "b"} and store.finished(["a", "b", "c"]) == {"a", "b"}
    path = store.write_runs_csv(list(recs.values()))
    df = pd.read_csv(path)
    assert list(df["key"]) == ["a", "b"] and list(df["status"]) == ["finished", "finished"]
    assert list(df.columns[:5]) == ["stage", "env", "controller", "penetration", "density"]
    assert not list(tmp_path.glob(".*"))  # no temporary files left behind


# -- report tables ------------------------------------------------------------------------------
def test_summarize_and_format_cells():
    s = summarize([1.0, 2.0, 3.0], "fuel_mpg")
    assert (s["mean"], s["std"], s["n"]) == (2.0, 1.0, 3)  # sample std of 1, 2, 3 is 1
    assert format_cell(s, "fuel_mpg", 2) == "2.00 ± 1.00 (3)"
    assert format_cell(summarize([4.0], "x"), "x", 1) == "4.0 (1)"
    assert format_cell(summarize([math.inf, math.inf], "ttc_worst_s"), "ttc_worst_s", 2) == "∞ (2)"
    assert format_cell(summarize([math.inf, 3.0, 5.0], "ttc_worst_s"), "ttc_worst_s", 1) == "4.0 ± 1.4 (3) [1 ∞]"
    war = summarize([None, None], "war", stable=[False, False])
    assert format_cell(war, "war", 2) == "Unstable (2)"
    war = summarize([0.5, None], "war", stable=[True, False])
    assert format_cell(war, "war", 2) == "0.50 (1 of 2, 1 Unstable)"
    assert format_cell(summarize([None], "war", stable=[None]), "war", 2) == "n/a (1)"


def _frame(rows):
    base = {"ttc_worst_s": 5.0, "drac_worst": 0.1, "fuel_mpg": 10.0, "throughput_veh_per_h": 1000.0,
            "cav": 0.2, "war": 0.5, "stable": True}
    return pd.DataFrame([{**base, **r} for r in rows])


def test_main_table_layout_and_row_merges():
    df = _frame([
        {"env": "ring", "density": 84.615, "controller": "fs", "penetration": 0.05, "seed": 0, "fuel_mpg": 9.0},
        {"env": "ring", "density": 84.615, "controller": "fs", "penetration": 0.05, "seed": 1, "fuel_mpg": 11.0},
        {"env": "ring", "density": 84.615, "controller": "rl_local", "penetration": 0.05, "seed": 0},
        {"env": "bottleneck", "inflow": 3600.0, "controller": "rl_global", "penetration": 0.05, "seed": 0,
         "throughput_veh_per_h": 1700.0},
        # EnduRL: safety cells from the safety RV, efficiency cells from the efficiency RV
        {"env": "ring", "density": 84.615, "controller": "endurl_safety", "penetration": 0.05, "seed": 0,
         "ttc_worst_s": 42.0, "fuel_mpg": 1.0},
        {"env": "ring", "density": 84.615, "controller": "endurl_efficiency", "penetration": 0.05, "seed": 0,
         "ttc_worst_s": 1.0, "fuel_mpg": 20.0},
    ])
    table, _long = main_table(df)
    assert list(table["Controller"]) == ["FS", "RL+L / RL+G", "EnduRL"]
    assert table.columns[:3].tolist() == ["Penetration", "Controller", "Ring 84.6 veh/km: TTC (s)"]
    fs = table.iloc[0]
    assert fs["Ring 84.6 veh/km: FE (mpg)"] == "10.00 ± 1.41 (2)"  # sample std of 9, 11 = √2
    assert fs["Bottleneck 3600 veh/h: FE (mpg)"] == ""
    rl = table.iloc[1]
    assert rl["Ring 84.6 veh/km: TTC (s)"] == "5.00 (1)"
    assert rl["Bottleneck 3600 veh/h: Throughput (veh/h)"] == "1700 (1)"
    endurl = table.iloc[2]
    assert endurl["Ring 84.6 veh/km: TTC (s)"] == "42.00 (1)" and endurl["Ring 84.6 veh/km: FE (mpg)"] == "20.00 (1)"
    assert (table["Penetration"] == "5 %").all()


def test_cells_from_runs_with_collisions_are_marked_and_counted():
    df = _frame([
        {"env": "ring", "density": 84.615, "controller": "bcm", "penetration": 0.05, "seed": 0, "collisions": 0},
        {"env": "ring", "density": 84.615, "controller": "bcm", "penetration": 0.05, "seed": 1, "collisions": 3},
        {"env": "ring", "density": 84.615, "controller": "fs", "penetration": 0.05, "seed": 0, "collisions": 0},
    ])
    table = main_table(df)[0].set_index("Controller")
    assert table.loc["BCM", "Ring 84.6 veh/km: TTC (s)"] == "5.00 ± 0.00 (2) ⚠ collisions in 1 of 2"
    assert table.loc["BCM", "Ring 84.6 veh/km: Collisions"] == "3"
    assert table.loc["FS", "Ring 84.6 veh/km: TTC (s)"] == "5.00 (1)"
    assert table.loc["FS", "Ring 84.6 veh/km: Collisions"] == "0"


def test_companion_table_keeps_every_controller_alone():
    from endurl.experiments.reports.tables import COMPANION_METRICS

    df = _frame([
        {"env": "ring", "density": 84.615, "controller": c, "penetration": 0.05, "seed": 0,
         "ttc_worst_all_s": t, "fuel_mpg_fleet": fe} for c, t, fe in
        [("endurl_safety", 3.0, 7.0), ("endurl_efficiency", 1.5, 9.0), ("rl_local", 2.0, 8.0)]])
    table = main_table(df, COMPANION_METRICS, merge_rows=False)[0].set_index("Controller")
    assert list(table.index) == ["RL+L", "EnduRL safety+stability", "EnduRL efficiency"]
    assert table.loc["EnduRL efficiency", "Ring 84.6 veh/km: TTC all (s)"] == "1.50 (1)"
    assert table.loc["EnduRL safety+stability", "Ring 84.6 veh/km: FE fleet (mpg)"] == "7.00 (1)"


def test_stabilization_table_minimum_rvs():
    df = pd.DataFrame([
        {"controller": "idm", "seed": 0, "min_rvs": None, "rvs_from": 1, "rvs_to": 13},
        {"controller": "bcm", "seed": 0, "min_rvs": 3, "time_to_stabilize_s": 100.0, "stable_mean_speed": 5.0,
         "rvs_from": 1, "rvs_to": 13},
        {"controller": "bcm", "seed": 1, "min_rvs": 4, "time_to_stabilize_s": 200.0, "stable_mean_speed": 5.2,
         "rvs_from": 1, "rvs_to": 13},
        {"controller": "lacc", "seed": 0, "min_rvs": None, "rvs_from": 1, "rvs_to": 5},
    ])
    t = stabilization_table(df).set_index("Controller")
    assert t.loc["IDM", "Min. RVs"] == "never stable"
    assert t.loc["BCM", "Min. RVs"] == "3–4"
    assert t.loc["BCM", "Time to stabilise (s)"] == "150.0 ± 70.7 (2)"
    assert t.loc["BCM", "Seeds stable"] == "2/2"
    assert t.loc["LACC", "Min. RVs"] == "not stable with ≤ 5"


def test_stabilization_table_has_endurl_platoon_rows():
    df = pd.DataFrame([
        {"controller": "endurl_safety", "seed": 0, "min_rvs": 1, "time_to_stabilize_s": 130.0,
         "stable_mean_speed": 5.28, "rvs_from": 1, "rvs_to": 1},
        {"controller": "endurl_safety", "seed": 0, "min_rvs": 9, "time_to_stabilize_s": 185.0,
         "stable_mean_speed": 5.53, "rvs_from": 9, "rvs_to": 9, "platoon": 0.4},
        {"controller": "endurl_safety", "seed": 0, "min_rvs": 4, "time_to_stabilize_s": 59.0,
         "stable_mean_speed": 4.86, "rvs_from": 4, "rvs_to": 4, "platoon": 0.2},
    ])
    t = stabilization_table(df)
    assert list(t["Controller"]) == ["EnduRL safety+stability", "EnduRL safety+stability, 20 % platoon",
                                     "EnduRL safety+stability, 40 % platoon"]
    assert list(t["Min. RVs"]) == ["1", "4", "9"]
    assert t.iloc[2]["Time to stabilise (s)"].startswith("185.0")



def test_a_ring_brought_to_a_halt_is_not_stabilised():
    df = pd.DataFrame([
        {"controller": "rl_local", "seed": s, "min_rvs": 1, "time_to_stabilize_s": 35.0, "stable_mean_speed": 0.01,
         "rvs_from": 1, "rvs_to": 3} for s in (0, 1)] + [
        {"controller": "fs", "seed": 0, "min_rvs": 1, "time_to_stabilize_s": 55.0, "stable_mean_speed": 5.0,
         "rvs_from": 1, "rvs_to": 3},
        {"controller": "fs", "seed": 1, "min_rvs": 2, "time_to_stabilize_s": 40.0, "stable_mean_speed": 0.2,
         "rvs_from": 1, "rvs_to": 3}])
    t = stabilization_table(df).set_index("Controller")
    assert t.loc["RL+L", "Min. RVs"] == "stops the ring" and t.loc["RL+L", "Seeds stable"] == "0/2"
    assert t.loc["FS", "Min. RVs"] == "1" and t.loc["FS", "Seeds stable"] == "1/2"
    assert "stops the ring on 1 of 2 seeds" in t.loc["FS", "RV counts searched"]


def test_write_report_lists_failures(tmp_path):
    ok = _record("ring-a", fuel_mpg=10.0, ttc_worst_s=5.0, drac_worst=0.1, throughput_veh_per_h=1.0, cav=0.1,
                 war=0.2, stable=True)
    bad = {**_record("ring-b", "failed"), "error": "FloatingPointError: metrics not finite: fuel_mpg=nan"}
    out = write_report("t", [ok, bad], tmp_path, tmp_path / "trials", figures=False)
    md = (tmp_path / "table.md").read_text()
    assert "| 5 % | FS |" in md
    assert "1 failed trial(s)" in md and "`ring-b`: FloatingPointError" in md
    assert "| Ring 85 veh/km | 5 % | FS | FE (mpg) | 10.00 (1) |" in (tmp_path / "vs_paper.md").read_text()
    assert out["summary"] == {"evaluate_finished": 1, "evaluate_failed": 1, "stability_finished": 0,
                              "stability_failed": 0}


def test_vs_paper_sets_each_cell_beside_idm_and_the_paper():
    from endurl.experiments.reports.published import direction, main_comparison, published_cell, table_i_comparison
    from endurl.experiments.reports.tables import LABELS, ROW_NAMES, TABLE_METRICS

    df = _frame([
        {"env": "bottleneck", "inflow": 3600.0, "controller": "idm", "penetration": 0.05, "seed": 0,
         "throughput_veh_per_h": 1600.0, "drac_worst": 4.0},
        {"env": "bottleneck", "inflow": 3600.0, "controller": "endurl_safety", "penetration": 0.05, "seed": 0,
         "drac_worst": 2.0, "drac_worst_all": 5.0},
        {"env": "bottleneck", "inflow": 3600.0, "controller": "endurl_efficiency", "penetration": 0.05, "seed": 0,
         "throughput_veh_per_h": 1200.0},
        {"env": "bottleneck", "inflow": 3000.0, "controller": "idm", "penetration": 0.05, "seed": 0},
    ])
    _, long = main_table(df)
    _, companion = main_table(df, {"drac_worst_all": ("DRAC all", 3)}, merge_rows=False)
    out = main_comparison(long, companion, ROW_NAMES, {m: col for m, (col, _) in TABLE_METRICS.items()},
                          lambda s, m: format_cell(s, m, TABLE_METRICS[m][1]))
    cell = out[(out["Environment"] == "Bottleneck 3600 veh/h") & (out["Row"] == "EnduRL")].set_index("Metric")
    assert cell.loc["DRAC (m/s²)", "Ours vs IDM"] == "-50% (better)"  # lower DRAC is safer
    assert cell.loc["DRAC (m/s²)", "Ours network-wide"] == "5.000 (1)"
    assert cell.loc["DRAC (m/s²)", "Paper"] == "-55% vs IDM" and cell.loc["DRAC (m/s²)", "Paper vs IDM"] == "-55% (better)"
    assert cell.loc["Throughput (veh/h)", "Ours vs IDM"] == "-25% (worse)"
    assert cell.loc["Throughput (veh/h)", "Paper"] == "+26% vs IDM"
    # the paper's values belong to its conditions only: none at 3000 veh/h
    assert set(out[out["Environment"] == "Bottleneck 3000 veh/h"]["Paper"]) == {"—"}
    assert published_cell("bottleneck", "idm", 0.6, "throughput_veh_per_h").value == 1652.0  # IDM: every rate
    assert published_cell("ring", "fs", 0.05, "war") is None
    assert direction(float("inf"), 1.5, "ttc_worst_s") == "better (∞)"
    stab = pd.DataFrame([{"Controller": "EnduRL safety+stability, 20 % platoon", "Min. RVs": "4",
                          "Time to stabilise (s)": "24.0 (1)", "Avg. speed once stable (m/s)": "3.54 (1)"},
                         {"Controller": "FS", "Min. RVs": "1", "Time to stabilise (s)": "50.0 (1)",
                          "Avg. speed once stable (m/s)": "5.0 (1)"}])
    t1 = table_i_comparison(stab, LABELS).set_index("Controller")
    assert t1.loc["EnduRL safety+stability, 20 % platoon", "Paper time (s)"] == "59"
    assert t1.loc["FS", "Paper min. RVs"] == "—"


# -- trials -------------------------------------------------------------------------------------
def test_nan_core_metrics_fail_the_trial():
    check_metrics({"fuel_mpg": 1.0, "throughput_veh_per_h": 2.0, "mean_speed": 3.0, "ttc_worst_s": math.inf})
    with pytest.raises(FloatingPointError, match="fuel_mpg=nan"):
        check_metrics({"fuel_mpg": math.nan, "throughput_veh_per_h": 2.0, "mean_speed": 3.0})
    with pytest.raises(FloatingPointError, match="cav"):
        check_metrics({"fuel_mpg": 1.0, "throughput_veh_per_h": 2.0, "mean_speed": 3.0, "cav": math.nan})


def test_budget_options_scale_every_budget():
    from endurl.experiments.protocol import request as R

    assert budget_options("ring", 1.0, 1200.0) == {"stabilization_horizon_s": 1200.0}
    ring = budget_options("ring", 0.1, 1200.0)
    assert ring == {"stabilization_horizon_s": 120.0, "warmup_steps": round(R.RING_WARMUP_STEPS * 0.1),
                    "window_s": R.WINDOW_S * 0.1}
    bn = budget_options("bottleneck", 0.1, 1200.0)
    # the fill must leave the 30 s (60 steps) WAR response window after the warm-up
    assert bn["warmup_steps"] == 10 and bn["fill_steps"] == 10 + 60


def test_short_error_takes_the_exception_line():
    tb = ("Traceback (most recent call last):\n  File \"x.py\", line 1\nray.exceptions.RayTaskError(ValueError): "
          "ray::f()\n  File \"y.py\"\nValueError: penetration: must be in [0, 1), got 2\n")
    assert short_error(tb) == "ValueError: penetration: must be in [0, 1), got 2"


def test_dry_run_text_counts_done_trials():
    sweep = parse_sweep({"name": "t", "stages": {"evaluate": {"envs": {"ring": {}}, "controllers": ["fs"],
                                                               "penetrations": [0.05], "seeds": [0, 1]},
                                                  "train": {"enabled": False, "policies": ["endurl_safety"]}}})
    plan = build_plan(sweep, check_available=False)
    done = {plan[2].trials[0].key}
    text = describe_plan(sweep, plan, done, cpus=2.0, address=None)
    assert "evaluate   2 trials (1 done, 1 to run)" in text
    assert "train      skipped (enabled: false)" in text
    assert "1 trials to run on local Ray, 1 CPU each, 2 at a time" in text
    assert json.dumps(sweep.model_dump())  # the resolved sweep is JSON (results/<name>/sweep.json)


def test_evaluations_of_a_trained_policy_follow_its_training_configuration():
    def keys(train_extra):
        sweep = parse_sweep({"name": "t", "stages": {
            "train": {"policies": ["endurl_safety"], "envs": ["ring"], "iterations": 5, **train_extra},
            "evaluate": {"envs": {"ring": {}}, "controllers": ["idm", "endurl_safety"], "penetrations": [0.05],
                         "seeds": [0]},
            "stability": {"controllers": ["idm", "endurl_safety"], "max_rvs": 1}}})
        plan = build_plan(sweep, check_available=False)
        return {t.params["controller"] + "/" + t.stage: t.key for sp in plan if sp.name in ("evaluate", "stability")
                for t in sp.trials}

    a, b = keys({}), keys({"perturb": True})
    assert a["idm/evaluate"] == b["idm/evaluate"] and a["idm/stability"] == b["idm/stability"]
    # another training configuration is another policy: its results must not be reused
    assert a["endurl_safety/evaluate"] != b["endurl_safety/evaluate"]
    assert a["endurl_safety/stability"] != b["endurl_safety/stability"]


def test_robustness_figures_draw_each_metric_against_density_per_penetration(tmp_path):
    from endurl.experiments.reports.figures import robustness_figures

    rows = [{"env": "ring", "density": d, "inflow": None, "controller": c, "penetration": p, "seed": s,
             "ttc_worst_s": d / 10 + s, "war": 0.5} for d in (70, 85, 100) for c in ("idm", "fs")
            for p in (0.05, 0.2) for s in (0, 1)]
    rows += [{"env": "bottleneck", "density": None, "inflow": 3600, "controller": "idm", "penetration": 0.05,
              "seed": 0, "ttc_worst_s": 1.0, "war": 0.5}]  # one inflow only: no figure
    metrics = {"ttc_worst_s": ("TTC (s)", 2), "war": ("WAR", 3)}
    [path] = robustness_figures(pd.DataFrame(rows), tmp_path, metrics)
    assert path.name == "robustness_ring.png"
    import matplotlib.image

    height, width = matplotlib.image.imread(path).shape[:2]
    assert (width, height) == (680, 480)  # 2 penetrations x 340 px, 2 metrics x 240 px
    assert robustness_figures(pd.DataFrame(rows[:8]), tmp_path, metrics) == []  # ring at one density


def test_a_policy_directory_is_checked_before_the_sweep_and_found_from_the_root(tmp_path, root):
    from endurl.experiments.sweeps.loading import parse_sweep
    from endurl.experiments.sweeps.policies import check_policy_paths
    from endurl.experiments.sweeps.trials import _policy_options

    data = {"name": "p", "stages": {"evaluate": {"envs": {"ring": {"densities": [85]}}, "controllers": ["endurl_safety"],
                                                 "penetrations": [0.05], "seeds": [0],
                                                 "policies": {"endurl_safety": "results/.policies/mine"}}}}
    sweep = parse_sweep(data, "p.yaml")
    with pytest.raises(ValueError, match=r"^stages\.evaluate\.policies\.endurl_safety: results/\.policies/mine: there is no"):
        check_policy_paths(sweep, tmp_path)
    (tmp_path / "results" / ".policies").mkdir(parents=True)
    shutil.copytree(root / "policies" / "ring" / "safety-leader", tmp_path / "results" / ".policies" / "mine")
    check_policy_paths(sweep, tmp_path)  # now it exists (and its files are whole: tests/test_policies.py)
    # the trial runs in its own directory: the relative path is taken from the sweep's root
    options = _policy_options({"policy": "results/.policies/mine"}, {"root": str(tmp_path)})
    assert options["policy"] == str(tmp_path / "results" / ".policies" / "mine")
    assert _policy_options({"policy": "train:rl_local"}, {"root": str(tmp_path), "trials_dir": "t"})["policy"] == \
        "train:rl_local"
