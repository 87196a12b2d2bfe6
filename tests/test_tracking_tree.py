"""MLflow as the lab book, on a real sqlite store in ``tmp_path`` (docs/sweeps.md, "Finding
things in MLflow"): one run per sweep, a run per stage under it, trials under their stage, all
found again on a rerun; every run with its lineage; the experiment described."""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess

import pytest
from conftest import ROOT

from endurl.experiments.tracking.lineage import BUILD_LINEAGE, lineage_tags
from endurl.experiments.tracking.runs import KIND, NOTE, PARENT, Tracker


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


COMMIT = "0123456789abcdef0123456789abcdef01234567"


def test_lineage_without_git_reads_the_commit_the_image_was_built_from(tmp_path, monkeypatch):
    """A tree without .git (the Docker image) takes its commit and dirty flag from .lineage.json;
    anything malformed there is left out rather than recorded."""
    monkeypatch.setenv("GIT_CEILING_DIRECTORIES", str(tmp_path))  # no repository above tmp_path counts

    def tags(name: str, content) -> dict[str, str]:
        root = tmp_path / name
        root.mkdir()
        if content is not None:
            (root / BUILD_LINEAGE).write_text(content if isinstance(content, str) else json.dumps(content))
        return lineage_tags(root)

    built = tags("built", {"mlflow.source.git.commit": COMMIT, "lineage.git_dirty": "true"})
    assert built["mlflow.source.git.commit"] == COMMIT and built["lineage.git_dirty"] == "true"
    assert built["lineage.ray"] and built["lineage.python"]  # the rest of the lineage as in a checkout
    no_flag = tags("no-flag", {"mlflow.source.git.commit": COMMIT, "lineage.git_dirty": ""})
    assert no_flag["mlflow.source.git.commit"] == COMMIT and "lineage.git_dirty" not in no_flag
    for name, content in (("none", None), ("not-json", "{"), ("short", {"mlflow.source.git.commit": "abc123"}),
                          ("list", [COMMIT])):
        got = tags(name, content)
        assert "mlflow.source.git.commit" not in got and "lineage.git_dirty" not in got, name


def _dockerfile_lineage_step() -> str:
    """The shell of the Dockerfile's RUN that writes .lineage.json (run here with ``sh`` as the build would)."""
    text = (ROOT / "Dockerfile").read_text().replace("\\\n", " ")
    runs = [ln.strip()[len("RUN "):] for ln in text.splitlines() if ln.strip().startswith("RUN ") and BUILD_LINEAGE in ln]
    assert len(runs) == 1, "one RUN of the Dockerfile writes the build lineage"
    return runs[0]


@pytest.mark.skipif(shutil.which("git") is None or shutil.which("sh") is None, reason="needs git and sh")
def test_the_image_build_records_the_context_commit_or_the_build_arguments(tmp_path, monkeypatch):
    monkeypatch.setenv("GIT_CEILING_DIRECTORIES", str(tmp_path))
    step = _dockerfile_lineage_step()
    env = {"PATH": os.environ["PATH"], "HOME": str(tmp_path), "GIT_CONFIG_NOSYSTEM": "1",
           "GIT_CEILING_DIRECTORIES": str(tmp_path)}

    def git(root, *args: str) -> str:
        return subprocess.run(["git", "-C", str(root), *args], check=True, capture_output=True, text=True,
                              env=env).stdout.strip()

    def build(root, **args: str) -> dict[str, str]:
        """The step in ``root`` as in the image's source stage (build arguments are set, maybe empty)."""
        subprocess.run(["sh", "-c", step], cwd=root, check=True, capture_output=True,
                       env={**env, "GIT_COMMIT": "", "GIT_DIRTY": "", **args})
        assert not (root / ".git").exists(), "the build leaves .git behind"
        return lineage_tags(root)

    repo = tmp_path / "repo"
    repo.mkdir()
    (repo / "requirements.lock").write_text("numpy==2.0\n")
    git(repo, "init", "-q")
    git(repo, "add", ".")
    git(repo, "-c", "user.name=t", "-c", "user.email=t@example.org", "commit", "-qm", "first")
    head = git(repo, "rev-parse", "HEAD")
    (repo / BUILD_LINEAGE).write_text(json.dumps({"mlflow.source.git.commit": COMMIT}))  # stale: .git wins
    assert lineage_tags(repo)["mlflow.source.git.commit"] == head

    clean = build(shutil.copytree(repo, tmp_path / "clean"), GIT_COMMIT=COMMIT)  # .git wins over the arguments
    assert (clean["mlflow.source.git.commit"], clean["lineage.git_dirty"]) == (head, "false")
    changed = shutil.copytree(repo, tmp_path / "changed")
    (changed / "requirements.lock").write_text("numpy==2.1\n")
    dirty = build(changed)
    assert (dirty["mlflow.source.git.commit"], dirty["lineage.git_dirty"]) == (head, "true")

    exported = tmp_path / "exported"  # a context without .git: the build arguments, or nothing
    exported.mkdir()
    (exported / BUILD_LINEAGE).write_text(json.dumps({"mlflow.source.git.commit": head}))  # stale, removed
    given = build(exported, GIT_COMMIT=COMMIT, GIT_DIRTY="false")
    assert (given["mlflow.source.git.commit"], given["lineage.git_dirty"]) == (COMMIT, "false")
    bare = tmp_path / "bare"
    bare.mkdir()
    (bare / BUILD_LINEAGE).write_text(json.dumps({"mlflow.source.git.commit": head}))
    assert "mlflow.source.git.commit" not in build(bare) and not (bare / BUILD_LINEAGE).exists()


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
