"""A tiny end-to-end training (docs/method.md §5): PPO for a few iterations on short episodes, checkpoint,
reuse, followers behind the frozen leader, reload without Ray and evaluation in the docs/method.md §7
protocol. One subprocess: Ray, the sub-env processes and SUMO live and die with it."""
import json

import pytest
from conftest import run_result_script

SCRIPT = r'''
import json, sys, time
from pathlib import Path
import numpy as np

def main(tmp):
    import ray
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    from endurl.experiments.training.policy import train_and_log as train_policy  # figures included
    tiny = dict(num_envs_per_env_runner=2, train_batch_size=400, minibatch_size=100, warmup_steps=50,
                horizon_steps=200, cache_dir=str(tmp / "cache"), echo=lambda m: None)
    out = {}
    t = time.perf_counter()
    lead = train_policy("endurl_safety", iterations=2, out_dir=tmp / "leader", **tiny)
    out["leader"] = {**lead.metrics, "t": time.perf_counter() - t, "figures": sorted(lead.figures)}
    again = train_policy("endurl_safety", iterations=2, out_dir=tmp / "leader2", **tiny)
    out["reuse"] = again.metrics
    # the same spec and seed trained anew (another cache): the same policy, step for step
    anew = train_policy("endurl_safety", iterations=2, out_dir=tmp / "leader_anew",
                        **{**tiny, "cache_dir": str(tmp / "cache_anew")})
    out["anew"] = anew.metrics
    # interrupted after its first iteration's checkpoint, then rerun: trained again from iteration 0
    class Interrupted(Exception):
        pass
    def interrupt(progress):
        raise Interrupted
    cut = {**tiny, "cache_dir": str(tmp / "cache_cut"), "checkpoint_every": 1}
    try:
        train_policy("endurl_safety", iterations=2, out_dir=tmp / "cut", on_iteration=interrupt, **cut)
    except Interrupted:
        out["cut_state"] = json.loads((tmp / "cut" / "policy" / "train_state.json").read_text())
    messages = []
    rerun = train_policy("endurl_safety", iterations=2, out_dir=tmp / "cut", **{**cut, "echo": messages.append})
    out["rerun"] = {**rerun.metrics, "messages": messages}
    fol = train_policy("endurl_safety", penetration=0.2, iterations=2, out_dir=tmp / "follower", **tiny)
    out["follower"] = fol.metrics
    loc = train_policy("rl_local", iterations=1, out_dir=tmp / "local", **tiny)
    out["local"] = loc.metrics
    calm = train_policy("endurl_safety", iterations=1, out_dir=tmp / "calm", initial_action_std=0.3, perturb=True,
                        **tiny)
    out["calm"] = calm.metrics
    from endurl.rl.controller import LearnedRVController
    out["safe_approach"] = [LearnedRVController(name, {"leader": tmp / "leader" / "policy"}, 260.0).leader_safe_approach
                            for name in ("endurl_safety", "endurl_safety_shielded")]
    scores = {1: 0.9, 2: 0.5}  # checkpoint selection: the first checkpoint scores best
    seen = []
    def fake_validator(d):
        import torch
        torch.randn(1000), np.random.rand(10)  # as building an RLModule does: draws from the global RNGs
        it = json.loads((d / "policy.json").read_text())["iterations_done"]
        seen.append([it, (d / "checkpoint").is_dir(), (d / "csc_state.pt").is_file() or None])
        return {"score": scores[it], "war_mean": scores[it], "ttc_worst_min_s": 5.0, "mean_speed_min_mps": 3.0}
    try:
        train_policy("endurl_safety", iterations=2, out_dir=tmp / "nosel", select_seeds=[1000], **tiny)
        out["no_validator"] = "no error"
    except ValueError as e:
        out["no_validator"] = str(e)
    sel = train_policy("endurl_safety", iterations=2, out_dir=tmp / "selected", select_seeds=[1000],
                       checkpoint_every=1, validator=lambda spec: fake_validator, **tiny)
    out["selected"] = {**sel.metrics, "seen": seen, "figures": sorted(sel.figures)}
    # a follower selects its own checkpoints, driving the platoon behind its (selected) leader
    validated = []
    def per_spec(spec):
        def score(d):
            meta = json.loads((d / "policy.json").read_text())
            validated.append([spec.role, spec.trained_penetration, meta["leader"], (d / "leader" / "policy.json").is_file()])
            return {"score": 1.0}
        return score
    fsel = train_policy("endurl_safety", penetration=0.2, iterations=1, out_dir=tmp / "fsel", select_seeds=[1000],
                        checkpoint_every=1, validator=per_spec, **tiny)
    out["follower_selection"] = {"validated": validated, "selected_iteration": fsel.metrics.get("selected_iteration")}
    # selection only observes: the last checkpoint is the one of the same run without selection
    import torch
    from ray.rllib.core.rl_module.rl_module import RLModule
    probe = torch.from_numpy(np.random.default_rng(1).uniform(0, 1, size=(4, 9)).astype(np.float32))
    def last_actions(run):
        m = RLModule.from_checkpoint(str(tmp / run / "policy" / "checkpoint" / "learner_group" / "learner" /
                                         "rl_module" / "default_policy"))
        with torch.no_grad():
            return m.forward_inference({"obs": probe})["action_dist_inputs"].numpy()
    out["selection_observes_only"] = bool(np.array_equal(last_actions("selected"), last_actions("leader")))
    out["retrained_same"] = bool(np.array_equal(last_actions("leader_anew"), last_actions("leader")))
    out["rerun_same"] = bool(np.array_equal(last_actions("cut"), last_actions("leader")))
    # the protocol's validator runs SUMO in the training process, beside the live algorithm
    from endurl.experiments.protocol.selection import ring_checkpoint_validator
    short = dict(warmup_steps=300, stabilization_horizon_s=15, window_s=10, response_s=5)
    real = train_policy("endurl_safety", iterations=1, out_dir=tmp / "validated", select_seeds=[3],
                        validator=lambda spec: ring_checkpoint_validator("endurl_safety", [3], 260.0, **short), **tiny)
    out["validated"] = real.metrics
    out["validated_rows"] = (tmp / "validated" / "policy" / "selection.csv").read_text()
    # critic_lr: the value network's own Adam; one update moves it at its rate, the policy at lr
    from endurl.rl.config import TrainSpec, ppo_config
    steps = {}
    for critic_lr in (None, 1e-3):
        spec = TrainSpec("endurl_safety", iterations=1, critic_lr=critic_lr, num_envs_per_env_runner=2,
                         train_batch_size=400, minibatch_size=100, warmup_steps=50, horizon_steps=200)
        algo = ppo_config(spec).build_algo()
        learner = algo.learner_group._learner
        module = learner.module["default_policy"]
        before = {n: p.detach().clone() for n, p in module.named_parameters()}
        algo.train()
        moved = {n: float((p.detach() - before[n]).abs().max()) for n, p in module.named_parameters()}
        steps[str(critic_lr)] = {
            "optimizers": {k: o.param_groups[0]["lr"] for k, o in learner._named_optimizers.items()},
            "policy_step": max(v for n, v in moved.items() if n.startswith(("encoder.actor_encoder.", "pi."))),
            "critic_step": max(v for n, v in moved.items() if n.startswith(("encoder.critic_encoder.", "vf.")))}
        algo.stop()
    out["critic_lr"] = steps
    ray.shutdown()

    from endurl.envs.adapters import LeaderAdapter
    from endurl.rl.policy import load_policy
    p = load_policy(tmp / "leader" / "policy")
    obs = np.random.default_rng(0).uniform(0, 1, size=(5, 9)).astype(np.float32)
    mean = p.normalized_actions(obs)[:, 0]
    out["rescale_ok"] = bool(np.allclose(LeaderAdapter(None, 260.0).accelerations(p.normalized_actions(obs)), np.clip(3 * mean, -3, 3)))
    out["deterministic"] = bool(np.array_equal(p.normalized_actions(obs), p.normalized_actions(obs)))
    stds = {}
    for name in ("leader", "calm"):
        d = load_policy(tmp / name / "policy").dist_inputs(obs)
        stds[name] = (3 * np.exp(d[:, 1])).tolist()  # [mean, log_std] in RLlib's [-1, 1] actions
    out["action_std"] = stds

    from endurl.experiments.protocol import evaluate
    budget = dict(warmup_steps=300, stabilization_horizon_s=15, window_s=10, response_s=5)
    evals = {}
    for name, pen, pol in (("endurl_safety", 0.05, tmp / "leader"), ("endurl_safety", 0.2, tmp / "follower"),
                           ("endurl_safety", 0.4, tmp / "follower"), ("rl_local", 0.05, tmp / "local")):
        r = evaluate("ring", name, pen, 0, protocol="perturbed", policy=str(pol), **budget)
        m = r.metrics.as_dict()
        evals[f"{name}@{pen}"] = {k: m[k] for k in ("n_rv", "mean_speed", "collisions", "steps", "cav")}
    r1 = evaluate("ring", "endurl_safety", 0.05, 0, protocol="perturbed", policy=str(tmp / "leader"), **budget)
    evals["repeat"] = r1.metrics.window.mean_speed
    out["evals"] = evals
    try:
        evaluate("ring", "endurl_safety", 0.2, 0, protocol="stability", policy=str(tmp / "leader"), **budget)
        out["leader_only_platoon"] = "no error"
    except RuntimeError as e:
        out["leader_only_platoon"] = str(e)
    print("RESULT" + json.dumps(out, default=str))

if __name__ == "__main__":
    main(Path(sys.argv[1]))
'''


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rl")
    return tmp, run_result_script(SCRIPT, str(tmp), file=tmp / "run.py")


