"""Tests of the tethered-valve tasks (paper appendix "Valve3 Task")."""

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch
from torchrl.envs import GymEnv
from torchrl.envs.utils import check_env_specs

import avail_torchrl.envs  # noqa: F401  (registers the ids)
from avail_torchrl.envs import milestone_sampler as sampler
from avail_torchrl.envs._valve_base import VALVE_REST_Z
from avail_torchrl.envs.scripted import ScriptedValveController, rollout_scripted
from avail_torchrl.envs.torchrl_env import make_valve_env
from avail_torchrl.envs.valve import VALVE_MILESTONES, success_flags, valve_oracle_task

FULL, LITE = "avail_torchrl/ValvePickup-v0", "avail_torchrl/ValvePickupLite-v0"
IDS = (FULL, LITE)
SHAPES = {FULL: (22, 29, 84), LITE: (4, 8, 48)}


def make(env_id, **kwargs):
    return gym.make(env_id, **kwargs).unwrapped


@pytest.mark.parametrize("env_id", IDS)
@pytest.mark.parametrize("pixels", [True, False])
def test_torchrl_specs(env_id, pixels):
    plain = GymEnv(env_id, pixels=pixels)
    check_env_specs(plain, seed=0)
    # GymEnv calls a Dict's "state" entry "observation"; make_valve_env restores "state"
    assert "observation" in plain.observation_spec
    plain.close()
    env = make_valve_env(env_id, pixels=pixels, privileged=True)
    check_env_specs(env, seed=0)
    action_dim, state_dim, size = SHAPES[env_id]
    assert env.action_spec.shape == (action_dim,)
    obs = env.observation_spec
    assert obs["state"].shape == (state_dim,) and obs["state"].dtype == torch.float32
    assert obs["object_state"].shape == (7,)
    assert obs["oracle_milestone"].dtype == torch.int64
    if pixels:
        for cam in ("cam0", "cam1"):
            assert obs[cam].shape == (size, size, 3) and obs[cam].dtype == torch.uint8
    else:
        assert "cam0" not in obs and "cam1" not in obs
    td = env.rollout(3)
    assert not td["next", "done"].any()
    assert td["next", "success_reach"].dtype == torch.bool
    assert (td["next", "oracle_milestone"] == 0).all()  # starts in reach
    assert (td["next", "resets"] == 1).all()
    env.close()


def test_default_observation_has_no_privileged_state():
    env = make(LITE, pixels=False)
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"state"}
    env = make(LITE, pixels=False, privileged_state=True)
    obs, info = env.reset(seed=0)
    assert obs["state"].shape == (15,)
    np.testing.assert_allclose(obs["state"][8:11], info["object_pos"], atol=1e-6)


def test_oracle_cases():
    reach, repo, pick = (VALVE_MILESTONES.index(n) for n in ("reach", "reposition", "pickup"))
    # not centred, hand far -> reach; not centred, hand over it -> reposition; centred -> pickup
    assert valve_oracle_task([0.12, 0.0, 0.03], [-0.1, -0.1, 0.2]) == reach
    assert valve_oracle_task([0.12, 0.0, 0.03], [0.0, 0.0, 0.2]) == repo  # 0.12 < 0.15
    assert valve_oracle_task([0.12, 0.0, 0.03], [0.12, 0.16, 0.03]) == reach  # 0.16 >= 0.15
    assert valve_oracle_task([0.09, 0.0, 0.03], [-0.2, -0.2, 0.3]) == pick  # centred wins
    assert valve_oracle_task([0.0, 0.0, 0.14], [0.0, 0.0, 0.17]) == pick
    # only x, y are read; the arena centre moves the decision
    assert valve_oracle_task([0.12, 0.0, 5.0], [0.12, 0.0, -5.0]) == repo
    assert valve_oracle_task([0.12, 0.0, 0.03], [-0.2, 0.2, 0.2], arena_center=[0.1, 0.0]) == pick
    batch = valve_oracle_task(
        np.array([[0.12, 0, 0.03], [0.12, 0, 0.03], [0.0, 0, 0.03]]),
        np.array([[-0.1, -0.1, 0.2], [0.1, 0.0, 0.1], [0.3, 0.3, 0.3]]),
    )
    assert batch.dtype == np.int64 and batch.tolist() == [reach, repo, pick]


