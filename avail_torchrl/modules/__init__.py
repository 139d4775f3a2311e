"""Networks of AVAIL: pixel encoder, K-head MLPs, success classifiers, task predictors, DroQ
actor/critic and their action distribution."""

from avail_torchrl.modules.actor_critic import (
    DroQNetworks,
    ObservationEncoder,
    make_actor_head,
    make_droq_networks,
    make_encoder,
    make_qvalue_head,
)
from avail_torchrl.modules.classifiers import SuccessClassifierNet, SuccessClassifiers
from avail_torchrl.modules.distributions import FastTanhNormal
from avail_torchrl.modules.encoders import PixelEncoder, stack_cameras
from avail_torchrl.modules.multihead import GeometricDropout, MilestoneMLP, make_mlp
from avail_torchrl.modules.task_predictors import (
    LearnedTaskPredictor,
    NaiveTaskPredictor,
    OracleTaskPredictor,
    TaskPredictor,
    make_task_predictor,
)

__all__ = [
    "DroQNetworks",
    "FastTanhNormal",
    "GeometricDropout",
    "LearnedTaskPredictor",
    "MilestoneMLP",
    "NaiveTaskPredictor",
    "ObservationEncoder",
    "OracleTaskPredictor",
    "PixelEncoder",
    "SuccessClassifierNet",
    "SuccessClassifiers",
    "TaskPredictor",
    "make_actor_head",
    "make_droq_networks",
    "make_encoder",
    "make_mlp",
    "make_qvalue_head",
    "make_task_predictor",
    "stack_cameras",
]
