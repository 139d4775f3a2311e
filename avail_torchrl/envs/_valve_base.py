"""Shared pieces of the tethered-valve tasks: arena, valve, tether, cameras, success and oracle.

The paper's simulated domain (Xu, Hu et al., appendix "Valve3 Task") is MTRF's
``DHandValve3``: a green three-pronged valve on a 0.55 m x 0.55 m arena, tethered to the
arena centre by a 0.15 m string, with three phases (reach, reposition, pickup). MTRF's
code needs mujoco_py and MuJoCo 2.0, so this module generates its own MJCF in Python
(capsules, cylinders and boxes only; no meshes, no third-party model files) for the current
``mujoco`` bindings. A robot (the 16-DoF hand of :mod:`avail_torchrl.envs.valve` or the
parallel gripper of :mod:`avail_torchrl.envs.valve_lite`) plugs into :class:`ValveEnvBase`
through a few small overridable methods.

Rendering follows the measurements in NOTES ("MuJoCo on these CPUs"): offscreen buffer
the size of the image, no shadows, no multisampling, cheap tessellation
(``numslices=8``, ``numstacks=4``), tendons and sites hidden from the agent's cameras.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import logger, spaces

__all__ = [
    "ARENA_CENTER",
    "ARENA_HALF_SIZE",
    "CONTROL_DT",
    "PICKUP_TARGET",
    "PRONG_LENGTH",
    "SUCCESS_RADIUS",
    "TETHER_LENGTH",
    "VALVE_MILESTONES",
    "ValveEnvBase",
    "success_flags",
    "valve_oracle_task",
]

#: Milestone order of the tethered-valve tasks (indices of ``oracle_milestone``).
VALVE_MILESTONES: tuple[str, ...] = ("reach", "reposition", "pickup")
#: Arena: 0.55 m x 0.55 m (appendix), table top at z = 0, centred at the world origin.
ARENA_HALF_SIZE = 0.275
ARENA_CENTER = np.zeros(3)
#: Tether ("string") length from the arena centre (appendix: 0.15 m radius).
TETHER_LENGTH = 0.15
#: Prong length from the valve's centre to a prong's tip (appendix: 0.1 m).
PRONG_LENGTH = 0.1
#: Success radius of every phase (appendix: 0.1 m).
SUCCESS_RADIUS = 0.1
#: Pickup target: 0.2 m above the table centre (appendix).
PICKUP_TARGET = np.array([0.0, 0.0, 0.2])
#: Oracle thresholds (appendix, Algorithm "Valve3 Task Graph").
ORACLE_CENTERED = 0.1
ORACLE_HAND_OVER_OBJECT = 0.15

#: Physics: 5 ms steps, 25 per control step = 8 Hz control (appendix: 8 Hz). 5 ms (not
#: NOTES' probe's 2 ms) halves the step cost; grasps, tether and contacts stay stable (tests).
TIMESTEP = 0.005
FRAME_SKIP = 25
CONTROL_DT = TIMESTEP * FRAME_SKIP

# Valve geometry: a hub (the "circular centre") tall enough to be grasped above the
# prongs, and three prongs along its foot. The body origin is the hub's centre.
HUB_RADIUS = 0.025
HUB_HALF_HEIGHT = 0.03
PRONG_RADIUS = 0.012
VALVE_REST_Z = HUB_HALF_HEIGHT  # body height when the valve lies on the table
VALVE_GREEN = "0.15 0.65 0.2 1"

# A stiff tether limit (NOTES: the default soft limit let random flailing stretch a 0.15 m
# tendon to 0.21 m; solreflimit 0.004 held it to 0.157 m at a 2 ms step). MuJoCo clamps a
# time constant to at least 2 timesteps, so at 5 ms the stiffest is 0.01: it held the valve
# within 0.155 m while the hand grasped it and pulled to every corner of the workspace.
TETHER_SOLREF = f"{2 * TIMESTEP} 1"

_DIVERGENCE_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQACC,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQPOS,
)

# Contact bits: robot geoms collide with the valve and the table, not with each other
# (cheaper, and the fingers cannot lock on each other).
ROBOT_CONTACT = 'contype="2" conaffinity="1"'
WORLD_CONTACT = 'contype="1" conaffinity="3"'


def valve_oracle_task(
    object_pos: Any,
    hand_pos: Any,
    arena_center: Any = (0.0, 0.0),
) -> int | np.ndarray:
    """The appendix's oracle task graph ("Valve3 Task Graph") on the true state.

    ``is_centered = ||obj_xy - center_xy|| < 0.1``,
    ``is_hand_over_object = ||obj_xy - hand_xy|| < 0.15``; not centred and hand over the
    object -> reposition, not centred and hand away -> reach, centred -> pickup. The
    previous task is an input of the paper's algorithm but none of its branches reads it,
    so it is not an argument here.

    Args:
        object_pos: valve position, ``(..., >=2)`` (only x, y are read).
        hand_pos: hand position, ``(..., >=2)``.
        arena_center: arena centre, ``(..., >=2)``; the world origin by default.

    Returns:
        The index in :data:`VALVE_MILESTONES` (0 reach, 1 reposition, 2 pickup) of the
        milestone to practise: an ``int`` for single positions, an ``int64`` array for
        batches.

    Example:
        >>> valve_oracle_task([0.12, 0.0, 0.03], [0.5, 0.5, 0.2])
        0
        >>> valve_oracle_task([0.12, 0.0, 0.03], [0.1, 0.0, 0.1])
        1
        >>> valve_oracle_task([0.02, 0.0, 0.03], [0.5, 0.5, 0.2])
        2
    """
    obj = np.asarray(object_pos, dtype=np.float64)[..., :2]
    hand = np.asarray(hand_pos, dtype=np.float64)[..., :2]
    center = np.asarray(arena_center, dtype=np.float64)[..., :2]
    is_centered = np.linalg.norm(obj - center, axis=-1) < ORACLE_CENTERED
    is_hand_over_object = np.linalg.norm(obj - hand, axis=-1) < ORACLE_HAND_OVER_OBJECT
    task = np.where(
        is_centered,
        VALVE_MILESTONES.index("pickup"),
        np.where(
            is_hand_over_object,
            VALVE_MILESTONES.index("reposition"),
            VALVE_MILESTONES.index("reach"),
        ),
    ).astype(np.int64)
    return int(task) if task.ndim == 0 else task


def success_flags(object_pos: Any, hand_pos: Any) -> dict[str, bool]:
    """Ground-truth success of each phase (appendix, "Valve3 Task").

    - reach: the hand within 0.1 m of the valve (3-D distance);
    - reposition: the valve within 0.1 m of the arena centre, measured in the table plane
      like the oracle's ``is_centered`` (the valve lies on the table in this phase);
    - pickup: the valve within 0.1 m of the target 0.2 m above the table centre (3-D).

    Args:
        object_pos: valve centre ``(3,)``.
        hand_pos: the hand's grasp point ``(3,)``.

    Returns:
        ``{"success_reach": bool, "success_reposition": bool, "success_pickup": bool}``.

    Example:
        >>> success_flags([0.0, 0.0, 0.15], [0.0, 0.0, 0.17])["success_pickup"]
        True
    """
    obj = np.asarray(object_pos, dtype=np.float64)
    hand = np.asarray(hand_pos, dtype=np.float64)
    return {
        "success_reach": bool(np.linalg.norm(hand - obj) < SUCCESS_RADIUS),
        "success_reposition": bool(np.linalg.norm(obj[:2] - ARENA_CENTER[:2]) < SUCCESS_RADIUS),
        "success_pickup": bool(np.linalg.norm(obj - PICKUP_TARGET) < SUCCESS_RADIUS),
    }


def _xyaxes(pos: np.ndarray, target: np.ndarray) -> str:
    """MJCF ``xyaxes`` of a camera at ``pos`` looking at ``target`` (world z up)."""
    forward = target - pos
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right = right / np.linalg.norm(right)
    up = np.cross(right, forward)
    return " ".join(f"{v:.5f}" for v in (*right, *up))


#: Two fixed cameras (front-right and left), both framing the whole arena.
CAMERAS: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
    "cam0": ((0.38, -0.52, 0.52), (0.0, 0.0, 0.07)),
    "cam1": ((-0.55, 0.25, 0.27), (0.0, 0.0, 0.07)),
}


def _valve_xml() -> str:
    prongs = []
    z = -HUB_HALF_HEIGHT + PRONG_RADIUS
    reach = PRONG_LENGTH - PRONG_RADIUS  # capsule end cap ends the prong at 0.1 m
    for k in range(3):
        ang = 2.0 * np.pi * k / 3.0
        x, y = reach * np.cos(ang), reach * np.sin(ang)
        prongs.append(
            f'<geom name="valve_prong{k}" type="capsule" fromto="0 0 {z:.4f} {x:.4f} {y:.4f} {z:.4f}" '
            f'size="{PRONG_RADIUS}" mass="0.01" rgba="{VALVE_GREEN}" {WORLD_CONTACT}/>'
        )
    return f"""
    <body name="valve" pos="0.1 0 {VALVE_REST_Z}">
      <freejoint name="valve"/>
      <geom name="valve_hub" type="cylinder" size="{HUB_RADIUS} {HUB_HALF_HEIGHT}" mass="0.03"
            rgba="{VALVE_GREEN}" {WORLD_CONTACT}/>
      <geom name="valve_cap" type="cylinder" size="{HUB_RADIUS * 0.6:.4f} 0.001"
            pos="0 0 {HUB_HALF_HEIGHT}" rgba="0.9 0.9 0.2 1" contype="0" conaffinity="0" mass="0"/>
      {"".join(prongs)}
      <site name="valve_tether" pos="0 0 0" size="0.004"/>
    </body>"""


def build_model_xml(
    name: str, robot_body: str, actuators: str, image_size: int, extra_default: str = ""
) -> str:
    """Assemble the full MJCF: arena, cameras, valve, tether and a robot.

    Args:
        name: the model's name.
        robot_body: MJCF of the robot's bodies (inside ``<worldbody>``).
        actuators: MJCF of the robot's actuators (inside ``<actuator>``).
        image_size: camera image side; the offscreen buffer is made exactly that size (NOTES:
            a default-size buffer made a 84x84 frame 100x slower).
        extra_default: extra ``<default>`` classes for the robot.

    Returns:
        The MJCF text.
    """
    cams = "\n".join(
        f'    <camera name="{cam}" pos="{" ".join(map(str, pos))}" '
        f'xyaxes="{_xyaxes(np.array(pos), np.array(tgt))}" fovy="50"/>'
        for cam, (pos, tgt) in CAMERAS.items()
    )
    return f"""
