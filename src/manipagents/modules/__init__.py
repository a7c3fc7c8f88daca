"""Policy building blocks as TensorDict modules: encoders, heads, distributions, recurrent cores."""

from torchrl.modules import set_recurrent_mode

from manipagents.modules.critics import (
    ActionSampler,
    ArgmaxQPolicy,
    PerturbationActor,
    PolicySampler,
    QEnsemble,
    QNetwork,
    cat_broadcast,
    evaluation_mode,
    make_qvalue_ensemble,
)
from manipagents.modules.actor_critic import IMAGE_FEATURES_KEY, PRIVILEGED_STATE_KEY, EncodedMLP, GaussianPolicyHead, make_ppo_policy, make_privileged_value, make_state_value  # noqa: E501
from manipagents.modules.crop import CropRandomizer, center_crop, crop_images, random_crop
from manipagents.modules.discriminator import Discriminator
from manipagents.modules.distributions import GMM
from manipagents.modules.encoders import (
    IMAGE_CORES,
    ObservationEncoder,
    ResNet18Conv,
    ShallowConv,
    VisualCore,
    encode_observation,
)
from manipagents.modules.heads import (
    LOW_NOISE_STD,
    DeterministicHead,
    GaussianHead,
    GMMHead,
    make_mlp,
    set_low_noise_eval,
)
from manipagents.modules.policies import (
    HEADS,
    DeterministicActor,
    RNNHorizonPolicy,
    StochasticActor,
    is_recurrent,
    make_actor,
)
from manipagents.modules.lstm import LSTM
from manipagents.modules.recurrent import RECURRENT_KINDS, RecurrentCore
from manipagents.modules.spatial_softmax import SpatialSoftmax
from manipagents.modules.tanh_gaussian import CQLPolicy, TanhGaussianHead, make_tanh_gaussian_actor
from manipagents.modules.vae import PRIORS, VAE
from manipagents.modules.hierarchical import (
    BCQStateValue,
    HierarchicalPolicy,
    SubgoalPlanner,
    SubgoalProposer,
    ValueGuidedPlanner,
)

__all__ = [
    "IMAGE_FEATURES_KEY",
    "PRIVILEGED_STATE_KEY",
    "EncodedMLP",
    "GaussianPolicyHead",
    "make_ppo_policy",
    "make_privileged_value",
    "make_state_value",
    "BCQStateValue",
    "HierarchicalPolicy",
    "SubgoalPlanner",
    "SubgoalProposer",
    "ValueGuidedPlanner",
    "ActionSampler",
    "ArgmaxQPolicy",
    "CQLPolicy",
    "CropRandomizer",
    "DeterministicActor",
    "DeterministicHead",
    "Discriminator",
    "GMM",
    "GMMHead",
    "GaussianHead",
    "HEADS",
    "IMAGE_CORES",
    "LOW_NOISE_STD",
    "LSTM",
    "ObservationEncoder",
    "PRIORS",
    "PerturbationActor",
    "PolicySampler",
    "QEnsemble",
    "QNetwork",
    "RECURRENT_KINDS",
    "RNNHorizonPolicy",
    "RecurrentCore",
    "ResNet18Conv",
    "ShallowConv",
    "SpatialSoftmax",
    "StochasticActor",
    "TanhGaussianHead",
    "VAE",
    "VisualCore",
    "cat_broadcast",
    "center_crop",
    "crop_images",
    "encode_observation",
    "evaluation_mode",
    "is_recurrent",
    "make_actor",
    "make_mlp",
    "make_qvalue_ensemble",
    "make_tanh_gaussian_actor",
    "random_crop",
    "set_low_noise_eval",
    "set_recurrent_mode",
]
