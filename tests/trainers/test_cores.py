"""Core execution settings: bfloat16 autocast of recurrent cores / trunks, native CPU RNN kernels."""

from __future__ import annotations

import torch
from torch import nn

from manipagents.modules.encoders import ShallowConv
from manipagents.trainers import train
from manipagents.trainers.cores import configure_cores

from .synthetic import SyntheticSource, tiny_config


def _pair(seed: int = 0):
    torch.manual_seed(seed)
    a = nn.LSTM(5, 16, 2, batch_first=True)
    b = nn.LSTM(5, 16, 2, batch_first=True)
    b.load_state_dict(a.state_dict())
    return a, b


def test_bf16_cores_return_float32_close_to_float32_and_train():
    reference, fast = _pair()
    conv = ShallowConv()
    assert configure_cores([nn.ModuleList([fast, conv])], bf16=True) == 2
    assert configure_cores([fast], bf16=True) == 0, "configured modules are left as they are"
    x = torch.randn(4, 6, 5)
    out, (h, c) = fast(x)
    expected, _ = reference(x)
    assert out.dtype == h.dtype == c.dtype == torch.float32
    assert not torch.equal(out, expected), "the core really ran in bfloat16"
    assert (out - expected).abs().max() < 3e-2
    out.square().sum().backward()
    assert all(p.grad is not None and p.grad.dtype == torch.float32 for p in fast.parameters())
    assert set(fast.state_dict()) == set(reference.state_dict())
    assert conv(torch.rand(2, 3, 40, 40)).dtype == torch.float32
    assert not torch.is_autocast_cpu_enabled(), "autocast is switched off again after the core"


def test_native_cpu_rnn_kernels_match_onednn():
    reference, native = _pair()
    assert configure_cores([native]) == 1
    x = torch.randn(3, 10, 5, requires_grad=True)
    assert torch.allclose(native(x)[0], reference(x)[0], atol=1e-6)
    assert torch.backends.mkldnn.enabled, "the global oneDNN switch is restored after the core"


def test_bf16_training_reaches_the_float32_loss(tmp_path):
    source = SyntheticSource()
    results = {}
    for precision in ("fp32", "bf16"):
        cfg = tiny_config(
            "bc_rnn/low_dim/ph", tmp_path, f"train.precision={precision}", "train.num_epochs=6", "train.steps_per_epoch=20",
            "algo.lr=3e-3", "algo.rnn.hidden_size=32", f"name={precision}",
        )
        results[precision] = train(cfg, source=source).history
    first, fp32, bf16 = results["fp32"][0]["train/loss"], results["fp32"][-1]["train/loss"], results["bf16"][-1]["train/loss"]
    assert fp32 < first - 2.0, "the problem is learned at all"
    assert abs(bf16 - fp32) < 0.1 * abs(first - fp32)