<mujoco model="{name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual>
    <global offwidth="{image_size}" offheight="{image_size}"/>
    <quality shadowsize="0" offsamples="0" numslices="8" numstacks="4" numquads="1"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.55 0.55 0.55" specular="0 0 0"/>
  </visual>
  <default>
    <geom friction="1.2 0.01 0.0005" solimp="0.95 0.99 0.001"/>
    {extra_default}
  </default>
  <worldbody>
    <light directional="true" pos="0.3 -0.3 1.5" dir="-0.2 0.2 -1" castshadow="false"
           diffuse="0.4 0.4 0.4" specular="0 0 0"/>
    <!-- A plane's render cost grows with its grid (a 0.01 spacing cost 3 ms a frame):
         the floor is a box, and the table collides as a plane (cheaper contacts than a
         box; the tether keeps the valve over the table) drawn as a box. -->
    <geom name="floor" type="box" size="1.2 1.2 0.01" pos="0 0 -0.07" rgba="0.32 0.33 0.38 1"
          contype="0" conaffinity="0"/>
    <geom name="table" type="box" size="{ARENA_HALF_SIZE} {ARENA_HALF_SIZE} 0.03" pos="0 0 -0.03"
          rgba="0.78 0.74 0.66 1" contype="0" conaffinity="0"/>
    <geom name="table_top" type="plane" size="{ARENA_HALF_SIZE} {ARENA_HALF_SIZE} 1" rgba="0 0 0 0"
          {WORLD_CONTACT}/>
    <site name="anchor" pos="0 0 0" size="0.006"/>
{cams}
    {robot_body}
    {_valve_xml()}
  </worldbody>
  <tendon>
    <spatial name="tether" limited="true" range="0 {TETHER_LENGTH}" solreflimit="{TETHER_SOLREF}"
             width="0.002" rgba="0.9 0.9 0.9 1">
      <site site="anchor"/>
      <site site="valve_tether"/>
    </spatial>
  </tendon>
  <actuator>
    {actuators}
  </actuator>
