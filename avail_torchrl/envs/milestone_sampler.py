"""Milestone supervision from simulation: pose, settle, check, render, write.

The paper's users "place the robot and object in the desired position and capture a set of
image snapshots" of each milestone (300 per phase in the Valve3 task, appendix). Here a
sampler does the same in the tethered-valve envs: it sets robot and valve qpos in a pose
of the phase, lets the physics settle with the robot holding its pose (a posed grasp is
held while the fingers close, as a person's hand would hold the valve, then let go),
keeps only states whose ground-truth success predicate holds, renders both cameras and
writes the set with :func:`avail_torchrl.milestones.format.write_milestone_set`.

Each milestone's examples cover its ground-truth success region as it occurs along the
task, as a person showing "the hand is at the valve" or "the valve is centred" would show
it in the poses the task passes through: the reach predicate (hand within 0.1 m of the
valve) keeps holding while the hand grasps, drags and lifts the valve, so reach examples
show the valve anywhere, on the table or held up, with the hand hovering or grasping; the
reposition predicate (valve within 0.1 m of the centre in the plane) reads only the valve,
so reposition examples show the centred valve with the hand anywhere, or held up above the
centre at any height the tether allows (some of those are pickup successes too, as on the
task's way up).

It also writes the paper's "next milestone labels" (:func:`labelled_states`): states,
half random and half posed as reach examples, each labelled with the milestone the oracle
task graph (appendix, "Valve3 Task Graph") would practise from it. Every reposition and
pickup example's graph label (its ``next`` milestone in :data:`VALVE_GRAPH`) is the
oracle's choice at its state; reach examples with the valve centred are labelled
``reposition`` by the graph where the oracle practises pickup, and the labelled states,
which include such poses with the oracle's label, are what tells the task predictor so
(measured in ``bench/task_predictor.py``).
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
    ORACLE_CENTERED,
    SUCCESS_RADIUS,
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
    "graph_label",
    "labelled_states",
]

#: The Valve3 milestone graph: reach -> reposition -> pickup -> pickup, T = 100 (appendix).
#: The edges follow the appendix's oracle task graph: while the valve is centred the
#: oracle keeps practising pickup, so pickup's next milestone is pickup (a self-loop, not
#: a sink: every milestone names a next one).
VALVE_GRAPH = MilestoneGraph(
    (
        Milestone("reach", "reposition", 100),
        Milestone("reposition", "pickup", 100),
        Milestone("pickup", "pickup", 100),
    )
)

# Largest valve distance from the anchor used when posing (inside the 0.15 m tether).
_MAX_R = TETHER_LENGTH - 0.008
# Reposition examples keep the valve within this radius (inside the 0.1 m predicate).
_CENTRE_R = ORACLE_CENTERED - 0.01
# Hovering reach examples keep the hand within this distance of the valve (inside the 0.1 m
# predicate; the margin covers the hand's drift while the pose settles).
_REACH_R = SUCCESS_RADIUS - 0.005


def _clear(env: ValveEnvBase) -> None:
    mujoco.mj_resetData(env.model, env.data)
    env.set_valve_gravity(True)


def _yaw(rng: np.random.Generator) -> float:
    return float(rng.uniform(-np.pi, np.pi))


def _hand_yaw(rng: np.random.Generator) -> float:
    return float(rng.uniform(-0.6, 0.6))


def _grasp(
    env: ValveEnvBase,
    valve_pos: np.ndarray,
    rng: np.random.Generator,
    closure: float = 1.0,
) -> None:
    """Pose a grasp of the hub at ``valve_pos``, held weightless while it closes."""
    env.set_valve_pose(valve_pos, _yaw(rng))
    env.pose_robot(valve_pos + [0.0, 0.0, env.grasp_height], closure=closure, yaw=_hand_yaw(rng))
    env.set_valve_gravity(False)
    mujoco.mj_forward(env.model, env.data)
    env.settle(1)
    env.set_valve_gravity(True)
    env.settle(2)


def _hover(env: ValveEnvBase, valve: np.ndarray, hand: np.ndarray, closure: float, rng) -> None:
    """The valve at rest at ``valve``, the hand posed at ``hand`` (no grasp), settled."""
    env.set_valve_pose(valve, _yaw(rng))
    env.pose_robot(hand, closure=closure, yaw=_hand_yaw(rng))
    mujoco.mj_forward(env.model, env.data)
    env.settle(2)


def _hand_near(valve: np.ndarray, rng: np.random.Generator, lowest: float) -> np.ndarray:
    """A grasp-point position uniform in the part of the reach ball above ``lowest``.

    The ball is the reach predicate's (``_REACH_R`` < 0.1 m around the valve centre); the
    offset is at least ``lowest`` above the centre so the hand hovers over the hub and
    prongs rather than being posed inside them.
    """
    while True:
        offset = rng.uniform([-_REACH_R, -_REACH_R, lowest], [_REACH_R, _REACH_R, _REACH_R])
        if offset @ offset < _REACH_R**2:
            return valve + offset


def _lifted_z(xy: np.ndarray, rng: np.random.Generator) -> float:
    """A held valve's height: uniform from the table up to where the tether stops it."""
    top = np.sqrt(max(_MAX_R**2 - xy @ xy, 0.0))
    return float(rng.uniform(VALVE_REST_Z, max(VALVE_REST_Z, top)))


