"""TorchRL transforms of AVAIL: VICE reward, task switching, random shift, action safety."""

from avail_torchrl.transforms.action_safety import ActionSafety
from avail_torchrl.transforms.random_shift import RandomShift, random_shift
from avail_torchrl.transforms.task_switch import TaskSwitch
from avail_torchrl.transforms.vice_reward import VICEReward, classifier_reward

__all__ = [
    "ActionSafety",
    "RandomShift",
    "TaskSwitch",
    "VICEReward",
    "classifier_reward",
    "random_shift",
]
