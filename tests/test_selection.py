"""Checkpoint selection on validation seeds (endurl/experiments/selection.py): the criterion on
hand-made protocol metrics."""
import math

import pytest

from endurl.experiments.protocol.selection import selection_score


def run(stable=True, war=0.9, ttc=6.0, speed=4.0):
    return {"stable": stable, "war": war, "ttc_worst_s": ttc, "mean_speed": speed}


IDM = run(stable=False, war=None, ttc=2.2, speed=3.3)  # the human baseline on a validation seed


def test_an_eligible_checkpoint_scores_its_mean_war():
    # safe on every seed, but the mean WAR 0.7 is under the 0.8 bar: no bonus
    out = selection_score([run(war=0.8), run(war=0.6, ttc=math.inf), run(war=0.7)], [IDM] * 3)
    assert out["score"] == pytest.approx(0.7) and out["war_min"] == pytest.approx(0.6)
    assert out["safe_every_seed"]
    assert out["ttc_worst_min_s"] == 6.0 and out["mean_speed_min_mps"] == 4.0
    assert out["stable_runs"] == 3 and out["note"] == "eligible"


@pytest.mark.parametrize("bad, words", [
    (run(stable=False), "not stable on 1 of 2"),
    (run(war=None), "WAR undefined"),
    # a halted ring: "stable", WAR ≈ 1 and no closing-in (TTC ∞), but nobody moves
    (run(war=0.99, ttc=math.inf, speed=0.01), "(stopped)"),
])
def test_a_checkpoint_failing_on_any_seed_is_not_eligible(bad, words):
    out = selection_score([run(), bad], [IDM, IDM])
    assert out["score"] is None and words in out["note"]


def test_the_safety_bar_is_the_mean_worst_ttc_as_the_table_reports_it():
    # one seed's close call (1.1 s) is outweighed by the others, as in the table's mean cell
    out = selection_score([run(ttc=1.1), run(ttc=6.0), run(ttc=math.inf)], [IDM] * 3)
    assert out["score"] == pytest.approx(0.9) and out["ttc_worst_mean_s"] == pytest.approx(3.55)
    assert not out["safe_every_seed"]
    assert out["ttc_worst_min_s"] == 1.1 and out["idm_ttc_worst_mean_s"] == pytest.approx(2.2)
    out = selection_score([run(ttc=1.1), run(ttc=2.0)], [IDM] * 2)
    assert out["score"] is None and "mean worst TTC 1.55 s" in out["note"]
    assert selection_score([run(ttc=math.inf)], [IDM])["ttc_worst_mean_s"] == math.inf


def test_a_checkpoint_meeting_both_bars_on_every_seed_outranks_one_safe_only_on_the_mean():
    # each seed compared with IDM's on the same seed: 2.3 > 2.2 and 2.1 > 2.0
    idm = [IDM, run(stable=False, war=None, ttc=2.0, speed=3.3)]
    every = selection_score([run(war=0.82, ttc=2.3), run(war=0.82, ttc=2.1)], idm)
    on_mean = selection_score([run(war=0.95, ttc=1.9), run(war=0.95, ttc=9.0)], idm)
    assert every["safe_every_seed"] and not on_mean["safe_every_seed"]
    assert every["score"] == pytest.approx(1.82) and on_mean["score"] == pytest.approx(0.95)
    assert every["score"] > on_mean["score"]
    # 2.1 s is above the mean IDM TTC but not above IDM's 2.2 s on the first seed
    assert not selection_score([run(war=0.9, ttc=2.1), run(war=0.9, ttc=9.0)], idm)["safe_every_seed"]


def test_no_runs_or_a_missing_baseline_is_an_error():
    with pytest.raises(ValueError, match="runs"):
        selection_score([], [])
    with pytest.raises(ValueError, match="idm_runs"):
        selection_score([run(), run()], [IDM])


def clean(extra=None, **kw):
    return {**run(**kw), "collisions": 0, "override_share_rv": 0.002, "min_gap_rv_behind_rv_m": 3.0,
            **(extra or {})}


def test_a_platoon_checkpoint_must_be_clean_and_keep_its_gaps():
    from endurl.experiments.protocol.selection import platoon_selection_score

    ok = platoon_selection_score([clean(war=0.85), clean(war=0.95)], [IDM, IDM])
    assert ok["score"] == pytest.approx(1.9) and ok["min_gap_rv_behind_rv_m"] == 3.0
    for extra, words in (({"collisions": 2}, "2 collisions"), ({"override_share_rv": 0.05}, "5.0%"),
                         ({"min_gap_rv_behind_rv_m": 0.4}, "0.40 m behind")):
        out = platoon_selection_score([clean(), clean(extra)], [IDM, IDM])
        assert out["score"] is None and words in out["note"]
    unstable = platoon_selection_score([clean(stable=False), clean({"collisions": 1})], [IDM, IDM])
    assert "not stable" in unstable["note"] and "1 collisions" in unstable["note"]


