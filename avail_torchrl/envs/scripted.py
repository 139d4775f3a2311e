"""A scripted, privileged controller for the tethered-valve tasks, and scripted rollouts.

It shows that every phase of the paper's Valve3 task (appendix) is physically possible
with our robots: reach above the valve, descend, grasp the hub, drag the valve to the
arena centre, lift it to the pickup target (0.2 m above the table; the 0.15 m tether
lets the valve rise to about 0.15 m, within the 0.1 m success radius). It reads the true
valve position (privileged) and is used by tests, by the milestone sampler and by the
benches that evaluate classifiers on "random and scripted-controller states".
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from avail_torchrl.envs._valve_base import VALVE_REST_Z, ValveEnvBase

__all__ = ["ScriptedRollout", "ScriptedValveController", "rollout_scripted"]


class ScriptedValveController:
    """Reach -> descend -> close -> drag to centre -> lift, with regrasp on a slip.

    Args:
        env: a ``ValvePickup*`` env (wrappers are unwrapped).
        hover: height of the grasp point above the valve centre while approaching (m).
        lift_height: valve-centre height to lift to (m); the tether allows ~0.15 m.
        close_steps: control steps spent closing the fingers before moving.

    Example:
        >>> import gymnasium as gym
        >>> import avail_torchrl.envs  # registers the ids
        >>> env = gym.make("avail_torchrl/ValvePickupLite-v0", pixels=False)
        >>> obs, info = env.reset(seed=0)
        >>> ctrl = ScriptedValveController(env)
        >>> for _ in range(60):
        ...     obs, _, _, _, info = env.step(ctrl())
        >>> bool(info["success_pickup"])
        True
    """

    phases = ("approach", "descend", "close", "drag", "lift")

    def __init__(
        self,
        env: gym.Env,
        hover: float = 0.09,
        lift_height: float = 0.14,
        close_steps: int = 3,
    ) -> None:
        self.env: ValveEnvBase = env.unwrapped  # type: ignore[assignment]
        self.hover = hover
        self.lift_height = lift_height
        self.close_steps = close_steps
        self.reset()

    def reset(self) -> None:
        """Start again from the approach phase."""
        self.phase = "approach"
        self._count = 0

    def _held(self) -> bool:
        env = self.env
        rel = env.object_pos - env.hand_pos
        return bool(np.linalg.norm(rel[:2]) < 0.03 and abs(rel[2] + env.grasp_height) < 0.03)

    def __call__(self, obs: Any = None) -> np.ndarray:
        """The next action (the observation is not needed: the controller is privileged)."""
        env = self.env
        obj, hand = env.object_pos, env.hand_pos
        gh = env.grasp_height
        grasp_z = obj[2] + gh
        if self.phase in ("drag", "lift") and not self._held():
            self.reset()  # slipped: regrasp
        if self.phase == "approach":
            target, grip = np.array([obj[0], obj[1], obj[2] + self.hover]), -1.0
            if np.linalg.norm(hand[:2] - obj[:2]) < 0.012 and abs(hand[2] - target[2]) < 0.03:
                self.phase = "descend"
        if self.phase == "descend":
            target, grip = np.array([obj[0], obj[1], grasp_z]), -1.0
            if abs(hand[2] - grasp_z) < 0.008 and np.linalg.norm(hand[:2] - obj[:2]) < 0.015:
                self.phase, self._count = "close", 0
        if self.phase == "close":
            target, grip = np.array([obj[0], obj[1], grasp_z]), 1.0
            self._count += 1
            if self._count > self.close_steps:
                self.phase = "drag"
        if self.phase == "drag":
            # Drag to the centre with the valve 1 cm off the table, so the prongs do not catch.
            target, grip = np.array([0.0, 0.0, max(hand[2], VALVE_REST_Z + gh + 0.01)]), 1.0
            if np.linalg.norm(obj[:2]) < 0.02:
                self.phase = "lift"
        if self.phase == "lift":
            target, grip = np.array([0.0, 0.0, self.lift_height + gh]), 1.0
        return env.scripted_action(target, grip)


@dataclass
class ScriptedRollout:
    """Observations and ground truth of a scripted rollout.

    ``observations[key]``: ``(T + 1, ...)`` (the reset observation first); ``actions``:
    ``(T, A)``; ``info[key]``: ``(T + 1, ...)`` for ``success_reach``,
    ``success_reposition``, ``success_pickup`` (bool), ``oracle_milestone`` (int64),
    ``hand_pos``, ``object_pos`` (float64 ``(3,)``), ``tether_length``; ``phase``: the
    controller's phase before each action.
    """

    observations: dict[str, np.ndarray]
    actions: np.ndarray
    info: dict[str, np.ndarray]
    phase: list[str] = field(default_factory=list)


_INFO_KEYS = (
    "success_reach",
    "success_reposition",
    "success_pickup",
    "oracle_milestone",
    "hand_pos",
    "object_pos",
    "tether_length",
)


def rollout_scripted(
    env: gym.Env | str,
    steps: int = 80,
    seed: int | None = 0,
    action_noise: float = 0.0,
    reset: bool = True,
    **env_kwargs: Any,
) -> ScriptedRollout:
    """Roll out :class:`ScriptedValveController` and collect observations and ground truth.

    Args:
        env: an env or a gymnasium id (then made with ``env_kwargs`` and closed after).
        steps: control steps.
        seed: reset seed (and of the action noise).
        action_noise: std of Gaussian noise added to each action (then clipped), to visit
            states around the scripted path.
        reset: call ``env.reset(seed=seed)`` first (a reset-free env is only placed once).
        **env_kwargs: for ``gym.make`` when ``env`` is an id.

    Returns:
        A :class:`ScriptedRollout`.

    Example:
        >>> import avail_torchrl.envs  # registers the ids
        >>> out = rollout_scripted("avail_torchrl/ValvePickupLite-v0", steps=60, pixels=False)
        >>> bool(out.info["success_pickup"][-1])
        True
    """
    own = isinstance(env, str)
    if own:
        env = gym.make(env, **env_kwargs)
    try:
        rng = np.random.default_rng(seed)
        if reset:
            obs, info = env.reset(seed=seed)
        else:
            obs, info = env.unwrapped._get_obs(), env.unwrapped._get_info()
        ctrl = ScriptedValveController(env)
        obs_list, info_list, actions, phases = [obs], [info], [], []
        for _ in range(steps):
            phases.append(ctrl.phase)
            action = ctrl(obs)
            if action_noise > 0:
                action = np.clip(action + action_noise * rng.standard_normal(action.shape), -1, 1)
            action = action.astype(np.float32)
            obs, _, _, _, info = env.step(action)
            actions.append(action)
            obs_list.append(obs)
            info_list.append(info)
        observations = {k: np.stack([o[k] for o in obs_list]) for k in obs_list[0]}
        infos = {k: np.stack([np.asarray(i[k]) for i in info_list]) for k in _INFO_KEYS}
        return ScriptedRollout(observations, np.stack(actions), infos, phases)
    finally:
        if own:
            env.close()
