"""avail_torchrl.envs: the simulated tethered-valve tasks (the paper's appendix "Valve3 Task").

Importing this package registers the gymnasium ids ``avail_torchrl/ValvePickup-v0``
(16-DoF hand, 22-D action, 29-D state, 84x84 cameras) and
``avail_torchrl/ValvePickupLite-v0`` (4-DoF gripper, 8-D state, 48x48 cameras). Neither
has a time limit: they are reset-free and never end an episode on their own.
"""

import gymnasium as gym

from avail_torchrl.envs._valve_base import (
    PICKUP_TARGET,
    SUCCESS_RADIUS,
    TETHER_LENGTH,
    VALVE_MILESTONES,
    success_flags,
    valve_oracle_task,
)
from avail_torchrl.envs.reset_free import ResetFree
from avail_torchrl.envs.scripted import ScriptedRollout, ScriptedValveController, rollout_scripted
from avail_torchrl.envs.valve import ValvePickupEnv
from avail_torchrl.envs.valve_lite import ValvePickupLiteEnv

__all__ = [
    "PICKUP_TARGET",
    "SUCCESS_RADIUS",
    "TETHER_LENGTH",
    "VALVE_MILESTONES",
    "ResetFree",
    "ScriptedRollout",
    "ScriptedValveController",
    "ValvePickupEnv",
    "ValvePickupLiteEnv",
    "rollout_scripted",
    "success_flags",
    "valve_oracle_task",
]

# registered before the TorchRL helper is imported (it makes envs by id)
for _id, _entry in (
    ("avail_torchrl/ValvePickup-v0", "avail_torchrl.envs.valve:ValvePickupEnv"),
    ("avail_torchrl/ValvePickupLite-v0", "avail_torchrl.envs.valve_lite:ValvePickupLiteEnv"),
):
    if _id not in gym.registry:
        gym.register(id=_id, entry_point=_entry, max_episode_steps=None)

from avail_torchrl.envs.torchrl_env import make_valve_env  # noqa: E402

__all__ += ["make_valve_env"]
