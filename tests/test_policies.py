"""The shipped policy set (policies/): framework-free actors that load by path, give the actions
recorded beside them, equal RLlib's module bit for bit, drive a real SUMO evaluation, register in
MLflow on first use, and are refused before any work when a file is missing or corrupt."""
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT, run_job, run_result_script

from endurl.rl.policy import ACTOR_FILE, POLICY_FILE, check_observations, load_policy, read_actor

SHIPPED = ROOT / "policies"
SHIPPED_DIRS = sorted(p.parent for p in SHIPPED.glob("*/*/policy.json"))
MAX_SHIPPED_BYTES = 10 * 1024 * 1024


def test_the_shipped_set_is_what_its_readme_lists_and_within_10_mb():
    import re

    names = {f"{p.parent.name}/{p.name}" for p in SHIPPED_DIRS}
    listed = set(re.findall(r"^\| `((?:ring|bottleneck)/[\w-]+)` \|", (SHIPPED / "README.md").read_text(), re.MULTILINE))
    assert listed and names == listed
    size = sum(f.stat().st_size for f in SHIPPED.rglob("*") if f.is_file())
    assert size <= MAX_SHIPPED_BYTES
    for d in SHIPPED_DIRS:  # the deployable files only: no RLlib checkpoint
        assert not (d / "checkpoint").exists() and (d / ACTOR_FILE).is_file()


