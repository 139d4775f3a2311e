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


def test_reach_examples_are_diverse():
    env = gym.make(LITE, pixels=False)
    env.reset(seed=0)
    obs, info = sampler.sample_states(env, "reach", 30, np.random.default_rng(0))
    r = np.linalg.norm(info["object_pos"][:, :2], axis=1)
    assert info["success_reach"].all()
    # off-centre (the oracle practises reposition there), anywhere out to the tether
    assert r.min() >= 0.1 and r.max() > 0.13 and r.max() < 0.15
    # fingers from open to closed (the reach predicate holds while grasping too);
    # Lite state[3] is a finger's qpos, travel 5 cm
    closure = obs["state"][:, 3] / 0.05
    assert (closure < 0.3).sum() >= 3 and (closure > 0.6).sum() >= 3
    # some grasps lift the valve off the table a little
    assert (info["object_pos"][:, 2] > 0.035).any()
    # pickup examples are lifted and held; reposition examples lie on the table
    _, up = sampler.sample_states(env, "pickup", 5, np.random.default_rng(1))
    _, down = sampler.sample_states(env, "reposition", 5, np.random.default_rng(1))
    assert (up["object_pos"][:, 2] > 0.1).all() and (down["object_pos"][:, 2] < 0.06).all()


def test_reposition_examples_have_the_hand_anywhere():
    env = gym.make(LITE, pixels=False)
    env.reset(seed=0)
    obs, info = sampler.sample_states(env, "reposition", 30, np.random.default_rng(3))
    r = np.linalg.norm(info["object_pos"][:, :2], axis=1)
    assert r.max() < 0.1 and (info["object_pos"][:, 2] < 0.06).all()  # centred, on the table
    hand_d = np.linalg.norm(info["hand_pos"] - info["object_pos"], axis=1)
    assert (hand_d < 0.1).sum() >= 5 and (hand_d > 0.15).sum() >= 5  # near and away
    closure = obs["state"][:, 3] / 0.05
    assert (closure < 0.3).sum() >= 3 and (closure > 0.6).sum() >= 3


@pytest.mark.parametrize("env_id", [LITE, FULL])
def test_every_example_is_consistent_with_the_oracle(env_id):
    """Each example passes its predicate and the oracle's choice there is its graph label."""
    assert [m.next for m in sampler.VALVE_GRAPH.milestones] == ["reposition", "pickup", "pickup"]
    env = gym.make(env_id, pixels=False)
    env.reset(seed=0)
    n = 25 if env_id == LITE else 10
    for name in VALVE_MILESTONES:
        _, info = sampler.sample_states(env, name, n, np.random.default_rng(4))
        label = VALVE_MILESTONES.index(
            sampler.VALVE_GRAPH.milestones[sampler.VALVE_GRAPH.index(name)].next
        )
        assert sampler.graph_label(name) == label
        assert info[f"success_{name}"].all(), name
        oracle = valve_oracle_task(info["object_pos"], info["hand_pos"])
        np.testing.assert_array_equal(oracle, label, err_msg=name)
        np.testing.assert_array_equal(info["oracle_milestone"], label, err_msg=name)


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
    # stored labels: each example's next milestone is its graph edge (the oracle's choice)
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
