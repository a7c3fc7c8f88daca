"""Policy building blocks as TensorDict modules: encoders, heads, distributions, recurrent cores."""

from torchrl.modules import set_recurrent_mode

from manipagents.modules.crop import CropRandomizer, center_crop, crop_images, random_crop
from manipagents.modules.distributions import GMM
from manipagents.modules.encoders import IMAGE_CORES, ObservationEncoder, ResNet18Conv, ShallowConv, VisualCore
from manipagents.modules.heads import LOW_NOISE_STD, DeterministicHead, GaussianHead, GMMHead, set_low_noise_eval
from manipagents.modules.policies import (
    HEADS,
    DeterministicActor,
    RNNHorizonPolicy,
    StochasticActor,
    is_recurrent,
    make_actor,
)
from manipagents.modules.recurrent import RECURRENT_KINDS, make_recurrent_core
from manipagents.modules.spatial_softmax import SpatialSoftmax

__all__ = [
    "CropRandomizer",
    "DeterministicActor",
    "DeterministicHead",
    "GMM",
    "GMMHead",
    "GaussianHead",
    "HEADS",
    "IMAGE_CORES",
    "LOW_NOISE_STD",
    "ObservationEncoder",
    "RECURRENT_KINDS",
    "RNNHorizonPolicy",
    "ResNet18Conv",
    "ShallowConv",
    "SpatialSoftmax",
    "StochasticActor",
    "VisualCore",
    "center_crop",
    "crop_images",
    "is_recurrent",
    "make_actor",
    "make_recurrent_core",
    "random_crop",
    "set_low_noise_eval",
    "set_recurrent_mode",
]
