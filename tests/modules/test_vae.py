"""Conditional VAE: KL terms, reparameterisation, priors, sampling and a small learning problem."""

import math

import pytest
import torch
import torch.distributions as D
from tensordict import TensorDict

from manipagents.modules.vae import VAE

OBS = ("observation", "state")
SHAPES = {OBS: (2,)}


def condition(states):
    states = torch.as_tensor(states, dtype=torch.float32)
    return TensorDict({OBS: states}, batch_size=states.shape[:-1])


def small_vae(**kwargs):
    options = {"latent_dim": 3, "encoder_dims": (16,), "decoder_dims": (16,), "prior_dims": (16,)}
    options.update(kwargs)
    return VAE(4, SHAPES, **options)


def test_normal_prior_kl_is_closed_form():
    vae = small_vae()
    mean, logvar = torch.randn(5, 3), torch.randn(5, 3)
    expected = D.kl_divergence(D.Normal(mean, (0.5 * logvar).exp()), D.Normal(0.0, 1.0)).sum(-1)
    torch.testing.assert_close(vae.kl(mean, logvar, torch.randn(5, 3)), expected)


def test_gmm_kl_is_log_posterior_minus_log_mixture_at_z():
    vae = small_vae(prior="gmm", num_modes=4)
    c = condition(torch.randn(6, 2))
    mean, logvar, z = torch.randn(6, 3), torch.randn(6, 3), torch.randn(6, 3)
    means, logvars, log_weights = vae.prior_parameters(c)
    mixture = D.MixtureSameFamily(
        D.Categorical(logits=log_weights), D.Independent(D.Normal(means, (0.5 * logvars).exp()), 1)
    )
    expected = D.Independent(D.Normal(mean, (0.5 * logvar).exp()), 1).log_prob(z) - mixture.log_prob(z)
    torch.testing.assert_close(vae.kl(mean, logvar, z, c), expected)


def test_gmm_prior_uniform_weights_when_not_learned():
    vae = small_vae(prior="gmm", num_modes=5, learn_mode_weights=False)
    _, _, log_weights = vae.prior_parameters(condition(torch.randn(3, 2)))
    torch.testing.assert_close(log_weights, torch.full((3, 5), -math.log(5)))


def test_single_mode_gmm_estimate_averages_to_gaussian_kl():
    vae = small_vae(prior="gmm", num_modes=1)
    c = condition(torch.randn(1, 2).expand(20000, 2))
    mean, logvar = torch.full((20000, 3), 0.3), torch.full((20000, 3), -0.5)
    z = vae.reparameterize(mean, logvar)
    means, logvars, _ = vae.prior_parameters(c)
    exact = D.kl_divergence(
        D.Normal(mean[0], (0.5 * logvar[0]).exp()), D.Normal(means[0, 0], (0.5 * logvars[0, 0]).exp())
    ).sum()
    estimate = vae.kl(mean, logvar, z, c).mean()
    assert abs(estimate - exact) < 0.05


def test_same_latent_feeds_decoder_and_kl():
    vae = small_vae(prior="gmm", num_modes=3)
    x, c = torch.rand(7, 4) * 2 - 1, condition(torch.randn(7, 2))
    torch.manual_seed(3)
    terms = vae.loss_terms(x, c)
    torch.manual_seed(3)
    mean, logvar = vae.encode(x, c)
    z = vae.reparameterize(mean, logvar)
    torch.testing.assert_close(terms["reconstruction_loss"], (vae.decode(z, c) - x).square().mean(-1))
    torch.testing.assert_close(terms["kl_loss"], vae.kl(mean, logvar, z, c))


def test_log_variance_clamped_when_sampling():
    vae = small_vae(logvar_range=(-8.0, 30.0))
    mean, logvar = torch.zeros(100000, 1), torch.full((100000, 1), -40.0)
    assert abs(vae.reparameterize(mean, logvar).std() - math.exp(-4.0)) < 1e-3


def test_prior_latents_clipped_at_sampling_time():
    for prior in ("normal", "gmm"):
        vae = small_vae(prior=prior, latent_clip=0.5)
        z = vae.sample_prior(condition(torch.randn(4, 2)), 1000)
        assert z.shape == (4, 1000, 3)
        assert z.abs().max() <= 0.5 and (z.abs() == 0.5).any()


