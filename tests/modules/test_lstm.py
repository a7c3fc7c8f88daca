"""The LSTM layer kernel against PyTorch's own LSTM: outputs, states and every gradient."""

import pytest
import torch

from manipagents.modules.lstm import LSTM


def pair(input_size=3, hidden=5, layers=2, batch_first=True):
    ours = LSTM(input_size, hidden, layers, batch_first=batch_first).double()
    reference = torch.nn.LSTM(input_size, hidden, layers, batch_first=batch_first).double()
    reference.load_state_dict(ours.state_dict())
    return ours, reference


def run(module, x, state):
    out, (h, c) = module(x, state)
    # a loss reading every output, so every incoming gradient is non-trivial
    return (out.sin().sum() + (h * 1.5).cos().sum() + c.square().sum()), (out, h, c)


@pytest.mark.parametrize("steps", [1, 7])
@pytest.mark.parametrize("batch_first", [True, False])
def test_outputs_states_and_gradients_match_torch(steps, batch_first):
    torch.manual_seed(0)
    ours, reference = pair(batch_first=batch_first)
    shape = (4, steps, 3) if batch_first else (steps, 4, 3)
    x = torch.randn(*shape, dtype=torch.double, requires_grad=True)
    h0 = torch.randn(2, 4, 5, dtype=torch.double, requires_grad=True)
    c0 = torch.randn(2, 4, 5, dtype=torch.double, requires_grad=True)
    results = []
    for module in (ours, reference):
        loss, outputs = run(module, x, (h0, c0))
        inputs = [x, h0, c0, *module.parameters()]
        results.append((outputs, torch.autograd.grad(loss, inputs)))
    (ours_out, ours_grads), (ref_out, ref_grads) = results
    for a, b in zip(ours_out, ref_out):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    for a, b in zip(ours_grads, ref_grads):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
    assert all(g.abs().sum() > 0 for g in ours_grads)


@pytest.mark.parametrize("reads", ["output", "final_states"])
def test_gradients_match_torch_when_the_loss_reads_only_some_outputs(reads):
    torch.manual_seed(1)
    ours, reference = pair()
    x = torch.randn(4, 6, 3, dtype=torch.double)
    h0 = torch.randn(2, 4, 5, dtype=torch.double, requires_grad=True)
    c0 = torch.randn(2, 4, 5, dtype=torch.double, requires_grad=True)
    grads = []
    for module in (ours, reference):
        out, (h, c) = module(x, (h0, c0))
        loss = out.sin().sum() if reads == "output" else (h.cos().sum() + c.square().sum())
        grads.append(torch.autograd.grad(loss, [h0, c0, *module.parameters()]))
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


def test_uses_the_layer_kernel_only_for_cpu_training_passes():
    ours, _ = pair()
    x = torch.randn(2, 3, 3, dtype=torch.double)
    assert ours._uses_layer_kernel(x)
    with torch.no_grad():
        assert not ours._uses_layer_kernel(x)
    assert not ours._uses_layer_kernel(x.float())  # parameters are float64
    dropout = LSTM(3, 5, 2, batch_first=True, dropout=0.5).double()
    assert not dropout._uses_layer_kernel(x)
    assert dropout.eval()._uses_layer_kernel(x)


def test_float32_trains_like_torch():
    """A few Adam steps on a regression target: the two kernels stay together in float32."""
    torch.manual_seed(0)
    ours = LSTM(3, 16, 2, batch_first=True)
    reference = torch.nn.LSTM(3, 16, 2, batch_first=True)
    reference.load_state_dict(ours.state_dict())
    x = torch.randn(8, 10, 3)
    with torch.no_grad():  # a target the student can reach: another LSTM's outputs
        y = torch.nn.LSTM(3, 16, 2, batch_first=True)(x)[0]
    losses = []
    for module in (ours, reference):
        optimizer = torch.optim.Adam(module.parameters(), lr=1e-2)
        trace = []
        for _ in range(40):
            loss = (module(x)[0] - y).square().mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            trace.append(loss.item())
        losses.append(trace)
    assert losses[0][-1] < 0.5 * losses[0][0]
    torch.testing.assert_close(torch.tensor(losses[0]), torch.tensor(losses[1]), rtol=1e-4, atol=1e-5)


def test_wrong_state_shape_raises_like_torch():
    ours, _ = pair()
    x = torch.randn(4, 3, 3, dtype=torch.double)
    wrong = torch.zeros(2, 5, 5, dtype=torch.double)  # batch 5, input batch 4
    with pytest.raises(RuntimeError, match="Expected hidden"):
        ours(x, (wrong, wrong))