def test_an_efficiency_checkpoint_scores_its_throughput_over_idms():
    from endurl.experiments.protocol.selection import efficiency_selection_score

    idm = {"throughput_veh_per_h": 1000.0}
    fast = [clean({"throughput_veh_per_h": 1300.0}), clean({"throughput_veh_per_h": 1100.0})]
    out = efficiency_selection_score(fast, [idm, idm])
    assert out["score"] == pytest.approx(1.2) and out["note"] == "eligible"
    crash = efficiency_selection_score([clean({"throughput_veh_per_h": 2000.0, "collisions": 1})], [idm])
    assert crash["score"] is None and crash["throughput_ratio"] == pytest.approx(2.0)


def test_rl_local_checkpoints_must_also_stabilise_the_ring():
    from endurl.experiments.protocol.selection import efficiency_selection_score

    idm = {"throughput_veh_per_h": 1000.0}
    runs = [clean({"throughput_veh_per_h": 1050.0}), clean({"throughput_veh_per_h": 1050.0}, stable=False)]
    assert efficiency_selection_score(runs, [idm, idm])["score"] == pytest.approx(1.05)
    out = efficiency_selection_score(runs, [idm, idm], stable=True)
    assert out["score"] is None and out["note"].startswith("not stable on 1 of 2")
    halted = [clean({"throughput_veh_per_h": 0.0}, speed=0.01)]
    assert "(stopped)" in efficiency_selection_score(halted, [idm], stable=True)["note"]


def test_the_selection_figure_draws_whatever_criterion_ran(tmp_path):
    import pandas as pd

    from endurl.viz.training import selection_figure

    for rows in ([{"iteration": 10, "score": None, "throughput_ratio": 1.3, "override_share_max": 0.14}],
                 [{"iteration": 5, "score": 1.0}]):
        csv = tmp_path / "selection.csv"
        pd.DataFrame(rows).to_csv(csv, index=False)
        assert selection_figure(csv, tmp_path / "s.png", None).stat().st_size > 0


def bn(flow=1800.0, drac=2.0, collisions=0, war=None):
    return {"throughput_veh_per_h": flow, "drac_worst": drac, "collisions": collisions, "war": war}


BN_IDM = bn(flow=1700.0, drac=3.2)  # the human baseline at 3600 veh/h on a validation seed


def test_bottleneck_throughput_checkpoints_score_their_outflow_over_idms_when_collision_free():
    from endurl.experiments.protocol.selection import bottleneck_selection_score as score

    out = score([bn(flow=1870.0), bn(flow=2040.0)], [BN_IDM] * 2)
    assert out["score"] == pytest.approx(1955 / 1700) and out["note"] == "eligible"
    crash = score([bn(flow=3000.0, collisions=2), bn()], [BN_IDM] * 2)
    assert crash["score"] is None and "2 collisions" in crash["note"]


def test_bottleneck_safety_checkpoints_must_keep_the_road_moving_and_rank_by_drac():
    from endurl.experiments.protocol.selection import bottleneck_selection_score as score

    stopped = score([bn(flow=300.0, drac=0.5)] * 2, [BN_IDM] * 2, kind="safety")  # standing still: safe but useless
    assert stopped["score"] is None and "throughput 0.18 × IDM's < 0.9" in stopped["note"]
    every_seed = score([bn(drac=2.0), bn(drac=3.0)], [BN_IDM] * 2, kind="safety")
    on_the_mean = score([bn(drac=1.0), bn(drac=3.5)], [BN_IDM] * 2, kind="safety")
    assert every_seed["safer_every_seed"] and not on_the_mean["safer_every_seed"]
    assert every_seed["score"] == pytest.approx(3.2 / 2.5 + 1) and on_the_mean["score"] == pytest.approx(3.2 / 2.25)
    assert every_seed["score"] > on_the_mean["score"]
    # WAR at least IDM's wherever both are defined: one more point; an undefined WAR is skipped
    idm_war = [bn(flow=1700.0, drac=3.2, war=0.4), bn(flow=1700.0, drac=3.2, war=None)]
    damping = score([bn(drac=2.0, war=0.5), bn(drac=3.0, war=-0.3)], idm_war, kind="safety")
    amplifying = score([bn(drac=2.0, war=0.1), bn(drac=3.0, war=0.9)], idm_war, kind="safety")
    assert damping["war_at_least_idms"] and not amplifying["war_at_least_idms"] and not every_seed["war_at_least_idms"]
    assert damping["score"] == pytest.approx(every_seed["score"] + 1) and amplifying["score"] == every_seed["score"]
    with pytest.raises(ValueError, match="kind"):
        score([bn()], [BN_IDM], kind="fast")


