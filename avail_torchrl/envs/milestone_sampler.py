"""Milestone supervision from simulation: pose, settle, check, render, write.

The paper's users "place the robot and object in the desired position and capture a set of
image snapshots" of each milestone (300 per phase in the Valve3 task, appendix). Here a
sampler does the same in the tethered-valve envs: it sets robot and valve qpos in a pose
of the phase, lets the physics settle with the robot holding its pose (a posed grasp is
held while the fingers close, as a person's hand would hold the valve, then let go),
keeps only states whose ground-truth success predicate holds, renders both cameras and
writes the set with :func:`avail_torchrl.milestones.format.write_milestone_set`.

It also writes the paper's "next milestone labels": random settled states, each labelled
with the milestone the oracle task graph (appendix, "Valve3 Task Graph") would practise
from it.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from avail_torchrl.envs._valve_base import (
    HUB_HALF_HEIGHT,
    TETHER_LENGTH,
    VALVE_MILESTONES,
    VALVE_REST_Z,
    ValveEnvBase,
)
from avail_torchrl.milestones.format import Milestone, MilestoneGraph, write_milestone_set

__all__ = [
    "POSERS",
    "VALVE_GRAPH",
    "capture_from_env",
    "pose_pickup",
    "pose_random",
    "pose_reach",
    "pose_reposition",
    "sample_states",
]

#: The Valve3 milestone graph: reach -> reposition -> pickup -> reach, T = 100 (appendix).
VALVE_GRAPH = MilestoneGraph(
    (
        Milestone("reach", "reposition", 100),
        Milestone("reposition", "pickup", 100),
        Milestone("pickup", "reach", 100),
    )
)

# Largest valve distance from the anchor used when posing (inside the 0.15 m tether).
_MAX_R = TETHER_LENGTH - 0.008


def _clear(env: ValveEnvBase) -> None:
    mujoco.mj_resetData(env.model, env.data)
    env.set_valve_gravity(True)


def _yaw(rng: np.random.Generator) -> float:
    return float(rng.uniform(-np.pi, np.pi))


def _hand_yaw(rng: np.random.Generator) -> float:
    return float(rng.uniform(-0.6, 0.6))


def _grasp(env: ValveEnvBase, valve_pos: np.ndarray, rng: np.random.Generator) -> None:
    """Pose a closed grasp of the hub at ``valve_pos``, held weightless while it closes."""
    env.set_valve_pose(valve_pos, _yaw(rng))
    env.pose_robot(valve_pos + [0.0, 0.0, env.grasp_height], closure=1.0, yaw=_hand_yaw(rng))
    env.set_valve_gravity(False)
    mujoco.mj_forward(env.model, env.data)
    env.settle(1)
    env.set_valve_gravity(True)
    env.settle(2)


def pose_reach(env: ValveEnvBase, rng: np.random.Generator) -> str:
    """The hand over the valve, the valve anywhere in the tethered range (reach succeeds)."""
    _clear(env)
    xy = env.sample_valve_xy(rng, (0.0, _MAX_R))
    valve = np.array([xy[0], xy[1], VALVE_REST_Z])
    env.set_valve_pose(valve, _yaw(rng))
    offset = np.array([*rng.uniform(-0.04, 0.04, 2), rng.uniform(env.grasp_height + 0.005, 0.085)])
    env.pose_robot(valve + offset, closure=float(rng.uniform(0.0, 0.3)), yaw=_hand_yaw(rng))
    mujoco.mj_forward(env.model, env.data)
    env.settle(2)
    return "reach"


def pose_reposition(env: ValveEnvBase, rng: np.random.Generator) -> str:
    """The valve dragged near the arena centre, on the table, the hand holding or over it."""
    _clear(env)
    xy = env.sample_valve_xy(rng, (0.0, 0.08))
    valve = np.array([xy[0], xy[1], VALVE_REST_Z])
    if rng.uniform() < 0.7:
        _grasp(env, valve, rng)
    else:
        env.set_valve_pose(valve, _yaw(rng))
        up = np.array([*rng.uniform(-0.02, 0.02, 2), env.grasp_height + rng.uniform(0.01, 0.05)])
        env.pose_robot(valve + up, closure=0.0, yaw=_hand_yaw(rng))
        mujoco.mj_forward(env.model, env.data)
        env.settle(2)
    return "reposition"


def pose_pickup(env: ValveEnvBase, rng: np.random.Generator) -> str:
    """The valve held up near the target (0.2 m above the centre; the tether allows ~0.15 m)."""
    _clear(env)
    xy = env.sample_valve_xy(rng, (0.0, 0.04))
    z = rng.uniform(0.11, np.sqrt(_MAX_R**2 - xy @ xy))
    _grasp(env, np.array([xy[0], xy[1], z]), rng)
    return "pickup"


def pose_random(env: ValveEnvBase, rng: np.random.Generator) -> str:
    """A random settled state: hand anywhere, valve anywhere (sometimes held)."""
    _clear(env)
    u = rng.uniform()
    xy = env.sample_valve_xy(rng, (0.0, _MAX_R))
    valve = np.array([xy[0], xy[1], VALVE_REST_Z])
    if u < 0.25:  # held, anywhere the tether allows
        z = rng.uniform(VALVE_REST_Z, np.sqrt(max(_MAX_R**2 - xy @ xy, VALVE_REST_Z**2)))
        _grasp(env, np.array([xy[0], xy[1], z]), rng)
    else:
        env.set_valve_pose(valve, _yaw(rng))
        if u < 0.5:  # near the valve
            hand = valve + [*rng.uniform(-0.12, 0.12, 2), rng.uniform(0.05, 0.15)]
        else:
            hand = np.array([*rng.uniform(-0.22, 0.22, 2), rng.uniform(0.06, 0.3)])
        env.pose_robot(hand, closure=float(rng.uniform(0.0, 1.0)), yaw=_hand_yaw(rng))
        mujoco.mj_forward(env.model, env.data)
        env.settle(2)
    return "random"


#: A poser per milestone.
POSERS: dict[str, Callable[[ValveEnvBase, np.random.Generator], str]] = {
    "reach": pose_reach,
    "reposition": pose_reposition,
    "pickup": pose_pickup,
}


def _accept(name: str, info: dict[str, Any], env: ValveEnvBase) -> bool:
    if name == "reach":
        return info["success_reach"]
    if name == "reposition":
        # on the table, so that reposition examples are not pickup examples
        return info["success_reposition"] and env.object_pos[2] < VALVE_REST_Z + HUB_HALF_HEIGHT
    if name == "pickup":
        return info["success_pickup"]
    return True


def sample_states(
    env: gym.Env,
    name: str,
    n: int,
    rng: np.random.Generator,
    max_tries: int | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """``n`` settled states of milestone ``name`` (or ``"random"``) that pass its predicate.

    Args:
        env: a ``ValvePickup*`` env (wrappers are unwrapped; it must have been reset).
        name: a milestone of :data:`VALVE_MILESTONES` or ``"random"``.
        n: number of accepted states.
        rng: the generator of the poses.
        max_tries: give up (``RuntimeError``) after this many poses (default ``20 * n``).

    Returns:
        ``(observations, info)``: stacked observation arrays ``(n, ...)`` and the ground
        truth of each state (``success_*``, ``oracle_milestone``, ``hand_pos``,
        ``object_pos``).

    Example:
        >>> import numpy as np, gymnasium as gym, avail_torchrl.envs
        >>> env = gym.make("avail_torchrl/ValvePickupLite-v0", pixels=False)
        >>> _ = env.reset(seed=0)
        >>> obs, info = sample_states(env, "pickup", 2, np.random.default_rng(0))
        >>> bool(info["success_pickup"].all())
        True
    """
    base: ValveEnvBase = env.unwrapped  # type: ignore[assignment]
    poser = pose_random if name == "random" else POSERS[name]
    obs_list, info_list = [], []
    tries, limit = 0, max_tries or 20 * n
    while len(obs_list) < n:
        tries += 1
        if tries > limit:
            raise RuntimeError(f"{name}: only {len(obs_list)} of {n} poses passed in {limit} tries")
        poser(base, rng)
        info = base._get_info()
        if not _accept(name, info, base) or base.tether_length > TETHER_LENGTH + 0.01:
            continue
        obs_list.append(base._get_obs())
        info_list.append(info)
    keys = ("success_reach", "success_reposition", "success_pickup", "oracle_milestone")
    obs = {k: np.stack([o[k] for o in obs_list]) for k in obs_list[0]}
    infos = {k: np.array([i[k] for i in info_list]) for k in keys}
    infos["hand_pos"] = np.stack([i["hand_pos"] for i in info_list])
    infos["object_pos"] = np.stack([i["object_pos"] for i in info_list])
    return obs, infos


def capture_from_env(
    env_id: str,
    out_dir: str | os.PathLike,
    n: int = 300,
    seed: int = 0,
    *,
    n_labelled: int | None = None,
    overwrite: bool = False,
    **env_kwargs: Any,
) -> Path:
    """Sample a milestone set of a tethered-valve env and write it.

    Writes ``n`` examples per milestone of :data:`VALVE_GRAPH` (reach -> reposition ->
    pickup -> reach, horizon 100; appendix: 300 per phase), each with both cameras and the
    env's ``state``, plus ``n_labelled`` random settled states grouped by the oracle task
    graph's milestone (the task predictor's extra "next milestone" labels).

    Args:
        env_id: a gymnasium id, e.g. ``"avail_torchrl/ValvePickup-v0"``.
        out_dir: destination folder of the set.
        n: examples per milestone.
        seed: seed of the poses (same seed, same set).
        n_labelled: random labelled states (default ``n``; 0 for none).
        overwrite: replace an existing set at ``out_dir``.
        **env_kwargs: for ``gym.make`` (e.g. ``image_size``, ``privileged_state=True`` to
            store the valve pose in ``state`` for state-only runs). ``pixels`` must stay on.

    Returns:
        The set's folder.

    Example:
        >>> import tempfile, os
        >>> from avail_torchrl.milestones.format import load_milestone_set
        >>> out = capture_from_env("avail_torchrl/ValvePickupLite-v0",
        ...                        os.path.join(tempfile.mkdtemp(), "set"), n=2)
        >>> load_milestone_set(out).graph.names
        ('reach', 'reposition', 'pickup')
    """
    if not env_kwargs.get("pixels", True):
        raise ValueError("a milestone set needs the cameras: pixels must be True")
    env_kwargs["pixels"] = True
    env = gym.make(env_id, **env_kwargs)
    try:
        env.reset(seed=seed)
        base: ValveEnvBase = env.unwrapped  # type: ignore[assignment]
        rng = np.random.default_rng(seed)
        cams = base.cameras
        examples: dict[str, dict[str, np.ndarray]] = {}
        for name in VALVE_MILESTONES:
            obs, _ = sample_states(env, name, n, rng)
            examples[name] = {k: obs[k] for k in (*cams, "state")}
        labelled = []
        n_lab = n if n_labelled is None else n_labelled
        if n_lab > 0:
            obs, info = sample_states(env, "random", n_lab, rng)
            for z, name in enumerate(VALVE_MILESTONES):
                sel = info["oracle_milestone"] == z
                if sel.any():
                    labelled.append((name, {k: obs[k][sel] for k in (*cams, "state")}))
        return write_milestone_set(out_dir, VALVE_GRAPH, examples, labelled, overwrite=overwrite)
    finally:
        env.close()
