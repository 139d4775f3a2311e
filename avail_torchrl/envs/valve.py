"""``ValvePickup-v0``: the paper's tethered-valve pickup task with a 16-DoF hand.

The paper's simulated domain (Xu, Hu et al., appendix "Valve3 Task"; MTRF's
``DHandValve3``) on current MuJoCo with MJCF generated here: a four-finger hand (4 hinges a
finger, position actuators) on a base driven in Cartesian position and orientation,
a 22-D action, a 29-D proprioceptive state, two 84x84 cameras and 8 Hz control. The
arena, valve, tether, success criteria and oracle live in
:mod:`avail_torchrl.envs._valve_base` and are re-exported here.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from avail_torchrl.envs._valve_base import (
    ARENA_CENTER,
    ARENA_HALF_SIZE,
    PICKUP_TARGET,
    ROBOT_CONTACT,
    SUCCESS_RADIUS,
    TETHER_LENGTH,
    VALVE_MILESTONES,
    ValveEnvBase,
    success_flags,
    valve_oracle_task,
)

__all__ = [
    "ARENA_CENTER",
    "PICKUP_TARGET",
    "SUCCESS_RADIUS",
    "TETHER_LENGTH",
    "VALVE_MILESTONES",
    "ValvePickupEnv",
    "success_flags",
    "valve_oracle_task",
]

_PALM_HALF = (0.045, 0.045, 0.012)
_FINGER_RADIUS = 0.04  # finger roots from the palm centre (at 45, 135, 225, 315 degrees)
_LINKS = (0.045, 0.035, 0.028)  # proximal, middle, distal (capsule axis lengths)
_LINK_RADII = (0.009, 0.0085, 0.008)
#: finger joint ranges: abduction, root flexion (+ closes inward), middle, distal
_FINGER_RANGES = ((-0.3, 0.3), (-0.5, 1.3), (0.0, 1.5), (0.0, 1.5))
_FINGER_OPEN = np.array([0.0, -0.35, 0.05, 0.05])
_FINGER_CLOSED = np.array([0.0, 0.45, 0.7, 0.7])
_FINGER_PRECONTACT = np.array([0.0, 0.0, 0.05, 0.05])
_GRIP_OFFSET = 0.10  # grip site below the palm centre
_XY_LIMIT = ARENA_HALF_SIZE - 0.02
_Z_RANGE = (0.06, 0.45)
_ROT_RANGES = ((-0.5, 0.5), (-0.5, 0.5), (-1.2, 1.2))


def _finger_xml(k: int) -> str:
    phi = np.pi / 4 + k * np.pi / 2
    x, y = _FINGER_RADIUS * np.cos(phi), _FINGER_RADIUS * np.sin(phi)
    quat = f"{np.cos(phi / 2):.6f} 0 0 {np.sin(phi / 2):.6f}"
    (a0, a1), (b0, b1), (c0, c1), (d0, d1) = _FINGER_RANGES
    la, lb, lc = _LINKS
    ra, rb, rc = _LINK_RADII
    joint = 'damping="0.05" armature="0.005"'
    geom = f'rgba="0.3 0.32 0.4 1" friction="1.5 0.01 0.0005" {ROBOT_CONTACT}'
    # Frame: x points radially out of the palm, z up; +flexion brings the tip inward.
    return f"""
      <body name="f{k}_root" pos="{x:.5f} {y:.5f} -{_PALM_HALF[2]}" quat="{quat}" gravcomp="1">
        <joint name="f{k}_abd" axis="1 0 0" range="{a0} {a1}" {joint}/>
        <joint name="f{k}_mcp" axis="0 1 0" range="{b0} {b1}" {joint}/>
        <geom type="capsule" fromto="0 0 0 0 0 -{la}" size="{ra}" mass="0.025" {geom}/>
        <body name="f{k}_mid" pos="0 0 -{la}" gravcomp="1">
          <joint name="f{k}_pip" axis="0 1 0" range="{c0} {c1}" {joint}/>
          <geom type="capsule" fromto="0 0 0 0 0 -{lb}" size="{rb}" mass="0.02" {geom}/>
          <body name="f{k}_tip" pos="0 0 -{lb}" gravcomp="1">
            <joint name="f{k}_dip" axis="0 1 0" range="{d0} {d1}" {joint}/>
            <geom type="capsule" fromto="0 0 0 0 0 -{lc}" size="{rc}" mass="0.015" {geom}/>
          </body>
        </body>
      </body>"""


class ValvePickupEnv(ValveEnvBase):
    """The paper-scale tethered valve: a 16-DoF hand on a 6-DoF Cartesian base.

    Action (``[-1, 1]^22``), as the paper's 22-D action: ``dx, dy, dz`` move the base's
    position target by up to 3 cm and ``droll, dpitch, dyaw`` its orientation target by up
    to 0.1 rad per 8 Hz step, from the measured pose (an end-effector delta command like
    MTRF's Sawyer); the 16 finger values are absolute joint targets over each joint's range
    (4 fingers x abduction, root, middle, distal flexion).

    State (29, float32), laid out as the paper's: 16 hand joint positions; 7 "arm" values
    (base position 3 + base quaternion wxyz 4, standing in for the Sawyer's arm state, as
    this base has no arm); 6 end-effector values (grasp-point position 3 + base Euler
    angles 3).

    Args:
        **kwargs: see :class:`~avail_torchrl.envs._valve_base.ValveEnvBase` (``pixels``,
            ``privileged``, ``privileged_state``, ``reset_free``, ``image_size`` (84),
            ``valve_init_radius``, ``render_mode``).

    Example:
        >>> env = ValvePickupEnv(pixels=False)
        >>> obs, info = env.reset(seed=0)
        >>> obs["state"].shape, env.action_space.shape
        ((29,), (22,))
    """

    action_dim = 22
    state_dim = 29
    default_image_size = 84
    model_name = "valve_pickup"
    #: grasp point height above the valve centre when the fingertips hold the hub
    grasp_height = 0.035
    max_delta = 0.03
    max_rot_delta = 0.1

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        m = self.model
        arm = ("arm_x", "arm_y", "arm_z", "arm_roll", "arm_pitch", "arm_yaw")
        fingers = [f"f{k}_{j}" for k in range(4) for j in ("abd", "mcp", "pip", "dip")]
        self._arm_q = np.array([m.joint(n).qposadr[0] for n in arm])
        self._arm_v = np.array([m.joint(n).dofadr[0] for n in arm])
        self._finger_q = np.array([m.joint(n).qposadr[0] for n in fingers])
        self._finger_v = np.array([m.joint(n).dofadr[0] for n in fingers])
        self._hand_body = m.body("hand").id
        self._arm_lo = np.array([-_XY_LIMIT, -_XY_LIMIT, _Z_RANGE[0], *(r[0] for r in _ROT_RANGES)])
        self._arm_hi = np.array([_XY_LIMIT, _XY_LIMIT, _Z_RANGE[1], *(r[1] for r in _ROT_RANGES)])
        self._f_lo = np.tile([r[0] for r in _FINGER_RANGES], 4)
        self._f_hi = np.tile([r[1] for r in _FINGER_RANGES], 4)

    def _robot_xml(self) -> str:
        px, py, pz = _PALM_HALF
        (r0, r1), (p0, p1), (y0, y1) = _ROT_RANGES
        slide = 'type="slide" damping="5" armature="0.05"'
        hinge = 'type="hinge" damping="0.3" armature="0.01"'
        return f"""
    <body name="hand" pos="0 0 0" gravcomp="1">
      <joint name="arm_x" {slide} axis="1 0 0" range="{-_XY_LIMIT} {_XY_LIMIT}"/>
      <joint name="arm_y" {slide} axis="0 1 0" range="{-_XY_LIMIT} {_XY_LIMIT}"/>
      <joint name="arm_z" {slide} axis="0 0 1" range="{_Z_RANGE[0]} {_Z_RANGE[1]}"/>
      <joint name="arm_roll" {hinge} axis="1 0 0" range="{r0} {r1}"/>
      <joint name="arm_pitch" {hinge} axis="0 1 0" range="{p0} {p1}"/>
      <joint name="arm_yaw" {hinge} axis="0 0 1" range="{y0} {y1}"/>
      <geom name="palm" type="box" size="{px} {py} {pz}" mass="0.3" rgba="0.35 0.38 0.5 1" {ROBOT_CONTACT}/>
      <geom name="wrist" type="cylinder" size="0.028 0.05" pos="0 0 0.062" mass="0.1"
            rgba="0.5 0.5 0.55 1" contype="0" conaffinity="0"/>
      <site name="grip" pos="0 0 -{_GRIP_OFFSET}" size="0.005"/>
      {"".join(_finger_xml(k) for k in range(4))}
    </body>"""

    def _actuator_xml(self) -> str:
        out = []
        names = ("arm_x", "arm_y", "arm_z", "arm_roll", "arm_pitch", "arm_yaw")
        for i, j in enumerate(names):
            kp, force = (1000, 80) if i < 3 else (40, 10)
            lo = (-_XY_LIMIT, -_XY_LIMIT, _Z_RANGE[0], *(r[0] for r in _ROT_RANGES))[i]
            hi = (_XY_LIMIT, _XY_LIMIT, _Z_RANGE[1], *(r[1] for r in _ROT_RANGES))[i]
            out.append(
                f'<position name="{j}" joint="{j}" kp="{kp}" dampratio="1" ctrlrange="{lo} {hi}" '
                f'forcerange="{-force} {force}"/>'
            )
        for k in range(4):
            for j, (lo, hi) in zip(("abd", "mcp", "pip", "dip"), _FINGER_RANGES):
                out.append(
                    f'<position name="f{k}_{j}" joint="f{k}_{j}" kp="2" dampratio="1" '
                    f'ctrlrange="{lo} {hi}" forcerange="-1.5 1.5"/>'
                )
        return "\n    ".join(out)

    # ----------------------------------------------------------------- robot hooks
    def _apply_action(self, action: np.ndarray) -> None:
        pose = self.data.qpos[self._arm_q]
        delta = np.concatenate([self.max_delta * action[:3], self.max_rot_delta * action[3:6]])
        self.data.ctrl[:6] = np.clip(pose + delta, self._arm_lo, self._arm_hi)
        self.data.ctrl[6:] = self._f_lo + 0.5 * (action[6:] + 1.0) * (self._f_hi - self._f_lo)

    def _robot_state(self) -> np.ndarray:
        d = self.data
        return np.concatenate(
            [
                d.qpos[self._finger_q],
                d.qpos[self._arm_q[:3]],
                d.xquat[self._hand_body],
                d.site_xpos[self._grip_site],
                d.qpos[self._arm_q[3:]],
            ]
        )

    def _place_robot(self, rng: np.random.Generator) -> None:
        home = np.array([*self.home_xy, 0.2]) + rng.uniform(-0.01, 0.01, 3)
        self.pose_robot(home, closure=0.0, yaw=rng.uniform(-0.1, 0.1))

    def finger_pose(self, closure: float) -> np.ndarray:
        """The 16 finger targets at ``closure`` (0 open .. 1 closed grasp)."""
        c = float(np.clip(closure, 0.0, 1.0))
        return np.tile((1.0 - c) * _FINGER_OPEN + c * _FINGER_CLOSED, 4)

    def pose_robot(
        self, grip_pos: np.ndarray, closure: float = 0.0, yaw: float = 0.0, **kwargs: Any
    ) -> None:
        """Put the grasp point at ``grip_pos`` (palm level, yaw ``yaw``), fingers at ``closure``.

        Finger qpos stops at the pre-contact pose for a closing command, so that a posed grasp
        does not start interpenetrating; settling closes them onto the hub.
        """
        body = np.asarray(grip_pos, dtype=np.float64) + [0.0, 0.0, _GRIP_OFFSET]
        pose = np.clip(np.concatenate([body, [0.0, 0.0, yaw]]), self._arm_lo, self._arm_hi)
        self.data.qpos[self._arm_q] = pose
        self.data.qvel[self._arm_v] = 0.0
        target = self.finger_pose(closure)
        pre = np.tile(_FINGER_PRECONTACT, 4)
        self.data.qpos[self._finger_q] = np.where(closure > 0.2, pre, target)
        self.data.qvel[self._finger_v] = 0.0
        self.data.ctrl[:6] = pose
        self.data.ctrl[6:] = target

    def scripted_action(
        self, arm_target: np.ndarray, grip: float, arm_gain: float = 1.0
    ) -> np.ndarray:
        """Move the grasp point toward ``arm_target`` level and unrotated; ``grip`` in [-1, 1].

        Used by :mod:`avail_torchrl.envs.scripted`.
        """
        delta = np.asarray(arm_target) - self.hand_pos
        pos = np.clip(arm_gain * delta / self.max_delta, -1.0, 1.0)
        rot = np.clip(-self.data.qpos[self._arm_q[3:]] / self.max_rot_delta, -1.0, 1.0)
        fingers = self.finger_pose(0.5 * (grip + 1.0))
        f_action = 2.0 * (fingers - self._f_lo) / (self._f_hi - self._f_lo) - 1.0
        return np.concatenate([pos, rot, f_action]).astype(np.float32)