def pose_reach(
    env: ValveEnvBase, rng: np.random.Generator, radius: tuple[float, float] = (0.0, _MAX_R)
) -> str:
    """The hand at the valve, wherever the task has the valve (the reach predicate holds).

    The reach predicate (hand within 0.1 m of the valve) keeps holding while the hand
    grasps, drags and lifts the valve, so the examples show the hand at the valve as it
    occurs along the whole task: the valve anywhere in the tethered range (uniform over
    the disc, so about half of them centred), with the hand hovering anywhere in the
    predicate's ball above the hub with any finger closure (45 %), grasping the valve on
    the table (20 %) or holding it up (35 %): anywhere the tether allows, or near the
    centre on the way up to the pickup target, as the task lifts it.

    The graph label of these examples is ``reposition``; where the valve is centred the
    oracle practises pickup instead. Those are the only examples of the set whose graph
    label differs from the oracle's choice; the set's extra labelled states include such
    poses with the oracle's label (:func:`labelled_states`). ``radius`` bounds the valve's
    distance from the centre (the lifted-over-the-centre poses excepted).
    """
    _clear(env)
    xy = env.sample_valve_xy(rng, radius)
    valve = np.array([xy[0], xy[1], VALVE_REST_Z])
    u = rng.uniform()
    if u < 0.45:
        hand = _hand_near(valve, rng, env.grasp_height + 0.005)
        _hover(env, valve, hand, float(rng.uniform(0.0, 1.0)), rng)
        return "reach"
    if u >= 0.825:  # lifted over the centre, as on the way to the pickup target
        xy = env.sample_valve_xy(rng, (0.0, 0.05))
        valve[:2] = xy
    if u >= 0.65:
        valve[2] = _lifted_z(xy, rng)
    _grasp(env, valve, rng, closure=float(rng.uniform(0.6, 1.0)))
    return "reach"


def pose_reposition(env: ValveEnvBase, rng: np.random.Generator) -> str:
    """The valve centred, the hand anywhere (reposition succeeds, oracle: pickup).

    The reposition predicate reads only the valve's position in the table plane (within
    0.1 m of the centre), so the valve lies centred on the table with the hand anywhere
    -- holding the hub (20 %), near it (25 %) or anywhere in the workspace (30 %), any
    finger closure -- or is held up above the centre (25 %) at any height the tether
    allows, as while it is being picked up (some of these are pickup successes too).
    """
    _clear(env)
    xy = env.sample_valve_xy(rng, (0.0, _CENTRE_R))
    valve = np.array([xy[0], xy[1], VALVE_REST_Z])
    u = rng.uniform()
    if u < 0.45:
        if u >= 0.2:
            valve[2] = _lifted_z(xy, rng)
        _grasp(env, valve, rng, closure=float(rng.uniform(0.6, 1.0)))
        return "reposition"
    if u < 0.7:
        hand = _hand_near(valve, rng, env.grasp_height + 0.005)
    else:
        hand = np.array([*rng.uniform(-0.22, 0.22, 2), rng.uniform(0.06, 0.3)])
    _hover(env, valve, hand, float(rng.uniform(0.0, 1.0)), rng)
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


def graph_label(name: str) -> int:
    """Index (in :data:`VALVE_MILESTONES`) of milestone ``name``'s next one in :data:`VALVE_GRAPH`.

    Example:
        >>> [graph_label(z) for z in ("reach", "reposition", "pickup")]
        [1, 2, 2]
    """
    return VALVE_MILESTONES.index(VALVE_GRAPH.milestones[VALVE_GRAPH.index(name)].next)


