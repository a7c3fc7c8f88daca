"""Conditional VAE with a N(0, I) or a learned observation-conditioned GMM prior (robomimic App. C.2, D.2).

Models `p(x | c)`: what `x` is — BCQ's actions, or the subgoal observations of the
HBC/IRIS planner — is up to the caller; `c` is an observation. Encoder, decoder and
GMM prior each have their own [`ObservationEncoder`][manipagents.modules.ObservationEncoder] over the
condition keys, as in robomimic's `VAE`.

* encoder `q(z | x, c) = N(mu, diag(exp(logvar)))` with `[mu, logvar] = MLP([x, phi_q(c)])`;
* decoder `x_hat = MLP([z, phi_p(c)])`, tanh-squashed when `output_squash="tanh"`
  (actions), unbounded otherwise (observations, subgoals);
* prior `"normal"`: `N(0, I)`, `KL` in closed form
  `0.5 * sum(mu^2 + exp(logvar) - 1 - logvar)`;
* prior `"gmm"`: `p(z | c) = sum_k w_k(c) N(mu_k(c), diag(exp(logvar_k(c))))` with
  `K` modes and learned (or uniform) weights; `KL` by the one-sample estimate
  `log q(z | x, c) - log p(z | c)` at the reparameterised `z` that is also decoded.

Log-variances are clamped to `logvar_range` ((-8, 30): `log sigma` in (-4, 15), as
robomimic) when sampling and in the GMM log-densities; the closed-form KL uses the raw
encoder output, as robomimic. Latents drawn from the prior are clipped to
`[-latent_clip, latent_clip]` when `latent_clip` is set (robomimic default: off).

The reconstruction loss is the squared error averaged over `x`'s elements and the KL
is summed over latent dimensions (robomimic `VAE.reconstruction_loss`/`kl_loss`);
both are returned per sample.

Conditions are passed as a TensorDict holding `VAE.in_keys` (e.g. the batch, or
`batch["next"]`) or, when there is a single condition key, as that tensor.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from manipagents.modules.critics import cat_broadcast
from manipagents.modules.encoders import ObservationEncoder, encode_observation
from manipagents.modules.heads import make_mlp

__all__ = ["PRIORS", "VAE"]

PRIORS = ("normal", "gmm")
_LOG_2PI = math.log(2.0 * math.pi)

Condition = TensorDictBase | torch.Tensor | None


def _log_normal(z: torch.Tensor, mean: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """`log N(z; mean, diag(exp(logvar)))` summed over the last dim."""
    return -0.5 * (logvar + (z - mean).square() / logvar.exp() + _LOG_2PI).sum(-1)


class VAE(nn.Module):
    """Conditional VAE `p(x | c)`; see the module docstring for the equations.

    Args:
        x_dim: size of the reconstructed vector `x`.
        condition_shapes: condition entries and their shapes; `None` for an
            unconditional VAE (normal prior only).
        latent_dim: size of `z` (14 for BCQ, 16 for the HBC planner).
        encoder_dims, decoder_dims: hidden sizes ((300, 400); (1024, 1024) for MH).
        prior: `"normal"` or `"gmm"` (observation-conditioned, MH data).
        prior_dims: hidden sizes of the GMM prior network.
        num_modes: GMM modes `K` (10).
        learn_mode_weights: learn the GMM weights; uniform `1 / K` otherwise.
        output_squash: `"tanh"` to bound reconstructions to `[-1, 1]` (actions) or `None`.
        latent_clip: clip prior latents to `[-latent_clip, latent_clip]` when sampling.
        logvar_range: clamp range of the log-variances.
        **encoder_kwargs: options of [`ObservationEncoder`][manipagents.modules.ObservationEncoder].

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> vae = VAE(7, {("observation", "state"): (10,)}, latent_dim=14, encoder_dims=(32,),
        ...           decoder_dims=(32,), prior="gmm", prior_dims=(32,), output_squash="tanh")
        >>> batch = TensorDict({"action": torch.zeros(8, 7), ("observation", "state"): torch.zeros(8, 10)}, [8])
        >>> terms = vae.loss_terms(batch["action"], batch)
        >>> terms["reconstruction_loss"].shape, terms["kl_loss"].shape
        (torch.Size([8]), torch.Size([8]))
        >>> vae.sample(batch, 10).shape
        torch.Size([8, 10, 7])
    """

    def __init__(
        self,
        x_dim: int,
        condition_shapes: Mapping[NestedKey, Sequence[int]] | None = None,
        *,
        latent_dim: int = 14,
        encoder_dims: Sequence[int] = (300, 400),
        decoder_dims: Sequence[int] = (300, 400),
        prior: Literal["normal", "gmm"] = "normal",
        prior_dims: Sequence[int] = (300, 400),
        num_modes: int = 10,
        learn_mode_weights: bool = True,
        output_squash: Literal["tanh"] | None = None,
        latent_clip: float | None = None,
        logvar_range: tuple[float, float] = (-8.0, 30.0),
        **encoder_kwargs: Any,
    ) -> None:
        super().__init__()
        if prior not in PRIORS:
            raise ValueError(f"unknown prior {prior!r}: expected one of {PRIORS}")
        if prior == "gmm" and not condition_shapes:
            raise ValueError("the GMM prior is conditioned on the observation: give condition_shapes")
        if output_squash not in ("tanh", None):
            raise ValueError(f"unknown output_squash {output_squash!r}: expected 'tanh' or None")
        if num_modes < 1:
            raise ValueError(f"num_modes must be at least 1, got {num_modes}")
        self.x_dim = x_dim
        self.latent_dim = latent_dim
        self.prior = prior
        self.num_modes = num_modes
        self.learn_mode_weights = learn_mode_weights
        self.output_squash = output_squash
        self.latent_clip = latent_clip
        self.logvar_range = logvar_range

        def encoder() -> ObservationEncoder | None:
            return ObservationEncoder(condition_shapes, **encoder_kwargs) if condition_shapes else None

        self.encoder_condition = encoder()
        self.decoder_condition = encoder()
        feature_dim = 0 if self.encoder_condition is None else self.encoder_condition.out_dim
        self.encoder_mlp = make_mlp(x_dim + feature_dim, 2 * latent_dim, encoder_dims)
        self.decoder_mlp = make_mlp(latent_dim + feature_dim, x_dim, decoder_dims)
        if prior == "gmm":
            self.prior_condition = encoder()
            outputs = num_modes * 2 * latent_dim + (num_modes if learn_mode_weights else 0)
            self.prior_mlp = make_mlp(feature_dim, outputs, prior_dims)
        self.in_keys: list[NestedKey] = [] if self.encoder_condition is None else list(self.encoder_condition.in_keys)

    def _features(self, encoder: ObservationEncoder | None, condition: Condition) -> torch.Tensor | None:
        if encoder is None:
            if condition is not None:
                raise ValueError("this VAE is unconditional: pass condition=None")
            return None
        if condition is None:
            raise ValueError(f"this VAE is conditioned on {self.in_keys}: pass a condition")
        if isinstance(condition, torch.Tensor):
            if len(self.in_keys) != 1:
                raise ValueError(f"a tensor condition needs exactly one condition key, this VAE has {self.in_keys}")
            condition = TensorDict({self.in_keys[0]: condition}, batch_size=[])
        return encode_observation(encoder, condition)

    def encode(self, x: torch.Tensor, condition: Condition = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior `q(z | x, c)` parameters `(mean, logvar)`, each `[*B, latent_dim]`."""
        features = self._features(self.encoder_condition, condition)
        inputs = x if features is None else torch.cat([x, features], dim=-1)
        mean, logvar = self.encoder_mlp(inputs).chunk(2, dim=-1)
        return mean, logvar

    def reparameterize(self, mean: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
        """`z = mean + exp(logvar / 2) * eps`, `eps ~ N(0, I)`, with clamped `logvar`."""
        std = (0.5 * logvar.clamp(*self.logvar_range)).exp()
        return mean + std * torch.randn_like(std)

    def decode(self, z: torch.Tensor, condition: Condition = None) -> torch.Tensor:
        """`x_hat` for latents `z [*B, *S, latent_dim]` and a condition of batch `[*B]`."""
        features = self._features(self.decoder_condition, condition)
        out = self.decoder_mlp(z if features is None else cat_broadcast(features, z, features_first=False))
        return torch.tanh(out) if self.output_squash == "tanh" else out

    def prior_parameters(self, condition: Condition) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """GMM prior `(means [*B, K, D], logvars [*B, K, D], log_weights [*B, K])` (`prior="gmm"`)."""
        if self.prior != "gmm":
            raise ValueError("prior_parameters is only defined for prior='gmm'")
        out = self.prior_mlp(self._features(self.prior_condition, condition))
        k, d = self.num_modes, self.latent_dim
        lead = out.shape[:-1]
        means, logvars = (p.reshape(*lead, k, d) for p in out[..., : 2 * k * d].split(k * d, dim=-1))
        if self.learn_mode_weights:
            log_weights = out[..., 2 * k * d :].log_softmax(-1)
        else:
            log_weights = torch.full((*lead, k), -math.log(k), dtype=out.dtype, device=out.device)
        return means, logvars.clamp(*self.logvar_range), log_weights

    def kl(
        self, mean: torch.Tensor, logvar: torch.Tensor, z: torch.Tensor, condition: Condition = None
    ) -> torch.Tensor:
        """`KL(q(z | x, c) || p(z | c))` per sample, `[*B]`; `z` is used by the GMM estimate only."""
        if self.prior == "normal":
            return 0.5 * (mean.square() + logvar.exp() - 1.0 - logvar).sum(-1)
        means, logvars, log_weights = self.prior_parameters(condition)
        log_q = _log_normal(z, mean, logvar.clamp(*self.logvar_range))
        log_p = torch.logsumexp(_log_normal(z.unsqueeze(-2), means, logvars) + log_weights, dim=-1)
        return log_q - log_p

    def loss_terms(self, x: torch.Tensor, condition: Condition = None) -> TensorDict:
        """Per-sample `reconstruction_loss` (mean squared error) and `kl_loss`, plus `encoder_variance`.

        The same reparameterised `z` feeds the decoder and the GMM KL estimate.
        """
        mean, logvar = self.encode(x, condition)
        z = self.reparameterize(mean, logvar)
        reconstruction = self.decode(z, condition)
        return TensorDict(
            {
                "reconstruction_loss": (reconstruction - x).square().mean(-1),
                "kl_loss": self.kl(mean, logvar, z, condition),
                "encoder_variance": logvar.detach().exp().mean(-1),
            },
            batch_size=x.shape[:-1],
        )

    def _batch_shape(self, condition: Condition) -> torch.Size:
        if condition is None or self.encoder_condition is None:
            return torch.Size()
        key = self.in_keys[0]
        value = condition if isinstance(condition, torch.Tensor) else condition.get(key, None)
        if value is None:
            raise KeyError(f"condition entry {key} is missing: expected keys {self.in_keys}")
        return value.shape[: value.ndim - len(self.encoder_condition.obs_shapes[key])]

    def sample_prior(self, condition: Condition, n: int) -> torch.Tensor:
        """`n` latents per condition from the prior, `[*B, n, latent_dim]` (`[n, latent_dim]` unconditional)."""
        if self.prior == "normal":
            reference = next(self.decoder_mlp.parameters())
            shape = (*self._batch_shape(condition), n, self.latent_dim)
            z = torch.randn(shape, dtype=reference.dtype, device=reference.device)
        else:
            means, logvars, log_weights = self.prior_parameters(condition)
            modes = torch.distributions.Categorical(logits=log_weights).sample((n,)).movedim(0, -1)
            index = modes.unsqueeze(-1).expand(*modes.shape, self.latent_dim)
            z = self.reparameterize(means.gather(-2, index), logvars.gather(-2, index))
        if self.latent_clip is not None:
            z = z.clamp(-self.latent_clip, self.latent_clip)
        return z

    def sample(self, condition: Condition, n: int) -> torch.Tensor:
        """`n` decoded samples per condition, `[*B, n, x_dim]` (`[n, x_dim]` unconditional)."""
        return self.decode(self.sample_prior(condition, n), condition)
