"""The GAIL discriminator of Zhu et al. 2018: an object-centric MLP that outputs one logit.

`D_psi(s[, a]) = sigmoid(MLP(([features(s)[, a]] - mu) / sigma))` (Sec. III-B.3, App. A,
App. C), with `mu`, `sigma` the per-feature mean and (floored) standard deviation of the
demonstrations (`Discriminator.standardize`; identity until it is called). The
module returns the logit, not the probability: the loss and the reward take it through
stable log-sigmoid / softplus functions (see `GAILDiscriminatorLoss` and `gail_reward`
in `manipagents.losses`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torchrl.modules import MLP

from manipagents.modules.encoders import ObservationEncoder

__all__ = ["Discriminator"]


class Discriminator(TensorDictModuleBase):
    """`logit = MLP([x_1, ..., x_k[, a]])`, MLP 100-64 with tanh and one linear output (App. A).

    Object-centric by configuration (Sec. III-B.3, App. C): it reads only the entries
    named in `feature_shapes` (typically the task's object features,
    `("observation", "object")`) and, when `action_dim` is given, the action. Everything
    else in the TensorDict (arm and gripper proprioception, images, the simulator state)
    is never read, so it can neither influence the logit nor receive gradients. Leave the
    action out to discriminate on states alone (Fig. 5a). Entries are flattened and
    concatenated in sorted key order (`in_keys`), cast to float32, and the logit is
    written to `out_key` with shape `[*B, 1]`; any leading batch dimensions work.

    Input standardisation. Object features vary by centimetres (Lift's cube moves in a
    6 cm square; the gripper-to-cube displacement shrinks from about 20 cm to under
    3 cm): raw, they barely move a tanh MLP at its default initialisation, and a few
    discriminator updates per batch cannot tell demonstration states from the policy's.
    `standardize(demonstrations)` stores `mu` and `sigma = max(std, min_scale)` (buffers,
    saved with the weights); the floor keeps near-constant features (a resting cube's
    tilt) from turning numerical noise into a decisive feature.

    Args:
        feature_shapes: the observation entries the discriminator reads and the shape
            of one sample of each (low-dimensional, no batch dimensions).
        action_dim: size of the action, or `None` for a state-only discriminator.
        hidden_dims: MLP hidden sizes, `(100, 64)` in App. A.
        feature_dims: indices of the entries of the concatenated input that the MLP
            reads, `None` for all of them. App. C names a subset of the object features
            per task (block lifting: only the gripper-to-block displacement, dims 7-9 of
            Lift's `object` vector); the rest (the cube's pose) is never read.
        action_key: where the action is read. Defaults to `"action"`.
        out_key: where the logit is written. Defaults to `"disc_logit"`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> disc = Discriminator({("observation", "object"): (10,)})
        >>> disc.in_keys
        [('observation', 'object')]
        >>> batch = TensorDict({("observation", "object"): torch.zeros(4, 10),
        ...                     ("observation", "robot0_eef_pos"): torch.zeros(4, 3)}, [4])
        >>> disc(batch)["disc_logit"].shape
        torch.Size([4, 1])
    """

    def __init__(
        self,
        feature_shapes: Mapping[NestedKey, Sequence[int]],
        *,
        action_dim: int | None = None,
        hidden_dims: Sequence[int] = (100, 64),
        feature_dims: Sequence[int] | None = None,
        action_key: NestedKey = "action",
        out_key: NestedKey = "disc_logit",
    ) -> None:
        super().__init__()
        if not feature_shapes:
            raise ValueError("feature_shapes is empty: the discriminator needs at least one observation entry")
        shapes = {unravel_key(key): tuple(int(s) for s in shape) for key, shape in feature_shapes.items()}
        images = [key for key, shape in shapes.items() if len(shape) == 3]
        if images:
            raise ValueError(
                f"the discriminator reads low-dimensional features, but {images} have image shapes "
                f"{[shapes[key] for key in images]}: give it object features (App. C) instead"
            )
        if action_dim is not None:
            action_key = unravel_key(action_key)
            if action_key in shapes:
                raise ValueError(f"{action_key!r} is both a feature and the action key")
            shapes[action_key] = (int(action_dim),)
        self.encoder = ObservationEncoder(shapes)
        width = self.encoder.out_dim
        if feature_dims is not None:
            dims = [int(i) for i in feature_dims]
            if not dims or len(set(dims)) != len(dims) or not all(0 <= i < width for i in dims):
                raise ValueError(
                    f"feature_dims must be distinct indices in [0, {width}) of the discriminator's "
                    f"{width}-D input ({self.encoder.in_keys}), got {list(feature_dims)}"
                )
            width = len(dims)
            self.register_buffer("feature_index", torch.tensor(dims, dtype=torch.long))
        else:
            self.feature_index = None
        self.mlp = MLP(
            in_features=width,
            out_features=1,
            num_cells=list(hidden_dims),
            activation_class=nn.Tanh,
        )
        self.register_buffer("feature_loc", torch.zeros(width))
        self.register_buffer("feature_scale", torch.ones(width))
        self.in_keys: list[NestedKey] = list(self.encoder.in_keys)
        self.out_keys: list[NestedKey] = [unravel_key(out_key)]
        self.reads_action = action_dim is not None

    def logits(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The logit `[*B, 1]` of the samples in `tensordict`, without writing it anywhere."""
        values = []
        for key in self.in_keys:
            value = tensordict.get(key, None)
            if value is None:
                present = sorted(tensordict.keys(include_nested=True, leaves_only=True), key=str)
                raise KeyError(f"the discriminator reads {key!r}, which this TensorDict lacks; it holds {present}")
            values.append(value)
        return self.mlp((self._features(values) - self.feature_loc) / self.feature_scale)

    def _features(self, values: Sequence[torch.Tensor]) -> torch.Tensor:
        """The concatenated inputs `[*B, D]`, restricted to `feature_dims` when given."""
        x = self.encoder(*values)
        return x if self.feature_index is None else x.index_select(-1, self.feature_index)

    @torch.no_grad()
    def standardize(self, samples: TensorDictBase, *, min_scale: float = 1e-2) -> None:
        """Standardise the inputs with the per-feature mean and std of `samples` (e.g. the demonstrations).

        `mu = mean(x)`, `sigma = max(std(x), min_scale)` over the flattened batch of
        `samples`, which must hold every entry the discriminator reads.
        """
        if not min_scale > 0:
            raise ValueError(f"min_scale must be positive, got {min_scale}")
        missing = [key for key in self.in_keys if key not in samples.keys(include_nested=True)]
        if missing:
            raise KeyError(f"cannot standardise the discriminator: the samples lack {missing}")
        flat = samples.select(*self.in_keys).reshape(-1)
        if flat.numel() < 2:
            raise ValueError(f"standardising needs at least 2 samples, got {flat.numel()}")
        x = self._features([flat.get(key) for key in self.in_keys])
        self.feature_loc.copy_(x.mean(0))
        self.feature_scale.copy_(x.std(0).clamp_min(min_scale))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], self.logits(tensordict))
        return tensordict
