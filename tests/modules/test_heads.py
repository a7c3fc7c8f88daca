import pytest
import torch

from manipagents.modules import LOW_NOISE_STD, DeterministicHead, GaussianHead, GMMHead, set_low_noise_eval


def test_gmm_head_parametrisation():
    head = GMMHead(8, 3, (16,), num_modes=4, min_std=0.05)
    loc, scale, logits = head(torch.randn(10, 8) * 10)
    assert loc.shape == scale.shape == (10, 4, 3) and logits.shape == (10, 4)
    assert loc.abs().max() < 1 and scale.min() >= 0.05


def test_low_noise_only_in_eval_and_only_when_enabled():
    features = torch.randn(5, 8)
    head = GMMHead(8, 3, num_modes=2, min_std=1e-4)
    trained_scale = head(features)[1]
    assert not torch.allclose(trained_scale, torch.full_like(trained_scale, LOW_NOISE_STD))
    head.eval()
    torch.testing.assert_close(head(features)[1], torch.full_like(trained_scale, LOW_NOISE_STD))
    with set_low_noise_eval(head, False):
        torch.testing.assert_close(head(features)[1], trained_scale)
    assert head.low_noise_eval
    no_low_noise = GaussianHead(8, 3, low_noise_eval=False).eval()
    assert no_low_noise(features)[1].min() > 1e-3


def test_set_low_noise_eval_restores_after_an_error():
    head = GaussianHead(4, 2)
    with pytest.raises(RuntimeError):
        with set_low_noise_eval(head, False):
            assert not head.low_noise_eval
            raise RuntimeError
    assert head.low_noise_eval


def test_deterministic_and_gaussian_heads_are_tanh_squashed():
    features = torch.randn(6, 4) * 50
    det = DeterministicHead(4, 2)
    torch.testing.assert_close(det(features), torch.tanh(det.mlp(features)))
    gauss = GaussianHead(4, 2, min_std=0.01)
    loc, scale = gauss(features)
    torch.testing.assert_close(loc, torch.tanh(gauss.mlp(features)[:, :2]))
    assert scale.min() >= 0.01


def test_every_gmm_head_parameter_gets_a_gradient():
    from manipagents.modules import GMM

    head = GMMHead(6, 2, (8,), num_modes=3)
    loc, scale, logits = head(torch.randn(32, 6))
    (-GMM(loc, scale, logits).log_prob(torch.rand(32, 2) - 0.5).mean()).backward()
    for name, p in head.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


@pytest.mark.parametrize("shape", [(6, 5), (4, 3, 5)])
def test_mlp_relu_gradients_match_the_out_of_place_reference(shape):
    from manipagents.modules.heads import make_mlp

    mlp = make_mlp(5, 2, (8, 8))
    reference = torch.nn.Sequential(*[torch.nn.ReLU() if isinstance(m, torch.nn.ReLU) else m for m in mlp])
    x = torch.randn(*shape)
    mlp(x).square().sum().backward()
    grads = [p.grad.clone() for p in mlp.parameters()]
    mlp.zero_grad()
    reference(x).square().sum().backward()
    for grad, p in zip(grads, reference.parameters()):
        torch.testing.assert_close(grad, p.grad)


def test_relu_in_place_only_where_autograd_does_not_rebase_a_view():
    from manipagents.modules.heads import ReLU

    relu, linear = ReLU(), torch.nn.Linear(5, 8)
    with torch.no_grad():  # no graph: overwrites the linear output
        out = linear(torch.randn(4, 3, 5))
        assert relu(out).data_ptr() == out.data_ptr() and out.min() >= 0
    flat = linear(torch.randn(6, 5))  # a graph tensor of its own: in place, ReLU backward
    assert relu(flat).data_ptr() == flat.data_ptr() and type(flat.grad_fn).__name__ == "ReluBackward0"
    view = linear(torch.randn(4, 3, 5))  # a view of the flattened product: out of place
    activated = relu(view)
    assert activated.data_ptr() != view.data_ptr() and type(activated.grad_fn).__name__ == "ReluBackward0"