</mujoco>
"""


class ValveEnvBase(gym.Env):
    """A tethered-valve task: arena, valve, tether, two cameras; the robot is a subclass's.

    Reset-free by default (``docs/conventions.md``): only the first :meth:`reset` places
    robot and valve; later calls return the current observation without touching the
    simulation. With ``reset_free=False`` every :meth:`reset` draws a new random initial
    state (for evaluation). The environment never terminates or truncates on its own: the
    task switcher segments time.

    Observation (a ``Dict``): ``cam0``, ``cam1`` (uint8 ``(H, W, 3)``, absent with
    ``pixels=False``), ``state`` (float32 proprioception; with ``privileged_state=True`` the
    valve pose is appended to it), ``object_state`` (float32 ``(7,)``: valve position +
    quaternion wxyz; only with ``privileged=True``).

    ``info`` every step: ``success_reach``, ``success_reposition``, ``success_pickup``
    (``np.bool_``), ``oracle_milestone`` (``np.int64``, the appendix's task graph),
    ``resets`` (``np.int64``, true resets so far, the first placement included: 1 during a
    reset-free run), ``hand_pos``, ``object_pos`` (float64 ``(3,)``), ``tether_length``.
    Through TorchRL use :func:`avail_torchrl.envs.torchrl_env.make_valve_env`, which keeps
    the ``state`` key (``GymEnv`` renames it ``observation``) and reads these into the
    tensordict.

    Subclasses define the robot: :meth:`_robot_xml`, :meth:`_apply_action`,
    :meth:`_robot_state`, :meth:`_place_robot`, :meth:`pose_robot`, and the class attributes
    ``action_dim``, ``state_dim``, ``default_image_size``.

    Args:
        pixels: render ``cam0`` and ``cam1`` into the observation.
        privileged: add ``object_state`` (evaluation, ablations; never a default input).
        privileged_state: append the valve pose (7) to ``state`` (state-only CPU runs whose
            classifiers read ``state``).
        reset_free: only the first :meth:`reset` places robot and valve.
        image_size: camera image side (square).
        valve_init_radius: range of the valve's initial distance from the arena centre.
            Default ``(0.11, 0.14)``: outside the reposition radius (0.1 m) and inside the
            tether, so every phase has to be practised from an initial state.
        render_mode: ``"rgb_array"`` renders ``cam0`` (the agent's view) in :meth:`render`.

    Example:
        >>> from avail_torchrl.envs.valve_lite import ValvePickupLiteEnv  # a subclass
        >>> env = ValvePickupLiteEnv(pixels=False)
        >>> obs, info = env.reset(seed=0)
        >>> obs, *_ = env.step(env.action_space.sample())
        >>> again, info = env.reset()  # reset-free: nothing moves
        >>> bool((again["state"] == obs["state"]).all()), int(info["resets"])
        (True, 1)
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": int(round(1.0 / CONTROL_DT))}

    action_dim: int = 0
    state_dim: int = 0
    default_image_size: int = 84
    model_name: str = "valve"
    cameras: tuple[str, ...] = ("cam0", "cam1")
    #: Initial hand position (the grasp point's xy) and the clearance kept from the valve
    #: initially, so that the oracle starts in "reach" (hand not over the object).
    home_xy: tuple[float, float] = (0.0, -0.17)
    home_clearance: float = 0.18

    def __init__(
        self,
        pixels: bool = True,
        privileged: bool = False,
        privileged_state: bool = False,
        reset_free: bool = True,
        image_size: int | None = None,
        valve_init_radius: tuple[float, float] = (0.11, 0.14),
        render_mode: str | None = None,
    ) -> None:
        self.pixels = pixels
        self.privileged = privileged
        self.privileged_state = privileged_state
        self.reset_free = reset_free
        self.image_size = int(image_size or self.default_image_size)
        self.valve_init_radius = valve_init_radius
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}")
        self.render_mode = render_mode

        xml = build_model_xml(
            self.model_name,
            self._robot_xml(),
            self._actuator_xml(),
            self.image_size,
            self._default_xml(),
        )
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        self._valve_body = self.model.body("valve").id
        self._valve_qadr = self.model.joint("valve").qposadr[0]
        self._valve_vadr = self.model.joint("valve").dofadr[0]
        self._grip_site = self.model.site("grip").id
        self._tether = self.model.tendon("tether").id
        self._renderer: mujoco.Renderer | None = None
        self._scene_option = mujoco.MjvOption()
        # Tendons and sites cost render time and are not part of what the agent sees.
        self._scene_option.flags[mujoco.mjtVisFlag.mjVIS_TENDON] = 0
        self._scene_option.sitegroup[:] = 0
        self._placed = False
        self._resets = 0

        state_dim = self.state_dim + (7 if privileged_state else 0)
        obs = {
            "state": spaces.Box(-np.inf, np.inf, (state_dim,), np.float32),
        }
        if pixels:
            for cam in self.cameras:
                obs[cam] = spaces.Box(0, 255, (self.image_size, self.image_size, 3), np.uint8)
        if privileged:
            obs["object_state"] = spaces.Box(-np.inf, np.inf, (7,), np.float32)
        self.observation_space = spaces.Dict(obs)
        self.action_space = spaces.Box(-1.0, 1.0, (self.action_dim,), np.float32)

    # ----------------------------------------------------------------- robot hooks
    def _robot_xml(self) -> str:
        """MJCF bodies of the robot; must define a site named ``grip`` (the hand point)."""
        raise NotImplementedError

    def _actuator_xml(self) -> str:
        """MJCF actuators of the robot."""
        raise NotImplementedError

    def _default_xml(self) -> str:
        """Extra ``<default>`` classes of the robot."""
        return ""

    def _apply_action(self, action: np.ndarray) -> None:
        """Write ``data.ctrl`` from an action in ``[-1, 1]``."""
        raise NotImplementedError

    def _robot_state(self) -> np.ndarray:
        """Proprioceptive state (``state_dim`` values)."""
        raise NotImplementedError

    def _place_robot(self, rng: np.random.Generator) -> None:
        """Set the robot's initial qpos and ctrl (a true reset)."""
        raise NotImplementedError

    def pose_robot(self, grip_pos: np.ndarray, closure: float = 0.0, **kwargs: Any) -> None:
        """Set the robot so that its grasp point is at ``grip_pos`` (qpos and ctrl).

        ``closure`` in ``[0, 1]``: 0 open, 1 fully closed command (for posing milestones).
        """
        raise NotImplementedError

    #: grasp point height above the valve centre when grasping the hub (posing, scripts).
    grasp_height: float = 0.0

    # ----------------------------------------------------------------- state access
    @property
    def hand_pos(self) -> np.ndarray:
        """World position of the hand's grasp point (site ``grip``)."""
        return self.data.site_xpos[self._grip_site].copy()

    @property
    def object_pos(self) -> np.ndarray:
        """World position of the valve's centre."""
        return self.data.xpos[self._valve_body].copy()

    @property
    def object_quat(self) -> np.ndarray:
        """Valve orientation (quaternion wxyz)."""
        return self.data.xquat[self._valve_body].copy()

    @property
    def tether_length(self) -> float:
        """Distance from the tether's anchor (arena centre) to the valve centre."""
        return float(self.data.ten_length[self._tether])

    def set_valve_pose(self, pos: Any, yaw: float = 0.0) -> None:
        """Place the valve (qpos) at ``pos`` with yaw ``yaw``, at rest."""
        q = self._valve_qadr
        self.data.qpos[q : q + 3] = pos
        self.data.qpos[q + 3 : q + 7] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
        self.data.qvel[self._valve_vadr : self._valve_vadr + 6] = 0.0

    def set_valve_gravity(self, on: bool) -> None:
        """Switch gravity on the valve (off while posing a grasp, like a hand holding it)."""
        self.model.body_gravcomp[self._valve_body] = 0.0 if on else 1.0

    def settle(self, control_steps: int = 2) -> None:
        """Advance the physics with the current ``ctrl`` (holding the posed targets)."""
        mujoco.mj_step(self.model, self.data, nstep=FRAME_SKIP * control_steps)

    def sample_valve_xy(
        self, rng: np.random.Generator, radius: tuple[float, float] = (0.0, 0.14)
    ) -> np.ndarray:
        """A valve position uniform over the annulus ``radius`` around the arena centre."""
        lo, hi = radius
        r = np.sqrt(rng.uniform(lo**2, hi**2))
        ang = rng.uniform(-np.pi, np.pi)
        return np.array([r * np.cos(ang), r * np.sin(ang)])

    # ----------------------------------------------------------------- gym API
    def _true_reset(self) -> None:
        rng = self.np_random
        mujoco.mj_resetData(self.model, self.data)
        self.set_valve_gravity(True)
        self._place_robot(rng)
        home = np.array(self.home_xy)
        # The hand starts away from the valve, so the oracle starts in "reach".
        while True:
            xy = self.sample_valve_xy(rng, self.valve_init_radius)
            if np.linalg.norm(xy - home) > self.home_clearance:
                break
        self.set_valve_pose([xy[0], xy[1], VALVE_REST_Z], rng.uniform(-np.pi, np.pi))
        mujoco.mj_forward(self.model, self.data)
        # Let contacts settle so the first observation is at rest.
        mujoco.mj_step(self.model, self.data, nstep=20)
        self._placed = True
        self._resets += 1

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """First call (or every call with ``reset_free=False``): a random initial state.

        Later calls in reset-free mode return the current observation unchanged; a
        ``seed`` there only reseeds the generator. ``options={"hard": True}`` forces a true
        reset (an intervention, counted in ``info["resets"]``).
        """
        super().reset(seed=seed)
        hard = bool(options and options.get("hard", False))
        if not self._placed or not self.reset_free or hard:
            self._true_reset()
        return self._get_obs(), self._get_info()

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Apply ``action`` for one 8 Hz control step; reward 0 (rewards are learned).

        Never terminates or truncates: reset-free time is segmented by the task switcher.
        """
        if not self._placed:
            raise RuntimeError("call reset() before step()")
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self._apply_action(action)
        mujoco.mj_step(self.model, self.data, nstep=FRAME_SKIP)
        if self._diverged():
            # MuJoCo has already reset the data to qpos0 (not a valid initial state): a
            # long reset-free run continues from a fresh random initial state instead,
            # counted in info["resets"] as the intervention it would be on a real robot.
            logger.warn("ValvePickup: the simulation diverged; a true reset was made")
            self._true_reset()
        return self._get_obs(), 0.0, False, False, self._get_info()

    def _diverged(self) -> bool:
        w = self.data.warning
        return any(w[k].number > 0 for k in _DIVERGENCE_WARNINGS)

    def _object_state(self) -> np.ndarray:
        return np.concatenate([self.object_pos, self.object_quat]).astype(np.float32)

    def _get_obs(self) -> dict[str, np.ndarray]:
        state = self._robot_state().astype(np.float32)
        if self.privileged_state:
            state = np.concatenate([state, self._object_state()])
        obs = {"state": state}
        if self.pixels:
            obs.update(self.render_cameras())
        if self.privileged:
            obs["object_state"] = self._object_state()
        return obs

    def _get_info(self) -> dict[str, Any]:
        # numpy scalars (not Python bool/int): TorchRL's info reader reads ``.dtype``.
        obj, hand = self.object_pos, self.hand_pos
        info: dict[str, Any] = {k: np.bool_(v) for k, v in success_flags(obj, hand).items()}
        info["oracle_milestone"] = np.int64(valve_oracle_task(obj, hand, ARENA_CENTER))
        info["resets"] = np.int64(self._resets)
        info["hand_pos"] = hand
        info["object_pos"] = obj
        info["tether_length"] = np.float64(self.tether_length)
        return info

    def render_cameras(self) -> dict[str, np.ndarray]:
        """Render every agent camera: ``{name: uint8 (H, W, 3)}``."""
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.image_size, self.image_size)
            scene = self._renderer.scene
            scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
            scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 0
        frames = {}
        for cam in self.cameras:
            self._renderer.update_scene(self.data, camera=cam, scene_option=self._scene_option)
            frames[cam] = self._renderer.render()
        return frames

    def render(self) -> np.ndarray | None:
        """``rgb_array``: the first agent camera."""
        if self.render_mode != "rgb_array":
            return None
        return self.render_cameras()[self.cameras[0]]

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
