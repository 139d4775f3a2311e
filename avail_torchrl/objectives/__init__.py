"""Loss modules of AVAIL: multi-task VICE classifiers and DroQ."""

from avail_torchrl.objectives.droq import DroQLoss, make_update_step
from avail_torchrl.objectives.vice import VICELoss

__all__ = ["DroQLoss", "VICELoss", "make_update_step"]
