import math

import pytest
import torch
from torch import distributions as D
from torch.nn import functional as F

from manipagents.modules import GMM, GMMHead


def _hand_log_prob(loc, scale, logits, action):
    """log sum_k pi_k prod_d N(a_d; mu_kd, sigma_kd), written out with the math module."""
    out = []
    for i in range(loc.shape[0]):
        lse_logits = math.log(sum(math.exp(v) for v in logits[i].tolist()))
        terms = []
        for k in range(loc.shape[1]):
            log_w = logits[i, k].item() - lse_logits
            comp = 0.0
            for d in range(loc.shape[2]):
                mu, sigma, a = loc[i, k, d].item(), scale[i, k, d].item(), action[i, d].item()
                comp += -0.5 * ((a - mu) / sigma) ** 2 - math.log(sigma) - 0.5 * math.log(2 * math.pi)
            terms.append(log_w + comp)
        m = max(terms)
        out.append(m + math.log(sum(math.exp(t - m) for t in terms)))
    return torch.tensor(out, dtype=torch.float64)


def test_log_prob_matches_hand_written_logsumexp():
    g = torch.Generator().manual_seed(1)
    loc = torch.rand(6, 5, 7, generator=g, dtype=torch.float64) * 2 - 1
    scale = torch.rand(6, 5, 7, generator=g, dtype=torch.float64) * 0.5 + 0.05
    logits = torch.randn(6, 5, generator=g, dtype=torch.float64) * 2
    action = torch.rand(6, 7, generator=g, dtype=torch.float64) * 2 - 1
    ours = GMM(loc, scale, logits).log_prob(action)
    torch.testing.assert_close(ours, _hand_log_prob(loc, scale, logits, action), atol=1e-6, rtol=0)


def test_head_and_log_prob_match_robomimic_formula():
    """robomimic 0.3.0 GMMActorNetwork.forward_train: means = tanh(mean), scales =
    softplus(scale) + min_std, MixtureSameFamily(Categorical(logits), Independent(Normal, 1))."""
    min_std = 1e-4
    head = GMMHead(12, 7, (32,), num_modes=5, min_std=min_std).double()
    features = torch.randn(9, 12, dtype=torch.float64)
    action = torch.rand(9, 7, dtype=torch.float64) * 2 - 1
    raw = head.mlp(features)
    raw_mean, raw_scale, logits = raw.split((35, 35, 5), dim=-1)
    means = torch.tanh(raw_mean.reshape(9, 5, 7))
    scales = F.softplus(raw_scale.reshape(9, 5, 7)) + min_std
    reference = D.MixtureSameFamily(
        D.Categorical(logits=logits), D.Independent(D.Normal(means, scales), 1)
    ).log_prob(action)
    loc, scale, ours_logits = head(features)
    torch.testing.assert_close(GMM(loc, scale, ours_logits).log_prob(action), reference, atol=1e-6, rtol=0)


def test_log_prob_over_batch_and_time_dims():
    loc = torch.rand(3, 4, 5, 2) * 2 - 1
    scale = torch.rand(3, 4, 5, 2) + 0.1
    logits = torch.randn(3, 4, 5)
    action = torch.rand(3, 4, 2)
    ours = GMM(loc, scale, logits).log_prob(action)
    reference = D.MixtureSameFamily(D.Categorical(logits=logits), D.Independent(D.Normal(loc, scale), 1))
    assert ours.shape == (3, 4)
    torch.testing.assert_close(ours, reference.log_prob(action), atol=1e-5, rtol=0)


def test_deterministic_sample_is_mean_of_most_likely_mode():
    loc = torch.tensor([[[-0.5, 0.1], [0.3, 0.7], [0.9, -0.9]], [[-0.5, 0.1], [0.3, 0.7], [0.9, -0.9]]])
    logits = torch.tensor([[0.0, 2.0, 1.0], [3.0, 2.0, 1.0]])
    dist = GMM(loc, torch.full_like(loc, 0.2), logits)
    torch.testing.assert_close(dist.deterministic_sample, torch.tensor([[0.3, 0.7], [-0.5, 0.1]]))


def test_samples_pick_modes_with_mixture_weights():
    loc = torch.tensor([[-0.5], [0.5]])
    dist = GMM(loc, torch.full_like(loc, 1e-4), torch.log(torch.tensor([0.3, 0.7])))
    samples = dist.sample((20000,)).squeeze(-1)
    near_mode = torch.minimum((samples - 0.5).abs(), (samples + 0.5).abs())
    assert near_mode.max() < 1e-2
    assert abs((samples > 0).float().mean().item() - 0.7) < 0.02


def test_shape_mismatch_is_reported():
    with pytest.raises(ValueError, match="logits"):
        GMM(torch.zeros(4, 5, 2), torch.ones(4, 5, 2), torch.zeros(4, 3))
