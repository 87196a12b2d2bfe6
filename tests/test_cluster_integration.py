"""A training trial spread over two Ray nodes (docs/sweeps.md, "On a cluster").

Ray's own ``ray.cluster_utils.Cluster`` starts a head of 1 CPU and a second node of 2 CPUs on
this machine; the launcher joins it with ``--address`` and trains a tiny RL+L policy with one
remote env runner of 2 CPUs. The trial's placement group then has a 1-CPU bundle (the learner)
and a 2-CPU one (the env runner) that only the second node can hold, so the env runner must run
there: the policy's record of its nodes says where each part ran.
"""
from __future__ import annotations

import json

import pytest
import yaml
from test_launch_integration import launch

pytestmark = pytest.mark.integration


def test_env_runner_trains_on_the_second_node(tmp_path):
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, connect=False,
                      head_node_args={"num_cpus": 1, "include_dashboard": False})
    try:
        second = cluster.add_node(num_cpus=2)
        cluster.wait_for_nodes()
        sweep = {
            "name": "two-nodes",
            "tracking": {"store": str(tmp_path / "mlruns")},
            "results_dir": str(tmp_path / "results"),
            "stages": {
                "csc": {"enabled": False},
                "train": {"policies": ["rl_local"], "envs": ["ring"], "iterations": 2, "num_env_runners": 1,
                          "cpus_per_env_runner": 2,
                          "ppo": {"train_batch_size": 200, "minibatch_size": 100, "num_envs_per_env_runner": 1}},
                "evaluate": {"enabled": False, "controllers": ["idm"]},
                "stability": {"enabled": False},
            },
        }
        path = tmp_path / "two-nodes.yaml"
        path.write_text(yaml.safe_dump(sweep))
        r = launch(str(path), "--address", cluster.address, timeout=600)
        assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
        assert f"cluster at {cluster.address}, 3 CPUs" in r.stdout
        [meta_file] = (tmp_path / "results" / "two-nodes" / "trials").glob("*/policy.json")
        meta = json.loads(meta_file.read_text())
        print(f"learner on node {meta['learner_node']}, env runner on node {meta['env_runner_nodes']}; "
              f"head {cluster.head_node.node_id}, second node {second.node_id}")
        assert meta["iterations_done"] == 2
        assert meta["env_runner_nodes"] == [second.node_id]
        assert meta["learner_node"] == cluster.head_node.node_id
    finally:
        cluster.shutdown()