@pytest.mark.integration
def test_tiny_training_checkpoints_and_logs_progress(trained):
    tmp, out = trained
    lead = out["leader"]
    assert lead["reused"] is False and lead["iterations_done"] == 2 and lead["env_steps"] >= 800
    assert lead["role"] == "leader" and lead["csc_source"] == "ground_truth_label"
    assert lead["figures"] == ["training_curve"]
    pdir = tmp / "leader" / "policy"
    assert (pdir / "checkpoint" / "learner_group" / "learner" / "rl_module" / "default_policy").is_dir()
    meta = json.loads((pdir / "policy.json").read_text())
    assert meta["obs_size"] == 9 and meta["hidden"] == [64, 32, 16] and meta["reward"] == "safety"
    assert (pdir / "training_curve.png").stat().st_size > 0
    # training.csv: one row per iteration with the critic's fit and the policy's noise
    import pandas as pd

    log = pd.read_csv(pdir / "training.csv")
    assert list(log["iteration"]) == [1, 2] and log["env_steps"].is_monotonic_increasing
    for col in ("return_mean", "vf_explained_var", "vf_loss", "entropy", "action_std_mps2"):
        assert log[col].notna().all(), col
    assert (log["vf_explained_var"] <= 1).all() and (log["action_std_mps2"] > 0).all()
    # return_mean is of the scaled reward the critic fits; return_mean_unscaled of the paper's
    assert log["return_mean_unscaled"].to_numpy() == pytest.approx(log["return_mean"].to_numpy() / 0.02)
    assert meta["ppo"]["vf_clip_param"] == float("inf") and meta["spec"]["reward_scale"] is None


