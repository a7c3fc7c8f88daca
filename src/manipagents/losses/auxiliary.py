"""Auxiliary state prediction from the policy's visual features (Zhu et al. 2018, Sec. III-B2 item 4, App. A).

A separate three-layer MLP (200 and 100 tanh hidden units, App. A) on top of the
policy's convolutional trunk regresses the 3-D positions of the task's objects from the
camera image; its loss is the squared Euclidean error,

`L_aux = mean_n ||f(phi(o_n)) - p_n||^2`,

with `phi` the policy's visual features (convolutions and FC 128) and `p` the true
object positions. Its gradient trains the trunk and the auxiliary head only; the
policy's LSTM and action head, and the value, never see it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import MLP
from torchrl.objectives import LossModule

from manipagents.modules.actor_critic import IMAGE_FEATURES_KEY

__all__ = ["AuxiliaryStateLoss"]


def _feature_module(policy: TensorDictModuleBase, features_key: NestedKey) -> TensorDictModuleBase:
    for module in policy.modules():
        if isinstance(module, TensorDictModuleBase) and list(module.out_keys) == [features_key]:
            return module
    raise ValueError(
        f"the policy has no module writing {features_key!r} alone: AuxiliaryStateLoss needs a policy with image "
        "inputs, e.g. make_ppo_policy with an image entry in obs_shapes"
    )


class AuxiliaryStateLoss(LossModule):
    """Object-position regression from the policy's visual features (Zhu et al. 2018, App. A).

    The loss runs only the policy's visual trunk (the module writing `"image_features"`,
    shared with the policy, not copied) and its own head, a tanh MLP with
    `hidden_dims` (200, 100) and a linear output of `len(target_dims)` values:

    `loss_aux = mean ||head(phi(o)) - target[..., target_dims]||^2` (summed over the
    coordinates, averaged over all batch dimensions).

    Its optimiser (App. A: Adam, lr `1e-4`, 5 updates per collected batch) owns
    `loss.parameters()`: the head and the trunk.

    Args:
        policy: a policy with image inputs, e.g.
            [`make_ppo_policy`][manipagents.modules.make_ppo_policy].
        target_dims: indices, in the target entry's last dimension, of the object
            coordinates to predict: `(0, 1, 2)` for Lift's `("observation", "object")`
            (cube position first), `(0, 1, 2, 7, 8, 9)` for Stack's two cubes.
        hidden_dims: hidden sizes of the auxiliary head (200, 100).
        features_key: the policy's visual features.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from manipagents.modules import make_ppo_policy
        >>> policy = make_ppo_policy({("observation", "images", "front"): (32, 32, 3),
        ...                           ("observation", "robot0_eef_pos"): (3,)}, 7, lstm_hidden=8)
        >>> aux = AuxiliaryStateLoss(policy, target_dims=(0, 1, 2))
        >>> data = TensorDict({("observation", "images", "front"): torch.zeros(4, 32, 32, 3, dtype=torch.uint8),
        ...                    ("observation", "object"): torch.randn(4, 10)}, [4])
        >>> out = aux(data)
        >>> out["loss_aux"].backward()
        >>> out["aux_position_error"].shape
        torch.Size([])
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable entries.

        Attributes:
            target: the entry holding the true object positions. Defaults to
                `("observation", "object")`.
        """

        target: NestedKey = ("observation", "object")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        policy: TensorDictModuleBase,
        target_dims: Sequence[int] = (0, 1, 2),
        *,
        hidden_dims: Sequence[int] = (200, 100),
        features_key: NestedKey = IMAGE_FEATURES_KEY,
    ) -> None:
        super().__init__()
        if not target_dims:
            raise ValueError("target_dims is empty: name the coordinates of the target entry to predict")
        self.features = _feature_module(policy, features_key)
        self.features_key = features_key
        feature_dim = int(getattr(self.features, "module").out_dim)
        self.head = MLP(
            in_features=feature_dim, out_features=len(target_dims), num_cells=list(hidden_dims),
            activation_class=nn.Tanh,
        )
        self.register_buffer("target_dims", torch.as_tensor(list(target_dims), dtype=torch.long))

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        return [*self.features.in_keys, self.tensor_keys.target]

    @property
    def out_keys(self) -> list[str]:
        return ["loss_aux", "aux_position_error"]

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        target = tensordict.get(self.tensor_keys.target, None)
        if target is None:
            raise KeyError(f"AuxiliaryStateLoss needs the target entry {self.tensor_keys.target!r}")
        if int(self.target_dims.max()) >= target.shape[-1]:
            raise ValueError(
                f"target_dims {self.target_dims.tolist()} index past the last dimension ({target.shape[-1]}) of "
                f"{self.tensor_keys.target!r}"
            )
        features = self.features(tensordict.select(*self.features.in_keys).copy()).get(self.features_key)
        prediction = self.head(features)
        error = (prediction - target.index_select(-1, self.target_dims).to(prediction.dtype)).pow(2).sum(-1)
        return TensorDict(
            {"loss_aux": error.mean(), "aux_position_error": error.detach().sqrt().mean()}, batch_size=[]
        )