# Largest valve speed (m/s) of a settled example (a held or resting valve, not a falling one).
_SETTLED_SPEED = 0.05


def _accept(name: str, info: dict[str, Any], env: ValveEnvBase) -> bool:
    """The phase's predicate holds and the valve is settled (held still or at rest)."""
    if name == "random":
        return True
    if not info[f"success_{name}"]:
        return False
    v = env.data.qvel[env._valve_vadr : env._valve_vadr + 3]
    return float(np.linalg.norm(v)) < _SETTLED_SPEED


def sample_states(
    env: gym.Env,
    name: str,
    n: int,
    rng: np.random.Generator,
    max_tries: int | None = None,
    poser: Callable[[ValveEnvBase, np.random.Generator], Any] | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """``n`` settled states of milestone ``name`` (or ``"random"``) that pass its predicate.

    A milestone's states also have the valve settled (held still or at rest); poses that
    fail are resampled.

    Args:
        env: a ``ValvePickup*`` env (wrappers are unwrapped; it must have been reset).
        name: a milestone of :data:`VALVE_MILESTONES` or ``"random"``.
        n: number of accepted states.
        rng: the generator of the poses.
        max_tries: give up (``RuntimeError``) after this many poses (default ``20 * n``).
        poser: poses to draw instead of ``name``'s own (they must still pass its
            predicate); e.g. reach poses restricted to a centred valve.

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
    if poser is None:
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


def labelled_states(
    env: gym.Env, n: int, rng: np.random.Generator
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """``n`` states labelled with the oracle's milestone: half random, half reach poses.

    The paper's extra "next milestone" labels. Half are random settled states
    (:func:`pose_random`), the only source of the oracle's ``reach`` label (hand away from
    an off-centre valve); half are posed like the reach examples (:func:`pose_reach`),
    about half of them with the valve centred: there the reach examples' graph label
    (``reposition``) and the oracle (``pickup``) disagree, and these labels say what to
    practise. Measured in ``bench/task_predictor.py`` (2000 labels, agreement on held-out
    states): 0.921 this way; 0.910 with the reach poses all centred; 0.88-0.89 with 1000
    labels (a quarter of reach poses, centred or not, or half posed along the task).

    Args:
        env: a ``ValvePickup*`` env (reset).
        n: number of states.
        rng: the generator of the poses.

    Returns:
        ``(observations, oracle_milestone)``: stacked observations ``(n, ...)`` and the
        oracle's milestone index of each, ``int64 (n,)``.

    Example:
        >>> import numpy as np, gymnasium as gym, avail_torchrl.envs
        >>> env = gym.make("avail_torchrl/ValvePickupLite-v0", pixels=False)
        >>> _ = env.reset(seed=0)
        >>> obs, label = labelled_states(env, 8, np.random.default_rng(0))
        >>> obs["state"].shape, label.shape
        ((8, 8), (8,))
    """
    n_reach = n // 2
    parts = [("random", n - n_reach, None), ("reach", n_reach, None)]
    obs_parts, labels = [], []
    for name, m, poser in parts:
        if m > 0:
            obs, info = sample_states(env, name, m, rng, poser=poser)
            obs_parts.append(obs)
            labels.append(info["oracle_milestone"])
    obs = {k: np.concatenate([o[k] for o in obs_parts]) for k in obs_parts[0]}
    return obs, np.concatenate(labels).astype(np.int64)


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
    pickup -> pickup, horizon 100; appendix: 300 per phase), each with both cameras and the
    env's ``state``, plus ``n_labelled`` states (:func:`labelled_states`: random, and posed
    as reach examples) grouped by the oracle task graph's milestone (the task predictor's
    extra "next milestone" labels).

    Args:
        env_id: a gymnasium id, e.g. ``"avail_torchrl/ValvePickup-v0"``.
        out_dir: destination folder of the set.
        n: examples per milestone.
        seed: seed of the poses (same seed, same set).
        n_labelled: oracle-labelled states (default ``n``; 0 for none).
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
            obs, oracle = labelled_states(env, n_lab, rng)
            for z, name in enumerate(VALVE_MILESTONES):
                sel = oracle == z
                if sel.any():
                    labelled.append((name, {k: obs[k][sel] for k in (*cams, "state")}))
        return write_milestone_set(out_dir, VALVE_GRAPH, examples, labelled, overwrite=overwrite)
    finally:
        env.close()
