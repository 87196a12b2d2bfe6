"""Observations of the learned RVs and their CSC stage sources on hand-made ring states
(docs/method.md §4, §5, §3; pure, no SUMO)."""
import numpy as np
import pytest

from endurl.csc.labels import CongestionStage as C
from endurl.csc.model import CongestionStageClassifier, CSCNet
from endurl.csc.observation import zone_observations
from endurl.envs import observations as O
from endurl.sim.session import VehicleState


def ring_state(x, v, kind, L):
    """A single-lane ring state built like SumoSession._read (5 m cars)."""
    x, v, kind = np.asarray(x, float), np.asarray(v, float), np.asarray(kind, np.int8)
    n = len(x)
    order = x.argsort()
    leader = np.empty(n, dtype=np.int64)
    leader[order[:-1]], leader[order[-1]] = order[1:], order[0]
    gap = (x[leader] - x) % L - 5.0
    follower = np.empty(n, dtype=np.int64)
    follower[leader] = np.arange(n)
    ids = [f"v{i}" for i in range(n)]
    return VehicleState(time_s=0.0, ids=ids, kind=kind, x_m=x, lane=np.zeros(n, np.int64), speed_mps=v,
                        accel_mps2=np.zeros(n), leader=leader, gap_m=gap, follower=follower,
                        follower_gap_m=gap[follower], fuel_mg_per_s=np.full(n, np.nan),
                        index={s: i for i, s in enumerate(ids)})


L = 100.0
# vehicles at 0 (RV), 8 (RV), 17 (RV), 30, 60, 90 m; the platoon is 0 → 8 → 17 (leader at 17)
STATE = ring_state([0.0, 8.0, 17.0, 30.0, 60.0, 90.0], [4.0, 5.0, 6.0, 7.0, 8.0, 3.0], [1, 1, 1, 0, 0, 0], L)


def test_leader_observation_worked():
    obs = O.leader_observations(STATE, np.array([2]), np.array([C.FORMING]))
    # v/10 = 0.6; Δx = 30 − 17 = 13 m front-to-front → 0.26; (7 − 6)/10 = 0.1; one-hot Forming
    assert obs.shape == (1, 9) and obs.dtype == np.float32
    assert np.allclose(obs[0, :3], [0.6, 0.26, 0.1])
    assert obs[0, 3:].tolist() == [0, 1, 0, 0, 0, 0]
    assert O.leader_observation_space(L).contains(obs[0])


def test_rl_local_observation_worked():
    obs = O.rl_local_observations(STATE, np.array([0]))
    # [4/15, (5 − 4)/15, (8 − 0 − 5)/270]
    assert np.allclose(obs[0], [4 / 15, 1 / 15, 3 / 270])


def test_platoon_order_front_first():
    assert O.platoon_order(STATE).tolist() == [2, 1, 0]
    no_rv = ring_state([0.0, 50.0], [1.0, 1.0], [0, 0], L)
    assert O.platoon_order(no_rv).tolist() == []


def test_follower_observation_worked():
    obs = O.follower_observations(STATE, np.array([2, 1, 0]), L)
    assert obs.shape == (2, O.FOLLOWER_OBS_SIZE)
    # follower 1 (x 8, v 5): ahead is the leader (x 17, v 6): Δx 9 → 0.18, Δv 0.1; head: 9/100, 0.1;
    # relative speeds to members (6, 5, 4) − 5 = (1, 0, −1): mean 0, max |.| 0.1
    assert np.allclose(obs[0], [0.5, 0.18, 0.1, 0.09, 0.1, 0.0, 0.1])
    # follower 2 (x 0, v 4): ahead x 8 v 5; head x 17 v 6; members − 4 = (2, 1, 0): mean 1 → 0.1, max 0.2
    assert np.allclose(obs[1], [0.4, 0.16, 0.1, 0.17, 0.2, 0.1, 0.2])
    assert all(O.follower_observation_space(L).contains(o) for o in obs)


def test_classifier_stages_match_the_torch_classifier():
    import torch

    torch.manual_seed(0)
    clf = CongestionStageClassifier(CSCNet())
    src = O.make_stage_source(clf)
    assert src.name == "classifier"
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, size=(200, 20)).astype(np.float32)
    assert np.array_equal(clf.predict(obs), clf.logits(obs).argmax(axis=1))  # numpy forward == torch's
    rv = np.array([0, 2])
    assert np.array_equal(src.stages(STATE, rv, L), clf.predict(zone_observations(STATE, rv, L)))


def test_label_fallback_is_flagged_and_labels_the_zone_now():
    src = O.make_stage_source(None)
    assert src.name == "ground_truth_label"
    # RV at 0 sees 8, 17, 30 within 50 m: spacings 8, 9, 13 grow by > 5 % each → Leaving
    assert src.stages(STATE, np.array([0]), L).tolist() == [C.LEAVING]
    with pytest.raises(ValueError, match="csc"):
        O.make_stage_source(3.14)
