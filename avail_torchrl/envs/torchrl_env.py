"""The tethered-valve tasks as TorchRL environments, with the project's keys.

TorchRL's ``GymEnv`` renames a Dict observation's ``state`` entry to ``observation``
(its convention for a single state vector) and drops ``info``. The project's keys
(``docs/conventions.md``) call the proprioception ``state`` and read the ground truth
(``success_*``, ``oracle_milestone``) from the tensordict, so :func:`make_valve_env` wraps
``GymEnv`` with a ``RenameTransform`` back to ``state`` and an info reader with specs.
"""

from __future__ import annotations

from typing import Any

import torch
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import GymEnv, RenameTransform, TransformedEnv, default_info_dict_reader

# importing a submodule runs avail_torchrl.envs' __init__, which registers the gym ids
from avail_torchrl.envs._valve_base import VALVE_MILESTONES

__all__ = ["GROUND_TRUTH_KEYS", "ground_truth_spec", "make_valve_env"]

#: ``info`` entries copied into the tensordict (evaluation and the oracle predictor only).
GROUND_TRUTH_KEYS = (
    "success_reach",
    "success_reposition",
    "success_pickup",
    "oracle_milestone",
    "resets",
    "hand_pos",
    "object_pos",
)


def ground_truth_spec() -> Composite:
    """Specs of :data:`GROUND_TRUTH_KEYS`."""
    flag = Unbounded(shape=(), dtype=torch.bool)
    return Composite(
        success_reach=flag,
        success_reposition=flag.clone(),
        success_pickup=flag.clone(),
        oracle_milestone=Categorical(len(VALVE_MILESTONES), shape=(), dtype=torch.int64),
        resets=Unbounded(shape=(), dtype=torch.int64),
        hand_pos=Unbounded(shape=(3,), dtype=torch.float64),
        object_pos=Unbounded(shape=(3,), dtype=torch.float64),
        shape=(),
    )


def make_valve_env(
    env_id: str = "avail_torchrl/ValvePickupLite-v0",
    ground_truth: bool = True,
    device: torch.device | str | None = None,
    **env_kwargs: Any,
) -> TransformedEnv:
    """A TorchRL env of a ``ValvePickup*`` task with ``state`` (not ``observation``).

    Args:
        env_id: ``avail_torchrl/ValvePickup-v0`` or ``avail_torchrl/ValvePickupLite-v0``.
        ground_truth: read :data:`GROUND_TRUTH_KEYS` from ``info`` into the tensordict.
        device: the env's device.
        **env_kwargs: for the gymnasium env (``pixels``, ``privileged``, ``reset_free``,
            ``image_size``, ...).

    Returns:
        ``TransformedEnv(GymEnv(env_id), RenameTransform("observation" -> "state"))``.

    Example:
        >>> env = make_valve_env(pixels=False)
        >>> td = env.rollout(2)
        >>> td["next", "state"].shape, td["next", "oracle_milestone"].dtype
        (torch.Size([2, 8]), torch.int64)
    """
    base = GymEnv(env_id, device=device, **env_kwargs)
    if ground_truth:
        spec = ground_truth_spec()
        base.set_info_dict_reader(default_info_dict_reader(list(GROUND_TRUTH_KEYS), spec=spec))
    return TransformedEnv(base, RenameTransform(["observation"], ["state"]))
