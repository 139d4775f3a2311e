"""ResetFree wrapper and the simulated milestone sampler."""

import gymnasium as gym
import numpy as np
import pytest
import torch

import avail_torchrl.envs  # noqa: F401
from avail_torchrl.envs import ResetFree
from avail_torchrl.envs import milestone_sampler as sampler
from avail_torchrl.envs.valve import VALVE_MILESTONES, valve_oracle_task
from avail_torchrl.milestones.format import load_milestone_set

LITE, FULL = "avail_torchrl/ValvePickupLite-v0", "avail_torchrl/ValvePickup-v0"


def test_reset_free_wrapper_keeps_state_and_masks_time_limit():
    env = ResetFree(gym.make("Pendulum-v1"))  # TimeLimit(200) inside
    obs0, info = env.reset(seed=0)
    assert info["resets"] == 1
    for _ in range(230):
        obs, _, term, trunc, info = env.step(env.action_space.sample())
        assert not term and not trunc
    obs2, info2 = env.reset(seed=5)
    np.testing.assert_array_equal(obs2, obs)
    assert info2["resets"] == 1
    obs3, info3 = env.reset(options={"hard": True})
    assert info3["resets"] == 2 and not np.array_equal(obs3, obs)


def test_reset_free_wrapper_true_reset_after_terminal():
    env = ResetFree(gym.make("CartPole-v1"))
    env.reset(seed=0)
    term = False
    while not term:
        obs, _, term, _, _ = env.step(0)  # always push left: falls within ~10 steps
    obs2, info = env.reset()
    assert info["resets"] == 2 and not np.array_equal(obs2, obs)
    keep = ResetFree(gym.make("CartPole-v1"), reset_on_terminal=False)
    keep.reset(seed=0)
    term = False
    while not term:
        obs, _, term, _, _ = keep.step(0)
    obs2, info = keep.reset()
    np.testing.assert_array_equal(obs2, obs)
    assert info["resets"] == 1


def test_reset_free_wrapper_on_an_episodic_valve_env():
    env = ResetFree(gym.make(LITE, pixels=False, reset_free=False))
    env.reset(seed=0)
    for _ in range(3):
        obs, *_ = env.step(np.ones(4, np.float32))
    obs2, info = env.reset()
    np.testing.assert_array_equal(obs2["state"], obs["state"])
    assert info["resets"] == 1
    with pytest.raises(RuntimeError):
        ResetFree(gym.make("Pendulum-v1")).step(np.zeros(1, np.float32))


def test_reach_examples_cover_the_reach_predicate_along_the_task():
    env = gym.make(LITE, pixels=False)
    env.reset(seed=0)
    obs, info = sampler.sample_states(env, "reach", 40, np.random.default_rng(0))
    obj, hand = info["object_pos"], info["hand_pos"]
    r = np.linalg.norm(obj[:, :2], axis=1)
    assert info["success_reach"].all()
    # the valve anywhere in the tethered range: off-centre (before reposition) and
    # centred (after it: the hand stays at the valve while it is centred and lifted)
    assert (r < 0.08).sum() >= 5 and (r > 0.1).sum() >= 5 and r.max() < 0.15
    # on the table and held up, some of them near the pickup target's height
    assert (obj[:, 2] < 0.04).sum() >= 10 and (obj[:, 2] > 0.07).sum() >= 3
    # the hand hovering away from the grasp, as well as grasping
    d = np.linalg.norm(hand - obj, axis=1)
    assert (d > 0.06).sum() >= 5 and (d < 0.05).sum() >= 5
    # fingers from open to closed; Lite state[3] is a finger's qpos, travel 5 cm
    closure = obs["state"][:, 3] / 0.05
    assert (closure < 0.3).sum() >= 2 and (closure > 0.6).sum() >= 3
    # pickup examples are lifted and held
    _, up = sampler.sample_states(env, "pickup", 5, np.random.default_rng(1))
    assert (up["object_pos"][:, 2] > 0.1).all()


def test_reposition_examples_have_the_hand_anywhere():
    env = gym.make(LITE, pixels=False)
    env.reset(seed=0)
    obs, info = sampler.sample_states(env, "reposition", 40, np.random.default_rng(3))
    obj = info["object_pos"]
    r = np.linalg.norm(obj[:, :2], axis=1)
    assert r.max() < 0.1  # centred in the table plane: the predicate reads nothing else
    # on the table, and held up above the centre (as while it is picked up)
    assert (obj[:, 2] < 0.04).sum() >= 15 and (obj[:, 2] > 0.06).sum() >= 3
    hand_d = np.linalg.norm(info["hand_pos"] - obj, axis=1)
    assert (hand_d < 0.1).sum() >= 5 and (hand_d > 0.15).sum() >= 5  # near and away
    closure = obs["state"][:, 3] / 0.05
    assert (closure < 0.3).sum() >= 3 and (closure > 0.6).sum() >= 3
    # a settled set: no valve is falling
    assert info["success_reposition"].all()


