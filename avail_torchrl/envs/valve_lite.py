"""``ValvePickupLite-v0``: the tethered-valve task with a 4-DoF parallel gripper.

Same arena, valve, tether, phases, success criteria and oracle task graph as
``ValvePickup-v0`` (:mod:`avail_torchrl.envs.valve`, after the paper's appendix "Valve3
Task"), with a low-DoF robot so that AVAIL learns it on two CPU cores: a gripper moved in
Cartesian xyz (slide joints with position actuators) with two fingers closed by one grip
command, and 48x48 cameras by default.

Why a reset-free single-goal agent fails here and milestones help (the paper's argument):
the tether has no restoring force, so wherever the gripper pushes the valve it stays; it
starts 0.11-0.14 m from the centre, outside the reposition radius, and the hand starts
away from it. Under uniform random actions (bench/envs.py, reset-free) the gripper meets
reach in a few per cent of steps and pushes the valve about the tethered disc, but never
lifts it (pickup rate 0): a pickup-only reward gives no signal, while the reach and
reposition milestones are met by exploration and lead to grasped states from which the
lift is short. For state-only runs pass ``privileged_state=True`` (the valve pose is
appended to ``state``: proprioception alone cannot locate the valve).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from avail_torchrl.envs._valve_base import (
    ARENA_HALF_SIZE,
    ROBOT_CONTACT,
    ValveEnvBase,
)

__all__ = ["ValvePickupLiteEnv"]

# Geometry (metres): palm at the body origin, pads hanging below it, the grasp point
# ("grip" site) between the pads' lower halves.
_FINGER_X = 0.055
_PAD_HALF = (0.007, 0.018, 0.035)
_FINGER_TRAVEL = 0.05
_GRIP_OFFSET = 0.06  # grip site below the body origin
_Z_RANGE = (0.07, 0.40)
_XY_LIMIT = ARENA_HALF_SIZE - 0.015


class ValvePickupLiteEnv(ValveEnvBase):
    """The tethered valve with a Cartesian parallel gripper (4-D action, 8-D state).

    Action (``[-1, 1]^4``): ``dx, dy, dz`` move the gripper's position target by up to
    3 cm per 8 Hz step from its current position (as an end-effector delta command; the
    target follows the measured position so that it never winds up against the table);
    ``grip`` is the absolute finger command (-1 open .. 1 closed).

    State (8, float32): gripper position (3), the two finger openings (2), gripper velocity
    (3). Default images are 48x48 (the CPU profile of NOTES' compute table).

    Args:
        **kwargs: see :class:`~avail_torchrl.envs._valve_base.ValveEnvBase` (``pixels``,
            ``privileged``, ``privileged_state``, ``reset_free``, ``image_size``,
            ``valve_init_radius``, ``render_mode``).

    Example:
        >>> env = ValvePickupLiteEnv(pixels=False)
        >>> obs, info = env.reset(seed=0)
        >>> obs["state"].shape, int(info["oracle_milestone"])
        ((8,), 0)
    """

    action_dim = 4
    state_dim = 8
    default_image_size = 48
    model_name = "valve_pickup_lite"
    #: grasp point height above the valve centre when the pads hold the hub above the prongs
    grasp_height = 0.025
    #: largest position-target change per step (m)
    max_delta = 0.03

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        m = self.model
        self._arm_q = np.array([m.joint(n).qposadr[0] for n in ("arm_x", "arm_y", "arm_z")])
        self._arm_v = np.array([m.joint(n).dofadr[0] for n in ("arm_x", "arm_y", "arm_z")])
        self._finger_q = np.array([m.joint(n).qposadr[0] for n in ("finger_l", "finger_r")])
        self._lo = np.array([-_XY_LIMIT, -_XY_LIMIT, _Z_RANGE[0]])
        self._hi = np.array([_XY_LIMIT, _XY_LIMIT, _Z_RANGE[1]])

    def _robot_xml(self) -> str:
        px, py, pz = _PAD_HALF
        fingers = []
        for name, sign in (("finger_l", -1.0), ("finger_r", 1.0)):
            fingers.append(f"""
      <body name="{name}" pos="{sign * _FINGER_X} 0 -0.01">
        <joint name="{name}" type="slide" axis="{-sign} 0 0" range="0 {_FINGER_TRAVEL}"
               damping="2" armature="0.01"/>
        <geom type="box" size="{px} {py} {pz}" pos="0 0 -{pz}" mass="0.03"
              rgba="0.25 0.3 0.45 1" friction="1.5 0.01 0.0005" {ROBOT_CONTACT}/>
      </body>""")
        return f"""
    <body name="hand" pos="0 0 0" gravcomp="1">
      <joint name="arm_x" type="slide" axis="1 0 0" range="{-_XY_LIMIT} {_XY_LIMIT}" damping="5" armature="0.05"/>
      <joint name="arm_y" type="slide" axis="0 1 0" range="{-_XY_LIMIT} {_XY_LIMIT}" damping="5" armature="0.05"/>
      <joint name="arm_z" type="slide" axis="0 0 1" range="{_Z_RANGE[0]} {_Z_RANGE[1]}" damping="5" armature="0.05"/>
      <geom name="palm" type="box" size="0.07 0.022 0.01" mass="0.2" rgba="0.35 0.38 0.5 1" {ROBOT_CONTACT}/>
      <geom name="wrist" type="cylinder" size="0.02 0.05" pos="0 0 0.06" mass="0.05"
            rgba="0.5 0.5 0.55 1" contype="0" conaffinity="0"/>
      <site name="grip" pos="0 0 -{_GRIP_OFFSET}" size="0.005"/>
      {"".join(fingers)}
    </body>"""

    def _actuator_xml(self) -> str:
        arm = "".join(
            f'<position name="{j}" joint="{j}" kp="600" dampratio="1" ctrlrange="{lo} {hi}" '
            f'forcerange="-60 60"/>'
            for j, lo, hi in (
                ("arm_x", -_XY_LIMIT, _XY_LIMIT),
                ("arm_y", -_XY_LIMIT, _XY_LIMIT),
                ("arm_z", *_Z_RANGE),
            )
        )
        fingers = "".join(
            f'<position name="{f}" joint="{f}" kp="300" dampratio="1" ctrlrange="0 {_FINGER_TRAVEL}" '
            f'forcerange="-12 12"/>'
            for f in ("finger_l", "finger_r")
        )
        return arm + fingers

    def _apply_action(self, action: np.ndarray) -> None:
        pos = self.data.qpos[self._arm_q]
        self.data.ctrl[:3] = np.clip(pos + self.max_delta * action[:3], self._lo, self._hi)
        self.data.ctrl[3:5] = 0.5 * (action[3] + 1.0) * _FINGER_TRAVEL

    def _robot_state(self) -> np.ndarray:
        d = self.data
        return np.concatenate([d.qpos[self._arm_q], d.qpos[self._finger_q], d.qvel[self._arm_v]])

    def _place_robot(self, rng: np.random.Generator) -> None:
        home = np.array([*self.home_xy, 0.22]) + rng.uniform(-0.01, 0.01, 3)
        self.pose_robot(home, closure=0.0)

    def pose_robot(self, grip_pos: np.ndarray, closure: float = 0.0, **kwargs: Any) -> None:
        """Put the grasp point at ``grip_pos``; ``closure`` 0 open .. 1 closed command.

        The fingers' qpos stops short of the hub (1.5 cm travel) so that a posed grasp does
        not start interpenetrating; settling closes them onto it.
        """
        body = np.clip(
            np.asarray(grip_pos, dtype=np.float64) + [0, 0, _GRIP_OFFSET], self._lo, self._hi
        )
        self.data.qpos[self._arm_q] = body
        self.data.qvel[self._arm_v] = 0.0
        target = float(np.clip(closure, 0.0, 1.0)) * _FINGER_TRAVEL
        self.data.qpos[self._finger_q] = min(target, 0.015)
        self.data.ctrl[:3] = body
        self.data.ctrl[3:5] = target

    def scripted_action(
        self, arm_target: np.ndarray, grip: float, arm_gain: float = 1.0
    ) -> np.ndarray:
        """The action that moves the grasp point toward ``arm_target`` with grip ``grip``.

        Used by :mod:`avail_torchrl.envs.scripted`; ``grip`` in ``[-1, 1]``.
        """
        delta = np.asarray(arm_target) - self.hand_pos
        arm = np.clip(arm_gain * delta / self.max_delta, -1.0, 1.0)
        return np.concatenate([arm, [grip]]).astype(np.float32)