@pytest.mark.integration
def test_initial_action_std_sets_the_exploration_noise_training_starts_from(trained):
    _, out = trained
    # RLlib's default head starts near std 3 m/s² (log-std ≈ 0 on [-1, 1]); one iteration at
    # lr 5e-5 barely moves it, so the calm policy is still near the asked-for 0.3 m/s²
    assert all(0.2 < s < 0.45 for s in out["action_std"]["calm"]), out["action_std"]["calm"]
    assert all(s > 1.5 for s in out["action_std"]["leader"]), out["action_std"]["leader"]
    assert out["calm"]["policy_key"] != out["leader"]["policy_key"]


@pytest.mark.integration
def test_the_safety_policy_drives_alone_and_the_shielded_controller_adds_the_bound(trained):
    _, out = trained
    assert out["safe_approach"] == [False, True]


@pytest.mark.integration
def test_same_configuration_is_reused_not_retrained(trained):
    _, out = trained
    assert out["reuse"]["reused"] is True
    assert out["reuse"]["policy_key"] == out["leader"]["policy_key"]


@pytest.mark.integration
def test_the_same_spec_and_seed_train_the_same_policy(trained):
    # PPO sampling (in sub-env processes), minibatch order and weights are all seeded: a policy
    # retrained from scratch equals the cached one (docs/rl.md, "Reproducing a policy")
    import pandas as pd

    tmp, out = trained
    assert out["anew"]["reused"] is False and out["anew"]["policy_key"] == out["leader"]["policy_key"]
    assert out["retrained_same"] is True
    cols = ["return_mean", "vf_loss", "vf_explained_var"]
    a = pd.read_csv(tmp / "leader" / "policy" / "training.csv")[cols]
    b = pd.read_csv(tmp / "leader_anew" / "policy" / "training.csv")[cols]
    pd.testing.assert_frame_equal(a, b)