def test_output_squash():
    for squash, expected in (("tanh", math.tanh(5.0)), (None, 5.0)):
        vae = VAE(1, SHAPES, latent_dim=2, decoder_dims=(), output_squash=squash)
        with torch.no_grad():
            vae.decoder_mlp[0].weight.zero_()
            vae.decoder_mlp[0].bias.fill_(5.0)
        torch.testing.assert_close(
            vae.decode(torch.zeros(3, 2), condition(torch.zeros(3, 2))), torch.full((3, 1), expected)
        )


def test_gmm_prior_samples_follow_mode_weights():
    vae = VAE(1, SHAPES, latent_dim=1, prior="gmm", num_modes=2, prior_dims=())
    with torch.no_grad():  # outputs: means (2), logvars (2), weight logits (2)
        vae.prior_mlp[0].weight.zero_()
        vae.prior_mlp[0].bias.copy_(torch.tensor([-5.0, 5.0, -10.0, -10.0, math.log(0.8), math.log(0.2)]))
    z = vae.sample_prior(condition(torch.zeros(2, 2)), 20000)
    assert abs((z < 0).float().mean() - 0.8) < 0.02
    assert (z - z.round()).abs().max() < 0.1 and set(z.round().unique().tolist()) == {-5.0, 5.0}


def test_sample_shapes_and_condition_forms():
    vae = small_vae(output_squash="tanh")
    assert vae.sample(condition(torch.randn(5, 2)), 10).shape == (5, 10, 4)
    assert vae.sample(torch.randn(5, 2), 10).shape == (5, 10, 4)
    nested = TensorDict({("next", *OBS): torch.randn(5, 2)}, [5])
    assert vae.sample(nested["next"], 3).shape == (5, 3, 4)
    unconditional = VAE(4, latent_dim=3, encoder_dims=(8,), decoder_dims=(8,))
    assert unconditional.sample(None, 6).shape == (6, 4)
    assert unconditional.loss_terms(torch.randn(5, 4))["kl_loss"].shape == (5,)


def test_bad_configuration_and_condition_errors():
    with pytest.raises(ValueError, match="condition_shapes"):
        VAE(4, None, prior="gmm")
    with pytest.raises(ValueError, match="unknown prior"):
        VAE(4, SHAPES, prior="flow")
    vae = VAE(4, {OBS: (2,), ("observation", "other"): (1,)}, latent_dim=2, encoder_dims=(), decoder_dims=())
    with pytest.raises(ValueError, match="exactly one condition key"):
        vae.sample(torch.zeros(3, 2), 2)
    with pytest.raises(ValueError, match="pass a condition"):
        vae.sample(None, 2)
    with pytest.raises(KeyError, match="other"):
        vae.sample(condition(torch.zeros(3, 2)), 2)


def test_gradients_reach_the_right_networks():
    vae = small_vae(prior="gmm")
    terms = vae.loss_terms(torch.randn(8, 4), condition(torch.randn(8, 2)))

    def reached(loss):
        vae.zero_grad()
        loss.backward(retain_graph=True)
        return {
            name.split(".")[0] for name, p in vae.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0
        }

    assert {"encoder_mlp", "decoder_mlp"} <= reached(terms["reconstruction_loss"].mean())
    assert "prior_mlp" not in reached(terms["reconstruction_loss"].mean())
    kl_reach = reached(terms["kl_loss"].mean())
    assert {"encoder_mlp", "prior_mlp"} <= kl_reach and "decoder_mlp" not in kl_reach


@pytest.mark.parametrize("prior", ["normal", "gmm"])
def test_learns_a_bimodal_conditional_distribution(prior):
    """x = +-c (two modes, equally likely): samples must land near both modes and nowhere else."""
    vae = VAE(
        1,
        {OBS: (1,)},
        latent_dim=2,
        encoder_dims=(64, 64),
        decoder_dims=(64, 64),
        prior=prior,
        prior_dims=(64,),
        num_modes=4,
        output_squash="tanh",
    )
    optim = torch.optim.Adam(vae.parameters(), lr=3e-3)
    for _ in range(600):
        c = torch.rand(256, 1) * 0.6 + 0.2
        x = c * (torch.randint(0, 2, (256, 1)) * 2 - 1)
        terms = vae.loss_terms(x, condition(c))
        loss = (terms["reconstruction_loss"] + 0.01 * terms["kl_loss"]).mean()
        optim.zero_grad()
        loss.backward()
        optim.step()
    c = torch.tensor([[0.3], [0.7]])
    samples = vae.sample(condition(c), 400).squeeze(-1)  # [2, 400]
    distance = torch.minimum((samples - c).abs(), (samples + c).abs())
    assert distance.median() < 0.1
    assert 0.2 < (samples > 0).float().mean() < 0.8