@pytest.mark.parametrize("policy_dir", SHIPPED_DIRS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_every_shipped_policy_loads_and_gives_the_action_recorded_beside_it(policy_dir):
    meta = json.loads((policy_dir / POLICY_FILE).read_text())
    policy = load_policy(policy_dir)
    got = policy.normalized_actions(check_observations(policy.obs_size))
    np.testing.assert_allclose(got, np.array(meta["check"]["normalized_actions"]), rtol=1e-6, atol=1e-7)
    assert meta["trained_at"]["git_commit"] and meta["key"] and meta["spec"]
    assert meta["observation_space"]["shape"] == [policy.obs_size]
    if meta.get("leader"):  # a follower names the leader it trained behind, shipped beside it
        leader = json.loads((policy_dir / meta["leader"] / POLICY_FILE).read_text())
        assert leader["role"] == "leader" and leader["controller"] == meta["controller"]
    if meta.get("csc_file"):
        assert (policy_dir / meta["csc_file"]).is_file()


def test_a_loaded_actor_equals_rllibs_module_bit_for_bit(tmp_path):
    import torch
    from ray.rllib.algorithms.ppo import PPOConfig

    from endurl.envs.adapters import LeaderAdapter
    from endurl.rl.config import MODULE_ID, model_config

    adapter = LeaderAdapter(None, 260.0)
    spec = PPOConfig().get_default_rl_module_spec()
    spec.observation_space, spec.action_space = adapter.observation_space, adapter.action_space
    spec.model_config = model_config("leader")
    module = spec.build()
    d = tmp_path / "leader"
    module.save_to_path(str(d / "checkpoint" / "learner_group" / "learner" / "rl_module" / MODULE_ID["leader"]))
    (d / POLICY_FILE).write_text(json.dumps({"controller": "endurl_safety", "role": "leader", "module_id":
                                             MODULE_ID["leader"], "obs_size": 9}))
    from endurl.rl.policy import export_actor, read_policy_info

    state = torch.random.get_rng_state()
    export_actor(read_policy_info(d))  # what training writes beside its kept checkpoint
    assert torch.equal(torch.random.get_rng_state(), state)  # training's random state untouched
    shipped = tmp_path / "shipped"  # policy.json + actor.npz only: no RLlib checkpoint
    shipped.mkdir()
    for f in (POLICY_FILE, ACTOR_FILE):
        shutil.copy(d / f, shipped / f)
    from_checkpoint = load_policy(d)  # RLlib's module, built as training builds it
    state = torch.random.get_rng_state()
    from_actor = load_policy(shipped)
    assert torch.equal(torch.random.get_rng_state(), state)  # loading the shipped actor draws nothing
    for n in (1, 5, 64, 257):
        obs = np.random.default_rng(n).normal(size=(n, 9)).astype(np.float32)
        with torch.no_grad():
            ref = module.forward_inference({"obs": torch.from_numpy(obs)})["action_dist_inputs"].numpy()
        assert np.array_equal(from_actor.dist_inputs(obs), ref) and np.array_equal(from_checkpoint.dist_inputs(obs), ref)
        assert np.array_equal(from_actor.normalized_actions(obs), ref[:, :1])


@pytest.mark.parametrize("policy_dir", SHIPPED_DIRS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_the_numpy_forward_equals_the_torch_forward_to_float32_rounding(policy_dir):
    from endurl.rl.policy import actor_forward, read_actor

    torch_forward = load_policy(policy_dir)
    numpy_forward = load_policy(policy_dir, forward="numpy")
    assert numpy_forward._torch is None  # torch is not called
    for n in (1, 13, 200):
        obs = np.random.default_rng(n).uniform(-1.0, 2.0, size=(n, torch_forward.obs_size)).astype(np.float32)
        ref = torch_forward.dist_inputs(obs)
        out = numpy_forward.dist_inputs(obs)
        assert out.dtype == np.float32 and out.shape == ref.shape
        np.testing.assert_allclose(out, ref, rtol=0, atol=2e-6)
    layers = read_actor(policy_dir / ACTOR_FILE)
    w, b = layers[-1]  # the head alone is the affine map it says
    x = np.ones((1, w.shape[1]), np.float32)
    np.testing.assert_allclose(actor_forward([(w, b)], x), x @ w.T + b)
    with pytest.raises(ValueError, match="policy_forward"):
        load_policy(policy_dir, forward="jax")


def test_a_shipped_policy_drives_a_short_real_sumo_evaluation():
    leader = SHIPPED / "ring" / "safety-leader"
    out = run_result_script(f"""
import json
from endurl.experiments.protocol import evaluate
from endurl.rl.controller import LearnedRVController, resolve_policies
r = evaluate("ring", "endurl_safety", 0.05, 0, protocol="perturbed", policy="{leader}",
             warmup_steps=300, stabilization_horizon_s=15, window_s=10, response_s=5)
m = r.metrics.as_dict()
ctrl = LearnedRVController("endurl_safety", resolve_policies("endurl_safety", "ring", "{leader}"), 260.0)
print("RESULT" + json.dumps({{"rvs": m["n_rv"], "speed": m["mean_speed"], "collisions": m["collisions"],
                             "csc": ctrl.csc_source}}))
""", timeout=600)
    assert out["rvs"] == 1 and out["speed"] > 0 and out["collisions"] == 0
    assert out["csc"] == "classifier"  # the CSC shipped with the policy, not the label fallback


def _copy_shipped(tmp_path: Path) -> Path:
    """A shipped leader and a follower behind it (the leader's actor under a follower's
    policy.json: what the checks read is the same files)."""
    dst = tmp_path / "policies" / "ring"
    shutil.copytree(SHIPPED / "ring" / "safety-leader", dst / "safety-leader")
    shutil.copytree(SHIPPED / "ring" / "safety-leader", dst / "safety-follower")
    meta = json.loads((dst / "safety-follower" / POLICY_FILE).read_text())
    meta.update(role="follower", leader="../safety-leader", key=meta["key"].replace("leader", "follower"))
    (dst / "safety-follower" / POLICY_FILE).write_text(json.dumps(meta))
    return dst


def _sweep(tmp_path: Path, follower: Path) -> Path:
    f = tmp_path / "eval.yaml"
    f.write_text(f"""name: shipped-check
tracking: {{store: {tmp_path / 'store'}}}
results_dir: {tmp_path / 'results'}
stages:
  evaluate:
    envs: {{ring: {{densities: [84.615]}}}}
    controllers: [endurl_safety]
    penetrations: [0.05]
    seeds: [0]
    steps_scale: 0.05
    policies: {{endurl_safety: {follower}}}
""")
    return f


@pytest.mark.parametrize("damage", ["corrupt actor", "missing actor", "missing leader", "bad json"])
def test_a_missing_or_corrupt_shipped_file_is_refused_before_any_work(tmp_path, damage):
    ring = _copy_shipped(tmp_path)
    follower, leader = ring / "safety-follower", ring / "safety-leader"
    broken = {"corrupt actor": leader / ACTOR_FILE, "missing actor": follower / ACTOR_FILE,
              "missing leader": leader / POLICY_FILE, "bad json": follower / POLICY_FILE}[damage]
    if damage == "corrupt actor":
        broken.write_bytes(broken.read_bytes()[:200])
    elif damage == "bad json":
        broken.write_text("{not json")
    else:
        broken.unlink()
    res = run_job("jobs/launch.py", str(_sweep(tmp_path, follower)), timeout=300)
    assert res.returncode == 2, res.stdout + res.stderr
    lines = [ln for ln in res.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and str(broken) in lines[0], res.stderr
    assert not (tmp_path / "results").exists() and not (tmp_path / "store").exists()  # nothing started


def test_read_actor_names_the_file_and_what_is_wrong(tmp_path):
    good = SHIPPED / "ring" / "safety-leader" / ACTOR_FILE
    layers = read_actor(good, 9)
    assert len(layers) == 4 and layers[-1][0].shape[0] == 2  # three hidden layers and the [mean, log_std] head
    with pytest.raises(ValueError, match=r"after 7 inputs"):
        read_actor(good, 7)
    bad = tmp_path / ACTOR_FILE
    np.savez(bad, weight_0=np.zeros((2, 9), np.float32), bias_0=np.zeros(2, np.float32),
             weight_1=np.full((2, 2), np.nan, np.float32), bias_1=np.zeros(2, np.float32))
    with pytest.raises(ValueError, match=rf"{bad}.*non-finite"):
        read_actor(bad, 9)


def test_a_sweep_registers_a_shipped_policy_once_and_models_uri_resolves_it(tmp_path):
    from mlflow import MlflowClient

    from endurl.experiments.tracking.registry import Registry, registered_model_dir
    from endurl.experiments.tracking.store import tracking_uri
    from endurl.rl.controller import resolve_policies

    ring = _copy_shipped(tmp_path)
    store = tmp_path / "store"
    store.mkdir()
    uri = tracking_uri(store)
    client = MlflowClient(tracking_uri=uri, registry_uri=uri)
    exp = client.create_experiment("shipped", artifact_location=str(store / "artifacts"))
    registry = Registry(client, "shipped-check")
    mv, new = registry.register_shipped(ring / "safety-follower", exp)
    again, new_again = registry.register_shipped(ring / "safety-follower", exp)
    assert new and not new_again and again.version == mv.version and mv.name == "endurl-ring-safety-follower"
    assert mv.tags["policy_key"] == json.loads((ring / "safety-follower" / POLICY_FILE).read_text())["key"]
    files = registered_model_dir("models:/endurl-ring-safety-follower@shipped", uri)
    roles = resolve_policies("endurl_safety", "ring", str(files))  # the follower with its leader inside
    assert set(roles) == {"follower", "leader"}
    obs = check_observations(9)
    assert np.array_equal(load_policy(roles["leader"]).normalized_actions(obs),
                          load_policy(ring / "safety-leader").normalized_actions(obs))


def test_a_sweep_asks_for_the_numpy_forward_and_the_controller_gets_it(tmp_path):
    from endurl.experiments.protocol.controllers import make_controller
    from endurl.experiments.sweeps.loading import parse_sweep
    from endurl.experiments.sweeps.plan import build_plan
    from endurl.sim.networks import RingNetwork

    leader = SHIPPED / "ring" / "safety-leader"
    ctrl = make_controller("endurl_safety", "ring", RingNetwork(), policy=str(leader), policy_forward="numpy")
    assert ctrl.leader._torch is None
    with pytest.raises(ValueError, match="policy_forward"):
        make_controller("endurl_safety", "ring", RingNetwork(), policy=str(leader), policy_forward="fast")

    def trials(**evaluate):
        sweep = parse_sweep({"name": "fwd", "stages": {"evaluate": {
            "envs": {"ring": {"densities": [85]}}, "controllers": ["idm", "endurl_safety"], "penetrations": [0.05],
            "seeds": [0], "policies": {"endurl_safety": str(leader)}, **evaluate}}})
        return {t.params["controller"]: t for sp in build_plan(sweep) for t in sp.trials}

    default, numpy = trials(), trials(policy_forward="numpy")
    assert "policy_forward" not in default["endurl_safety"].params  # the keys of earlier sweeps stand
    assert numpy["endurl_safety"].params["policy_forward"] == "numpy"
    assert numpy["endurl_safety"].key != default["endurl_safety"].key and numpy["idm"].key == default["idm"].key


def test_one_controller_drives_its_ring_and_its_bottleneck_policy_in_one_sweep():
    from endurl.experiments.sweeps.loading import parse_sweep
    from endurl.experiments.sweeps.plan import build_plan
    from endurl.experiments.sweeps.schema import SweepError

    ring, bottleneck = str(SHIPPED / "ring" / "safety-leader"), str(SHIPPED / "bottleneck" / "safety")

    def sweep(policies):
        return parse_sweep({"name": "per-env", "stages": {"evaluate": {
            "envs": {"ring": {"densities": [85]}, "bottleneck": {"inflows": [3600]}},
            "controllers": ["idm", "endurl_safety"], "penetrations": [0.05], "seeds": [0],
            "policies": {"endurl_safety": policies}}}})

    trials = [t for sp in build_plan(sweep({"ring": ring, "bottleneck": bottleneck})) for t in sp.trials]
    used = {t.params["env"]: t.params["policy"] for t in trials if t.params["controller"] == "endurl_safety"}
    assert used == {"ring": ring, "bottleneck": bottleneck}
    with pytest.raises(SweepError, match=r"stages\.evaluate\.policies\.endurl_safety: .*no policy for it"):
        sweep({"ring": ring})
