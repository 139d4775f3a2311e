"""Loss modules of AVAIL: multi-task VICE classifiers and DroQ."""

from avail_torchrl.objectives.droq import DroQLoss
from avail_torchrl.objectives.vice import VICELoss

__all__ = ["DroQLoss", "VICELoss"]