@pytest.mark.integration
def test_an_interrupted_training_starts_again_and_gives_the_uninterrupted_policy(trained):
    # restored from its checkpoint, the run would sample other episodes from there on and end
    # with another policy under the same key (docs/rl.md, "Reproducing a policy")
    import pandas as pd

    tmp, out = trained
    assert out["cut_state"]["iterations_done"] == 1 and out["cut_state"]["key"] == out["leader"]["policy_key"]
    assert out["rerun"]["reused"] is False and out["rerun"]["iterations_done"] == 2
    assert any("starts again from iteration 0" in m for m in out["rerun"]["messages"])
    assert out["rerun_same"] is True
    cols = ["iteration", "env_steps", "return_mean", "vf_loss", "vf_explained_var"]
    a = pd.read_csv(tmp / "leader" / "policy" / "training.csv")[cols]
    b = pd.read_csv(tmp / "cut" / "policy" / "training.csv")[cols]
    pd.testing.assert_frame_equal(a, b)


@pytest.mark.integration
def test_followers_train_behind_the_cached_leader(trained):
    tmp, out = trained
    assert out["follower"]["role"] == "follower" and out["follower"]["reused"] is False
    leader_copy = tmp / "follower" / "policy" / "leader" / "policy.json"
    assert json.loads(leader_copy.read_text())["key"] == out["leader"]["policy_key"]
    assert out["local"]["role"] == "local"


@pytest.mark.integration
def test_reloaded_policies_run_in_the_evaluation_protocol(trained):
    _, out = trained
    assert out["rescale_ok"] and out["deterministic"]
    ev = out["evals"]
    assert ev["endurl_safety@0.05"]["n_rv"] == 1
    assert ev["endurl_safety@0.2"]["n_rv"] == 4 and ev["endurl_safety@0.4"]["n_rv"] == 9  # one follower policy
    assert ev["rl_local@0.05"]["n_rv"] == 1
    for e in ev.values():
        if isinstance(e, dict):
            assert e["steps"] > 300 and e["mean_speed"] >= 0
    assert ev["repeat"] == ev["endurl_safety@0.05"]["mean_speed"]  # seeded: the same run twice
    assert "follower policy" in out["leader_only_platoon"]


@pytest.mark.integration
def test_checkpoint_selection_keeps_the_best_validated_checkpoint(trained):
    tmp, out = trained
    assert "needs a validator" in out["no_validator"]
    sel = out["selected"]
    # each checkpoint reached the validator as a loadable policy directory (checkpoint + policy.json)
    assert [s[:2] for s in sel["seen"]] == [[1, True], [2, True]]
    assert sel["selected_iteration"] == 1 and sel["selected_score"] == 0.9
    assert sel["figures"] == ["selection", "training_curve"]
    pdir = tmp / "selected" / "policy"
    meta = json.loads((pdir / "policy.json").read_text())
    assert meta["checkpoint"] == "selected_checkpoint" and meta["iterations_done"] == 2
    rows = (pdir / "selection.csv").read_text().splitlines()
    assert len(rows) == 3 and rows[0].startswith("iteration,score")
    from endurl.rl.policy import read_policy_info
    assert "selected_checkpoint" in str(read_policy_info(pdir).module_dir)
    # the kept checkpoint is iteration 1's, not the last one
    import filecmp
    kept = pdir / "selected_checkpoint" / "learner_group" / "learner" / "rl_module" / "default_policy"
    last = pdir / "checkpoint" / "learner_group" / "learner" / "rl_module" / "default_policy"
    assert filecmp.dircmp(kept, last).diff_files or filecmp.dircmp(kept, last).common_funny
    assert out["selected"]["policy_key"] != out["leader"]["policy_key"]
    assert out["selection_observes_only"]