def test_success_flags_thresholds():
    f = success_flags([0.0, 0.0, 0.03], [0.0, 0.0, 0.125])
    assert f == {"success_reach": True, "success_reposition": True, "success_pickup": False}
    f = success_flags([0.0, 0.0, 0.03], [0.0, 0.0, 0.135])
    assert not f["success_reach"]
    assert not success_flags([0.101, 0.0, 0.03], [0, 0, 0])["success_reposition"]
    assert success_flags([0.05, 0.0, 0.13], [0, 0, 0])["success_pickup"]
    assert not success_flags([0.0, 0.0, 0.099], [0, 0, 0])["success_pickup"]  # 0.101 from target


@pytest.mark.parametrize("env_id", IDS)
def test_predicates_on_posed_states(env_id):
    env = make(env_id, pixels=False)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for name in VALVE_MILESTONES:
        _, info = sampler.sample_states(env, name, 4, rng, max_tries=8)
        assert info[f"success_{name}"].all(), name
    # posed failures: valve at the tether's edge on the table, hand away and high
    for _ in range(4):
        mujoco.mj_resetData(env.model, env.data)
        xy = env.sample_valve_xy(rng, (0.11, 0.14))
        env.set_valve_pose([xy[0], xy[1], VALVE_REST_Z])
        env.pose_robot(np.array([-xy[0], -xy[1], 0.25]))
        mujoco.mj_forward(env.model, env.data)
        env.settle(2)
        info = env._get_info()
        assert not (info["success_reach"] or info["success_reposition"] or info["success_pickup"])
        assert info["oracle_milestone"] == VALVE_MILESTONES.index("reach")
    # the valve centred on the table, the hand just above its hub: reach and reposition
    # hold, pickup does not, and the oracle practises pickup next
    mujoco.mj_resetData(env.model, env.data)
    env.set_valve_pose([0.0, 0.0, VALVE_REST_Z])
    env.pose_robot(np.array([0.0, 0.0, VALVE_REST_Z + 0.08]))
    mujoco.mj_forward(env.model, env.data)
    env.settle(2)
    info = env._get_info()
    assert info["success_reach"] and info["success_reposition"] and not info["success_pickup"]
    assert info["oracle_milestone"] == VALVE_MILESTONES.index("pickup")


@pytest.mark.parametrize("env_id", IDS)
def test_tether_holds_under_random_actions_and_pulling(env_id):
    env = make(env_id, pixels=False)
    env.reset(seed=1)
    rng = np.random.default_rng(1)
    lengths = []
    for _ in range(2000):
        _, _, term, trunc, info = env.step(rng.uniform(-1, 1, env.action_space.shape))
        assert not term and not trunc
        lengths.append(np.linalg.norm(info["object_pos"]))
    # adversarial: grasp the valve and pull it to every corner of the workspace
    env.reset(seed=2, options={"hard": True})
    ctrl = ScriptedValveController(env)
    for _ in range(25):
        _, _, _, _, info = env.step(ctrl())
    for corner in [
        (0.25, 0.25, 0.35),
        (-0.25, 0.25, 0.06),
        (-0.25, -0.25, 0.4),
        (0.25, -0.25, 0.1),
    ]:
        for _ in range(8):
            _, _, _, _, info = env.step(env.scripted_action(np.array(corner), 1.0))
            lengths.append(np.linalg.norm(info["object_pos"]))
    assert max(lengths) <= 0.16
    assert max(lengths) > 0.14  # the pull did reach the tether


@pytest.mark.parametrize("env_id", IDS)
def test_same_seed_same_trajectory(env_id):
    actions = np.random.default_rng(3).uniform(-1, 1, (15,) + make(env_id).action_space.shape)

    def run(seed):
        env = make(env_id, pixels=True)
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for a in actions:
            out.append(env.step(a)[0])
        env.close()
        return out

    a, b, c = run(7), run(7), run(8)
    for oa, ob in zip(a, b):
        for k in oa:
            np.testing.assert_array_equal(oa[k], ob[k])
    assert not np.array_equal(a[0]["cam0"], c[0]["cam0"])


