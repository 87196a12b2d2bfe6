"""Training on ring lengths drawn per episode (``ring_length_range_m``): each episode restarts SUMO
on a ring drawn from the range with the episode's seed; the same seed draws the same ring."""
import pytest
from conftest import run_result_script

from endurl.envs.ring import RingLeaderEnv, RingRun
from endurl.rl.config import TrainSpec

SCRIPT = r'''
import json
import numpy as np
from endurl.envs.ring import RingLeaderEnv
env = RingLeaderEnv(warmup_steps=30, horizon_steps=10, ring_length_range_m=(220, 270))
out = {"space_high_dx": float(env.observation_space.high[1]), "episodes": []}
for seed in (0, 1, 2, 0):
    obs, info = env.reset(seed=seed)
    for _ in range(10):
        obs, *_ = env.step(np.array([0.0], np.float32))
    state = env.run.state
    gaps = state.gap_m + 5.0  # bumper-to-bumper gap + vehicle length = spacing; spacings sum to the ring
    out["episodes"].append({"length": env.run.ring_length_m, "spacings_m": float(np.sum(gaps)),
                            "in_space": bool(env.observation_space.contains(obs.astype(np.float32)))})
env.close()
print("RESULT" + json.dumps(out))
'''


@pytest.mark.integration
def test_each_episode_draws_its_ring_from_the_range():
    out = run_result_script(SCRIPT, timeout=300)
    lengths = [e["length"] for e in out["episodes"]]
    assert all(220 <= v <= 270 and (2 * v).is_integer() for v in lengths)  # within the range, to 0.5 m
    assert len(set(lengths[:3])) == 3  # three seeds, three rings
    assert lengths[3] == lengths[0]  # the same seed, the same ring
    for e in out["episodes"]:
        assert e["spacings_m"] == pytest.approx(e["length"], abs=0.5)  # SUMO really runs that ring
        assert e["in_space"]
    assert out["space_high_dx"] == pytest.approx(270 / 50)  # observations bounded by the longest ring


def test_a_bad_range_is_refused_before_sumo_starts():
    with pytest.raises(ValueError, match="ring_length_range_m"):
        RingRun(length_range_m=(270, 220))
    with pytest.raises(ValueError, match="density"):
        RingLeaderEnv(ring_length_range_m=(100, 270))  # the shortest ring cannot hold 22 vehicles
    with pytest.raises(ValueError, match="ring_length_range_m: must be"):
        TrainSpec("endurl_safety", ring_length_range_m=[270, 220])
    with pytest.raises(ValueError, match="ring_length_range_m: only a ring role"):
        TrainSpec("rl_global", env="bottleneck", ring_length_range_m=[220, 270])


def test_the_range_reaches_the_env_and_the_key_only_when_set():
    fixed, drawn = TrainSpec("endurl_safety"), TrainSpec("endurl_safety", ring_length_range_m=[220, 270])
    assert "ring_length_range_m" not in fixed.env_config()
    assert drawn.env_config()["ring_length_range_m"] == (220.0, 270.0)
    assert fixed.key() != drawn.key()
    assert fixed.key() == TrainSpec("endurl_safety").key()
