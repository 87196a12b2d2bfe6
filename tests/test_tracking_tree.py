"""MLflow as the lab book, on a real sqlite store in ``tmp_path`` (docs/sweeps.md, "Finding
things in MLflow"): one run per sweep, a run per stage under it, trials under their stage, all
found again on a rerun; every run with its lineage; the experiment described."""
from __future__ import annotations

import hashlib

import pytest
from conftest import ROOT

from endurl.experiments.tracking import KIND, NOTE, PARENT, Tracker, lineage_tags


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """One store for the module (creating one takes seconds); one experiment per test."""
    return tmp_path_factory.mktemp("tree") / "mlruns"


def _sweep_runs(tracker: Tracker) -> list:
    return tracker.client.search_runs([tracker.experiment_id], filter_string=f"tags.{KIND} = 'sweep'")


def test_lineage_names_the_commit_the_lock_and_the_stack():
    tags = lineage_tags()
    assert tags["lineage.lock_sha256"] == hashlib.sha256((ROOT / "requirements.lock").read_bytes()).hexdigest()
    for name in ("lineage.sumo", "lineage.ray", "lineage.torch", "lineage.mlflow", "lineage.python"):
        assert tags[name]
    if (ROOT / ".git").exists():
        assert len(tags["mlflow.source.git.commit"]) == 40 and tags["lineage.git_dirty"] in ("true", "false")


def test_sweep_stage_and_trial_runs_form_a_tree_found_again_on_rerun(store):
    t = Tracker(store, "rerun", "study", description="what this study is for", source="tune_configs/study.yaml")
    sweep_id = t.open_sweep("d1", note="what this study is for")
    stage_id = t.stage_run("evaluate")
    trial_id = t.start("k1", {"stage": "evaluate"}, parent=stage_id)
    t.finish(trial_id, {"params": {"seed": 0}, "metrics": {"fuel_mpg": 30.0}, "status": "finished",
                        "models": {"policy.leader": "endurl-ring-safety-leader/1"}}, [])
    t.close_sweep("KILLED")  # as after a kill: nothing more is written

    again = Tracker(store, "rerun", "study", description="what this study is for")
    assert again.open_sweep("d1") == sweep_id and again.stage_run("evaluate") == stage_id
    assert again.runs()["k1"].info.run_id == trial_id and len(_sweep_runs(again)) == 1
    get = again.client.get_run
    assert get(trial_id).data.tags[PARENT] == stage_id and get(stage_id).data.tags[PARENT] == sweep_id
    assert PARENT not in get(sweep_id).data.tags
    assert get(trial_id).data.tags["model.policy.leader"] == "endurl-ring-safety-leader/1"
    lineage = lineage_tags()
    for run_id, kind in ((sweep_id, "sweep"), (stage_id, "stage"), (trial_id, "trial")):
        tags = get(run_id).data.tags
        assert tags[KIND] == kind and tags["sweep"] == "study"
        assert {k: tags.get(k) for k in lineage} == lineage
    assert get(sweep_id).data.tags["mlflow.source.name"] == "tune_configs/study.yaml"
    assert again.client.get_experiment(again.experiment_id).tags[NOTE] == "what this study is for"

    again.close_sweep("FINISHED", {"trials": 1, "failed": 0})
    assert get(sweep_id).info.status == "FINISHED" and get(stage_id).info.status == "FINISHED"


def test_a_changed_sweep_gets_a_new_run_and_takes_its_trials_along(store):
    t = Tracker(store, "changed", "study")
    old = t.open_sweep("d1")
    trial_id = t.start("k1", {"stage": "evaluate"}, parent=t.stage_run("evaluate"))
    t.close_sweep()
    t2 = Tracker(store, "changed", "study")
    new = t2.open_sweep("d2")
    assert new != old and len(_sweep_runs(t2)) == 2
    assert t2.adopt("evaluate", ["k1", "missing"]) == 1
    parent = t2.client.get_run(trial_id).data.tags[PARENT]
    assert parent == t2.stage_run("evaluate") and t2.client.get_run(parent).data.tags[PARENT] == new
    assert t2.adopt("evaluate", ["k1"]) == 0


def test_report_run_carries_the_table_as_its_description_and_fresh_deletes_the_tree(store, tmp_path):
    table = tmp_path / "table.md"
    table.write_text("| controller | TTC |\n| --- | --- |\n| idm | 3.1 |\n")
    t = Tracker(store, "report", "study")
    sweep_id = t.open_sweep("d1")
    run_id = t.log_report([table], {"trials": 1}, note=table.read_text())
    t.close_stage("report")
    run = t.client.get_run(run_id)
    assert run.data.tags[NOTE] == table.read_text() and run.data.tags[PARENT] == sweep_id
    assert run.data.tags["trial_key"] == "report" and [a.path for a in t.client.list_artifacts(run_id)] == ["table.md"]
    assert t.delete_runs() == 2 and not t.runs() and not _sweep_runs(t)
