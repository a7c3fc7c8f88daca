import math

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
    torch.testing.assert_close(loc, torch.tanh(gauss.mlp(features)[:, :2].clamp(-9.0, 9.0)))
    assert scale.min() >= 0.01


RAW = [-30.0, -4.0, -1.0, 0.0, 0.5, 2.0, 60.0]


def _softplus(x: float) -> float:
    return max(x, 0.0) + math.log1p(math.exp(-abs(x)))


def _head_with_raw_outputs(raw_loc, raw_scale, **kwargs):
    """A `GaussianHead` without hidden layers whose raw outputs are the given constants."""
    head = GaussianHead(3, len(raw_loc), **kwargs).double()
    with torch.no_grad():
        head.mlp[-1].weight.zero_()
        head.mlp[-1].bias.copy_(torch.tensor([*raw_loc, *raw_scale], dtype=torch.float64))
    return head


@pytest.mark.parametrize(
    ("std_activation", "init_std", "min_std", "max_std", "expected"),
    [
        # robomimic BC_Gaussian: softplus(raw) * init_std / softplus(0), clamped to [min_std, 7.5]
        ("softplus", 0.1, 0.01, 7.5, lambda x: _softplus(x) * 0.1 / math.log(2.0)),
        ("softplus", 0.3, 0.007, 2.0, lambda x: _softplus(x) * 0.3 / math.log(2.0)),
        ("exp", 0.3, 0.007, 7.5, math.exp),  # robomimic's CQL actor: the MLP predicts log sigma
        (None, 0.3, 0.05, 1.5, lambda x: x),
    ],
)
def test_gaussian_head_scale_is_robomimics_for_known_raw_outputs(std_activation, init_std, min_std, max_std, expected):
    head = _head_with_raw_outputs(
        [0.0] * len(RAW), RAW, std_activation=std_activation, init_std=init_std, min_std=min_std, max_std=max_std
    )
    loc, scale = head(torch.zeros(1, 3, dtype=torch.float64))
    clamped = [min(max(expected(x), min_std), max_std) for x in RAW]
    torch.testing.assert_close(scale[0], torch.tensor(clamped, dtype=torch.float64))
    # the clamp, not an offset, sets the floor: where a limit binds no gradient reaches the raw output
    scale.sum().backward()
    inside = torch.tensor([min_std < expected(x) < max_std for x in RAW])
    grad = head.mlp[-1].bias.grad[len(RAW):]
    assert (grad[~inside] == 0).all() and (grad[inside] != 0).all() and (~inside).any()


def test_gaussian_head_scale_is_init_std_at_zero_raw_output_and_the_mean_is_clamped_before_tanh():
    head = _head_with_raw_outputs([20.0, -0.5, -20.0], [0.0, 0.0, 0.0], init_std=0.25)
    loc, scale = head(torch.zeros(2, 3, dtype=torch.float64))
    torch.testing.assert_close(scale, torch.full((2, 3), 0.25, dtype=torch.float64))
    torch.testing.assert_close(loc[0], torch.tensor([math.tanh(9.0), math.tanh(-0.5), math.tanh(-9.0)], dtype=torch.float64))
    loc.sum().backward()
    assert (head.mlp[-1].bias.grad[:3] != 0).tolist() == [False, True, False]


def test_gaussian_head_fixed_std_predicts_the_mean_only():
    head = GaussianHead(4, 2, (8,), fixed_std=True, init_std=0.3)
    assert head.mlp[-1].out_features == 2
    features = torch.randn(5, 4)
    loc, scale = head(features)
    torch.testing.assert_close(loc, torch.tanh(head.mlp(features).clamp(-9.0, 9.0)))
    torch.testing.assert_close(scale, torch.full((5, 2), 0.3))
    floored = GaussianHead(4, 2, fixed_std=True, init_std=0.001, min_std=0.01)
    torch.testing.assert_close(floored(features)[1], torch.full((5, 2), 0.01))
    torch.testing.assert_close(head.eval()(features)[1], torch.full((5, 2), LOW_NOISE_STD))


def test_gaussian_head_init_last_fc_weight_bounds_the_output_layer_only():
    torch.manual_seed(0)
    default, small = GaussianHead(4, 3, (16,)), GaussianHead(4, 3, (16,), init_last_fc_weight=1e-3)
    assert small.mlp[-1].weight.abs().max() <= 1e-3 and small.mlp[-1].bias.abs().max() <= 1e-3
    assert default.mlp[-1].weight.abs().max() > 1e-2  # PyTorch's default bound is 1/sqrt(16)
    assert small.mlp[0].weight.abs().max() > 1e-2  # the hidden layer keeps the default initialisation


def test_gaussian_head_rejects_bad_options_by_name():
    with pytest.raises(ValueError, match="std_activation"):
        GaussianHead(4, 2, std_activation="relu")
    with pytest.raises(ValueError, match="min_std < max_std"):
        GaussianHead(4, 2, min_std=8.0)
    with pytest.raises(ValueError, match="init_std"):
        GaussianHead(4, 2, init_std=0.0)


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


def test_mlp_compiles_to_one_graph_on_a_graph_tensor_input():
    """Under `torch.compile` the ReLU does not read `x.grad_fn` (Dynamo cannot trace it: on a
    tensor with a graph of its own as input, the MLP would not compile at all)."""
    import torch._dynamo as dynamo

    from manipagents.modules.heads import make_mlp

    mlp = make_mlp(5, 2, (8, 8))
    x = torch.nn.Linear(3, 5)(torch.randn(4, 3))
    explanation = dynamo.explain(mlp)(x)
    assert (explanation.graph_count, explanation.graph_break_count) == (1, 0)
    torch.testing.assert_close(torch.compile(mlp, backend="eager")(x), mlp(x))