@pytest.mark.integration
def test_a_follower_selects_its_checkpoints_in_the_platoon(trained):
    _, out = trained
    fs = out["follower_selection"]
    # the leader first (alone), then the follower's checkpoint with the leader beside it
    assert fs["validated"] == [["leader", 0.05, None, False], ["follower", 0.2, "leader", True]]
    assert fs["selected_iteration"] == 1


@pytest.mark.integration
def test_the_protocol_validator_scores_checkpoints_during_training(trained):
    _, out = trained
    header, row = out["validated_rows"].splitlines()
    cols = dict(zip(header.split(","), row.split(",")))
    assert set(cols) >= {"iteration", "score", "war_mean", "ttc_worst_min_s", "mean_speed_min_mps", "stable_runs",
                         "note", "validation_s"}
    assert cols["iteration"] == "1" and cols["stable_runs"] in ("0", "1") and float(cols["validation_s"]) > 0
    # a 1-iteration policy on a 15 s horizon is not eligible: the run keeps its last checkpoint and says so
    if cols["note"] != "eligible":
        assert out["validated"]["selected_iteration"] is None


@pytest.mark.integration
def test_critic_lr_steps_the_value_network_with_an_adam_of_its_own(trained):
    steps = trained[1]["critic_lr"]
    assert steps["None"]["optimizers"] == {"default_policy_default_optimizer": 5e-5}
    assert steps["0.001"]["optimizers"] == {"default_policy_policy": 5e-5, "default_policy_critic": 1e-3}
    # Adam's step is about its lr: RLlib's shared one moves both networks alike, critic_lr ~20× more
    shared, own = steps["None"], steps["0.001"]
    assert shared["critic_step"] < 3 * shared["policy_step"]
    assert own["critic_step"] > 8 * own["policy_step"]


HASH_SCRIPT = r'''
import json, sys
from pathlib import Path

def main(tmp):
    import ray
    from endurl.envs.ring_platoon import follower_agent_ids
    from endurl.rl.loop import _ensure_ray
    _ensure_ray(2)  # as train_policy starts Ray outside a sweep: its workers get the fixed hash seed

    @ray.remote
    def fit(cache):
        from endurl.rl.train import train_policy
        train_policy("endurl_efficiency", penetration=0.2, iterations=2, out_dir=Path(cache) / "follower",
                     cache_dir=cache, num_envs_per_env_runner=2, train_batch_size=400, minibatch_size=100,
                     warmup_steps=50, horizon_steps=200, echo=lambda m: None)
        return {"hash_randomization": sys.flags.hash_randomization,
                "training": (Path(cache) / "follower" / "policy" / "training.csv").read_text()}

    out = ray.get(fit.remote(str(tmp)))
    out["driver_set_order"] = list(set(follower_agent_ids(4)))
    ray.shutdown()
    print("RESULT" + json.dumps(out))

if __name__ == "__main__":
    main(Path(sys.argv[1]))
'''


@pytest.mark.integration
def test_a_follower_trains_the_same_in_processes_of_other_hash_seeds(tmp_path, monkeypatch):
    # RLlib's multi-agent runner iterates sets of agent ids; without a fixed hash seed in the
    # training process the two drivers' seeds would order the agents differently (endurl/rl/envs.py)
    import io

    import pandas as pd

    runs = {}
    for seed in ("1", "2"):
        monkeypatch.setenv("PYTHONHASHSEED", seed)  # the driver's; its Ray workers get HASH_SEED
        runs[seed] = run_result_script(HASH_SCRIPT, str(tmp_path / seed), file=tmp_path / f"hash_{seed}.py")
    assert runs["1"]["driver_set_order"] != runs["2"]["driver_set_order"]  # the drivers do order them apart
    assert runs["1"]["hash_randomization"] == runs["2"]["hash_randomization"] == 0
    cols = ["return_mean", "vf_loss", "vf_explained_var", "entropy"]
    a, b = (pd.read_csv(io.StringIO(runs[s]["training"]))[cols] for s in ("1", "2"))
    assert len(a) == 2
    pd.testing.assert_frame_equal(a, b)
