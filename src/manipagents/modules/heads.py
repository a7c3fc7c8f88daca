"""Action heads: features → actions or action-distribution parameters (robomimic App. D.1, J).

Each head is an MLP (ReLU hidden layers, robomimic App. D.1) whose last linear layer
produces raw outputs, followed by the head's parametrisation (robomimic 0.3.0's
`policy_nets`):

* [`DeterministicHead`][manipagents.modules.DeterministicHead] — `a = tanh(raw)`;
* [`GaussianHead`][manipagents.modules.GaussianHead] — `mu = tanh(clamp(raw_mu, -9, 9))`,
  `sigma = clamp(softplus(raw_sigma) * init_std / softplus(0), min_std, max_std)`
  (`GaussianActorNetwork`);
* [`GMMHead`][manipagents.modules.GMMHead] — `K` modes with `mu_k = tanh(raw_mu_k)`,
  `sigma_k = softplus(raw_sigma_k) + min_std` and mixture logits (`GMMActorNetwork`).

Low-noise evaluation (robomimic App. J): in `eval()` mode a stochastic head with
`low_noise_eval=True` replaces every standard deviation by `1e-4`, so that
sampling picks a mode and returns (almost exactly) its mean. Losses must score data
under the *trained* distribution, so they run the actor inside
[`set_low_noise_eval`][manipagents.modules.set_low_noise_eval]`(actor, False)`.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Literal

import torch
from torch import nn
from torch.nn import functional as F
from torchrl.modules import MLP

__all__ = ["DeterministicHead", "GaussianHead", "GMMHead", "LOW_NOISE_STD", "make_mlp", "set_low_noise_eval"]

LOW_NOISE_STD = 1e-4
STD_ACTIVATIONS = ("softplus", "exp", None)


class ReLU(nn.ReLU):
    """`max(x, 0)`, overwriting `x` (its linear layer's fresh output) where that is free.

    In place, the ReLU saves an allocation per layer: on CPU about 0.3 ms per 1000x400
    activation, a quarter of a critic's forward on BCQ's 10-sample target. It runs in
    place when no gradient flows through `x` (targets, rollouts) or when `x` is a
    graph tensor of its own; on a view (what a linear layer returns for `[B, K, D]`
    inputs) autograd would re-base the view and copy through `as_strided` in the
    backward (CQL's critics on 1024 x 31 actions took 1.25x as long), so there it
    allocates. Under `torch.compile` it is out of place: the compiler plans the
    memory itself, and reading `x.grad_fn` would break the graph at every layer.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.compiler.is_compiling():
            return torch.relu(x)
        if not x.requires_grad or (x.grad_fn is not None and not x._is_view()):
            return torch.relu_(x)
        return torch.relu(x)


def make_mlp(in_features: int, out_features: int, hidden_dims: Sequence[int]) -> MLP:
    """ReLU MLP with a linear output (robomimic App. D.1), the trunk of every head, critic and VAE.

    Examples:
        >>> import torch
        >>> make_mlp(5, 2, (8, 8))(torch.zeros(3, 5)).shape
        torch.Size([3, 2])
    """
    return MLP(
        in_features=in_features,
        out_features=out_features,
        num_cells=list(hidden_dims),
        activation_class=ReLU,
    )


class DeterministicHead(nn.Module):
    """`features → tanh(MLP(features))`, an action in `[-1, 1]^action_dim`."""

    out_keys = ("action",)

    def __init__(self, in_features: int, action_dim: int, hidden_dims: Sequence[int] = ()) -> None:
        super().__init__()
        self.mlp = make_mlp(in_features, action_dim, hidden_dims)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.mlp(features))


class _StochasticHead(nn.Module):
    """What the Gaussian and GMM heads share: low-noise evaluation (App. J)."""

    def __init__(self, low_noise_eval: bool) -> None:
        super().__init__()
        self.low_noise_eval = low_noise_eval

    @property
    def low_noise(self) -> bool:
        """Whether the scales are replaced by `LOW_NOISE_STD` now (`eval()` mode with `low_noise_eval`)."""
        return self.low_noise_eval and not self.training


class GaussianHead(_StochasticHead):
    """`features → (loc, scale)` of a diagonal Gaussian (robomimic `GaussianActorNetwork`, BC settings).

    With `raw_loc, raw_scale` the MLP's outputs:

    * `loc = tanh(clamp(raw_loc, *mean_limits))`;
    * `scale = clamp(f(raw_scale), min_std, max_std)`, where `f` is `std_activation`:
      `"softplus"` gives `softplus(raw) * init_std / softplus(0)` (so `init_std` at
      `raw = 0`), `"exp"` gives `exp(raw)` (the MLP predicts `log sigma`) and `None` the raw
      value; with `fixed_std=True` the scale is the constant `clamp(init_std, min_std,
      max_std)` and the MLP predicts the mean only;
    * in `eval()` with `low_noise_eval`, `scale = LOW_NOISE_STD` (robomimic samples the mean).

    The defaults are robomimic 0.3.0's BC-Gaussian ones (`algo.gaussian`: `init_std`
    0.1, `min_std` 0.01, upper limit 7.5, softplus). The floor is a clamp, not an offset
    as in [`GMMHead`][manipagents.modules.GMMHead]. `init_last_fc_weight` initialises the
    output layer's weights and biases uniformly in `[-w, w]` (robomimic's CQL actor uses
    1e-3).

    Examples:
        >>> import torch
        >>> head = GaussianHead(4, 2)
        >>> with torch.no_grad():
        ...     _ = head.mlp[-1].weight.zero_(), head.mlp[-1].bias.zero_()
        >>> head(torch.randn(3, 4))[1].detach()  # init_std where the raw scale is 0
        tensor([[0.1000, 0.1000],
                [0.1000, 0.1000],
                [0.1000, 0.1000]])
    """

    out_keys = ("loc", "scale")

    def __init__(
        self,
        in_features: int,
        action_dim: int,
        hidden_dims: Sequence[int] = (),
        *,
        init_std: float = 0.1,
        min_std: float = 0.01,
        max_std: float = 7.5,
        std_activation: Literal["softplus", "exp"] | None = "softplus",
        fixed_std: bool = False,
        mean_limits: tuple[float, float] = (-9.0, 9.0),
        init_last_fc_weight: float | None = None,
        low_noise_eval: bool = True,
    ) -> None:
        super().__init__(low_noise_eval)
        if std_activation not in STD_ACTIVATIONS:
            raise ValueError(f"std_activation must be one of {list(STD_ACTIVATIONS)}, got {std_activation!r}")
        if not 0 <= min_std < max_std:
            raise ValueError(f"scale limits must satisfy 0 <= min_std < max_std, got min_std={min_std}, max_std={max_std}")
        if init_std <= 0:
            raise ValueError(f"init_std must be positive, got {init_std}")
        self.action_dim = action_dim
        self.init_std, self.min_std, self.max_std = init_std, min_std, max_std
        self.std_activation, self.fixed_std, self.mean_limits = std_activation, fixed_std, tuple(mean_limits)
        self.mlp = make_mlp(in_features, action_dim if fixed_std else 2 * action_dim, hidden_dims)
        if init_last_fc_weight is not None:
            last = self.mlp[-1]
            nn.init.uniform_(last.weight, -init_last_fc_weight, init_last_fc_weight)
            nn.init.uniform_(last.bias, -init_last_fc_weight, init_last_fc_weight)

    def scale(self, raw_scale: torch.Tensor) -> torch.Tensor:
        """`clamp(f(raw_scale), min_std, max_std)` (the trained scale, whatever the mode)."""
        if self.std_activation == "softplus":
            raw_scale = F.softplus(raw_scale) * (self.init_std / math.log(2.0))
        elif self.std_activation == "exp":
            raw_scale = raw_scale.exp()
        return raw_scale.clamp(self.min_std, self.max_std)

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        raw = self.mlp(features)
        raw_loc = raw if self.fixed_std else raw[..., : self.action_dim]
        loc = torch.tanh(raw_loc.clamp(*self.mean_limits))
        if self.low_noise:
            return loc, torch.full_like(loc, LOW_NOISE_STD)
        if self.fixed_std:
            return loc, torch.full_like(loc, min(max(self.init_std, self.min_std), self.max_std))
        return loc, self.scale(raw[..., self.action_dim :])


class GMMHead(_StochasticHead):
    """`features → (loc [..., K, D], scale [..., K, D], logits [..., K])` of a Gaussian mixture.

    `loc_k = tanh(raw_loc_k)`, `scale_k = softplus(raw_scale_k) + min_std` (robomimic
    `GMMActorNetwork`, `min_std` 1e-4) and the mixture logits as they come; in `eval()`
    with `low_noise_eval` every scale is `LOW_NOISE_STD` (App. J).
    """

    out_keys = ("loc", "scale", "logits")

    def __init__(
        self,
        in_features: int,
        action_dim: int,
        hidden_dims: Sequence[int] = (),
        *,
        num_modes: int = 5,
        min_std: float = 1e-4,
        low_noise_eval: bool = True,
    ) -> None:
        super().__init__(low_noise_eval)
        if num_modes < 1:
            raise ValueError(f"num_modes must be at least 1, got {num_modes}")
        if min_std < 0:
            raise ValueError(f"min_std must be non-negative, got {min_std}")
        self.action_dim = action_dim
        self.num_modes = num_modes
        self.min_std = min_std
        self.mlp = make_mlp(in_features, num_modes * (2 * action_dim + 1), hidden_dims)

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        k, d = self.num_modes, self.action_dim
        raw_loc, raw_scale, logits = self.mlp(features).split((k * d, k * d, k), dim=-1)
        lead = features.shape[:-1]
        loc = torch.tanh(raw_loc).reshape(*lead, k, d)
        if self.low_noise:
            return loc, torch.full_like(loc, LOW_NOISE_STD), logits
        return loc, (F.softplus(raw_scale) + self.min_std).reshape(*lead, k, d), logits


@contextmanager
def set_low_noise_eval(module: nn.Module, enabled: bool) -> Iterator[None]:
    """Temporarily switch low-noise evaluation on or off for every stochastic head in `module`."""
    heads = [m for m in module.modules() if isinstance(m, _StochasticHead)]
    previous = [head.low_noise_eval for head in heads]
    for head in heads:
        head.low_noise_eval = enabled
    try:
        yield
    finally:
        for head, value in zip(heads, previous):
            head.low_noise_eval = value