@pytest.mark.parametrize("env_id", [LITE, FULL])
def test_graph_labels_agree_with_the_oracle_except_on_centred_reach_examples(env_id):
    """Each example passes its predicate; its graph label is the oracle's choice, except
    for reach examples with the valve centred, where the oracle practises pickup."""
    assert [m.next for m in sampler.VALVE_GRAPH.milestones] == ["reposition", "pickup", "pickup"]
    env = gym.make(env_id, pixels=False)
    env.reset(seed=0)
    n = 25 if env_id == LITE else 12
    for name in VALVE_MILESTONES:
        _, info = sampler.sample_states(env, name, n, np.random.default_rng(4))
        label = VALVE_MILESTONES.index(
            sampler.VALVE_GRAPH.milestones[sampler.VALVE_GRAPH.index(name)].next
        )
        assert sampler.graph_label(name) == label
        assert info[f"success_{name}"].all(), name
        oracle = valve_oracle_task(info["object_pos"], info["hand_pos"])
        np.testing.assert_array_equal(info["oracle_milestone"], oracle, err_msg=name)
        if name == "reach":
            centred = np.linalg.norm(info["object_pos"][:, :2], axis=1) < 0.1
            assert 0 < centred.sum() < n  # both kinds occur
            np.testing.assert_array_equal(oracle[~centred], label)
            np.testing.assert_array_equal(oracle[centred], VALVE_MILESTONES.index("pickup"))
        else:
            np.testing.assert_array_equal(oracle, label, err_msg=name)


def test_labelled_states_cover_the_conflicting_reach_poses_with_the_oracle_label():
    env = gym.make(LITE, pixels=False)
    env.reset(seed=0)
    obs, label = sampler.labelled_states(env, 60, np.random.default_rng(5))
    assert obs["state"].shape == (60, 8) and label.dtype == np.int64
    assert set(label.tolist()) == {0, 1, 2}
    # replay the same poses to read their ground truth: half random, half reach poses
    rng = np.random.default_rng(5)
    _, rnd = sampler.sample_states(env, "random", 30, rng)
    _, reach = sampler.sample_states(env, "reach", 30, rng)
    obj = np.concatenate([rnd["object_pos"], reach["object_pos"]])
    hand = np.concatenate([rnd["hand_pos"], reach["hand_pos"]])
    np.testing.assert_array_equal(label, valve_oracle_task(obj, hand))
    # reach poses with the valve centred, where the reach examples' graph label is
    # "reposition", occur and are labelled "pickup" as the oracle says
    centred = np.linalg.norm(reach["object_pos"][:, :2], axis=1) < 0.1
    assert reach["success_reach"].all() and centred.sum() >= 8
    assert (label[30:][centred] == VALVE_MILESTONES.index("pickup")).all()
    assert (label[30:][~centred] == VALVE_MILESTONES.index("reposition")).all()


@pytest.mark.parametrize("env_id", [LITE, FULL])
def test_capture_from_env_loads(tmp_path, env_id):
    n = 3 if env_id == LITE else 2
    out = sampler.capture_from_env(env_id, tmp_path / "set", n=n, seed=0, n_labelled=12)
    ms = load_milestone_set(out)
    assert ms.graph.names == VALVE_MILESTONES
    assert [m.next for m in ms.graph.milestones] == ["reposition", "pickup", "pickup"]
    assert ms.graph.horizons.tolist() == [100, 100, 100]
    assert ms.cameras == ("cam0", "cam1")
    size = 48 if env_id == LITE else 84
    assert ms.image_shape == (size, size, 3)
    assert ms.state_dim == (8 if env_id == LITE else 29)
    assert ms.counts() == {name: n for name in VALVE_MILESTONES}
    assert ms.labelled.numel() == 12
    assert (ms.examples["cam0"].float().std() > 10).item()
    # stored labels: each example's next milestone is its graph edge
    assert ms.examples["next_milestone"].tolist() == [1] * n + [2] * n + [2] * n
    # positives of different milestones differ
    assert not torch.equal(ms.positives("reach")["cam0"], ms.positives("pickup")["cam0"][:n])
    with pytest.raises(FileExistsError):
        sampler.capture_from_env(env_id, out, n=1, n_labelled=0)


def test_labelled_states_carry_the_oracle_milestone(tmp_path):
    env = gym.make(LITE, pixels=False)
    env.reset(seed=0)
    _, info = sampler.sample_states(env, "random", 40, np.random.default_rng(2))
    np.testing.assert_array_equal(
        info["oracle_milestone"], valve_oracle_task(info["object_pos"], info["hand_pos"])
    )
    assert len(set(info["oracle_milestone"].tolist())) == 3  # every label occurs
    out = sampler.capture_from_env(
        LITE, tmp_path / "s", n=1, seed=1, n_labelled=30, privileged_state=True
    )
    ms = load_milestone_set(out)
    assert ms.state_dim == 15  # proprioception + valve pose
    lab = ms.labelled
    # valve pose sits in state[8:11]; hand position in state[0:3] (body) -> recompute labels
    # from the stored positions, with the grip site 6 cm below the body origin
    hand = lab["state"][:, 0:3].numpy() - np.array([0.0, 0.0, 0.06])
    obj = lab["state"][:, 8:11].numpy()
    expect = valve_oracle_task(obj, hand)
    assert (lab["next_milestone"].numpy() == expect).all()