def test_bottleneck_policies_select_on_validation_seeds_with_the_bottleneck_protocol(monkeypatch):
    from endurl.experiments.protocol import selection
    from endurl.rl.config import TrainSpec

    jobs = []

    def fake_runs(batch):  # the child-process runs, recorded instead of simulated
        jobs.append(batch)
        return [bn(flow=1700.0 if b["controller"] == "idm" else 1870.0) for b in batch]

    monkeypatch.setattr(selection, "_run_elsewhere", fake_runs)
    spec = TrainSpec("endurl_efficiency", env="bottleneck", penetration=0.2, select_seeds=[1000, 1001])
    out = selection.checkpoint_validator(spec)("/tmp/ckpt")
    assert out["score"] == pytest.approx(1.1)
    idm, policy = jobs
    assert [j["seed"] for j in policy] == [1000, 1001] and {j["env"] for j in idm + policy} == {"bottleneck"}
    assert {j["inflow"] for j in policy} == {3600.0} and {j["penetration"] for j in policy} == {0.2}
    assert policy[0]["policy"] == "/tmp/ckpt" and "policy" not in idm[0] and policy[0]["protocol"] == "perturbed"


def test_a_platoon_earns_the_bonus_only_with_a_mean_worst_ttc_of_4_s():
    from endurl.experiments.protocol.selection import platoon_selection_score

    # safe on every seed against IDM's 2.2 s, WAR above 0.8, but the platoon leader's TTC 3 s < 4 s
    close = platoon_selection_score([clean(war=0.9, ttc=3.0), clean(war=0.9, ttc=3.2)], [IDM, IDM])
    assert close["safe_every_seed"] and close["score"] == pytest.approx(0.9)
    far = platoon_selection_score([clean(war=0.9, ttc=4.0), clean(war=0.9, ttc=4.4)], [IDM, IDM])
    assert far["score"] == pytest.approx(1.9)
    # the lone leader's criterion keeps its own bar: above IDM's on every seed
    assert selection_score([run(war=0.9, ttc=3.0)], [IDM])["score"] == pytest.approx(1.9)


def test_a_follower_validated_at_several_platoon_sizes_must_pass_at_each():
    from endurl.experiments.protocol.selection import at_each_penetration

    def fixed(score, note="eligible", war=0.9):
        return lambda policy_dir: {"score": score, "war_mean": war, "note": note}

    both = at_each_penetration({0.2: fixed(1.9), 0.4: fixed(0.7, war=0.7)})(None)
    assert both["score"] == pytest.approx(1.3) and both["note"] == "eligible"
    assert (both["war_mean_p20"], both["war_mean_p40"]) == (0.9, 0.7) and "war_mean" not in both
    one_fails = at_each_penetration({0.2: fixed(1.9), 0.6: fixed(None, "1 collisions")})(None)
    assert one_fails["score"] is None and one_fails["note"] == "60 %: 1 collisions"
    with pytest.raises(ValueError, match="select_penetrations"):
        at_each_penetration({})


def test_a_follower_is_validated_at_the_sizes_it_asks_for_and_never_alone():
    from endurl.experiments.protocol.selection import checkpoint_validator
    from endurl.rl.config import TrainSpec

    with pytest.raises(ValueError, match=r"select_penetrations: \[0.05\] put one RV on the ring"):
        TrainSpec("endurl_safety", penetration=0.2, select_seeds=(1000,), select_penetrations=(0.05, 0.4))
    with pytest.raises(ValueError, match=r"platoon_penetrations: \[0.04\] put one RV on the ring"):
        TrainSpec("endurl_safety", penetration=0.2, platoon_penetrations=(0.2, 0.04))
    spec = TrainSpec("endurl_safety", penetration=0.2, select_seeds=(1000,), select_penetrations=(0.2, 0.4))
    assert callable(checkpoint_validator(spec))


def test_the_selection_figure_draws_one_line_per_platoon_size(tmp_path, monkeypatch):
    import matplotlib.pyplot as plt
    import pandas as pd

    from endurl.viz.training import selection_figure

    rows = [{"iteration": i, "score": s, "war_mean_p20": 0.9, "war_mean_p60": 0.6, "ttc_worst_mean_s_p20": 5.0,
             "idm_ttc_worst_mean_s_p20": 1.0} for i, s in ((5, None), (10, 1.4))]
    pd.DataFrame(rows).to_csv(tmp_path / "selection.csv", index=False)
    labels, plot = [], plt.Axes.plot
    monkeypatch.setattr(plt.Axes, "plot", lambda ax, *a, **k: labels.append(k.get("label")) or plot(ax, *a, **k))
    selection_figure(tmp_path / "selection.csv", tmp_path / "s.png", 10)
    assert {"20 %", "60 %"} <= set(labels) and (tmp_path / "s.png").stat().st_size > 0