@pytest.mark.parametrize("env_id", IDS)
def test_cameras_differ_and_are_not_constant(env_id):
    env = make(env_id)
    obs, _ = env.reset(seed=0)
    c0, c1 = obs["cam0"].astype(np.float32), obs["cam1"].astype(np.float32)
    assert c0.std() > 20 and c1.std() > 20
    assert np.abs(c0 - c1).mean() > 10
    # the valve (green) is visible in both
    for c in (c0, c1):
        green = (c[..., 1] > c[..., 0] + 40) & (c[..., 1] > c[..., 2] + 40)
        assert green.sum() >= 3
    # tendons and sites stay hidden from the agent's cameras
    assert env._scene_option.flags[mujoco.mjtVisFlag.mjVIS_TENDON] == 0
    env.close()


@pytest.mark.parametrize("env_id", IDS)
def test_reset_free_semantics(env_id):
    env = make(env_id, pixels=True)
    obs0, info0 = env.reset(seed=0)
    assert info0["resets"] == 1 and info0["oracle_milestone"] == VALVE_MILESTONES.index("reach")
    rng = np.random.default_rng(0)
    for _ in range(5):
        obs, *_ = env.step(rng.uniform(-1, 1, env.action_space.shape))
    qpos = env.data.qpos.copy()
    obs2, info2 = env.reset(seed=123)
    np.testing.assert_array_equal(env.data.qpos, qpos)
    for k in obs:
        np.testing.assert_array_equal(obs2[k], obs[k])
    assert info2["resets"] == 1
    assert not np.array_equal(obs2["state"], obs0["state"])

    ep = make(env_id, pixels=False, reset_free=False)
    ep.reset(seed=0)
    p0 = ep.object_pos
    ep.reset()
    _, info = ep.reset()
    assert info["resets"] == 3
    assert not np.allclose(ep.object_pos, p0)
    # initial states: valve outside the reposition radius, inside the tether, hand away
    for seed in range(5):
        _, info = ep.reset(seed=seed)
        r = np.linalg.norm(info["object_pos"][:2])
        assert 0.105 < r < 0.15
        assert info["oracle_milestone"] == VALVE_MILESTONES.index("reach")


@pytest.mark.parametrize("env_id", IDS)
def test_scripted_controller_picks_up(env_id):
    for seed in (0, 1):
        out = rollout_scripted(env_id, steps=45, seed=seed, pixels=False)
        flags = out.info
        first = {k: int(np.argmax(flags[f"success_{k}"])) for k in VALVE_MILESTONES}
        assert flags["success_pickup"][-1], (seed, out.phase)
        assert 0 < first["reach"] < first["reposition"] < first["pickup"]
        # the oracle walks the graph: reach, then reposition, then pickup
        oracle = flags["oracle_milestone"]
        assert oracle[0] == 0 and oracle[-1] == 2 and (oracle == 1).any()
        assert out.observations["state"].shape[0] == 46 and out.actions.shape[0] == 45


def test_scripted_rollout_with_noise_and_pixels():
    out = rollout_scripted(LITE, steps=10, seed=0, action_noise=0.3)
    assert out.observations["cam0"].shape == (11, 48, 48, 3)
    assert out.info["success_reach"].dtype == bool and out.info["hand_pos"].shape == (11, 3)


def test_divergence_gives_a_counted_true_reset(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo logs its warning to ./MUJOCO_LOG.TXT
    env = make(LITE, pixels=False)
    env.reset(seed=0)
    env.data.qvel[env._valve_vadr] = 1e20  # blow the physics up
    with pytest.warns(UserWarning, match="diverged"):
        _, _, term, trunc, info = env.step(np.zeros(4, np.float32))
    assert not term and not trunc
    assert info["resets"] == 2
    r = np.linalg.norm(info["object_pos"][:2])
    assert 0.105 < r < 0.15 and info["hand_pos"][2] > 0.15  # a valid initial state
    assert not env._diverged()
