"""Core execution settings: bfloat16 autocast of recurrent cores / trunks, native CPU RNN kernels."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import textwrap

import pytest
import torch
from torch import nn

from manipagents.modules.encoders import ShallowConv
from manipagents.trainers import cores, train
from manipagents.trainers.cores import Bf16UnsupportedError, configure_cores, cpu_bf16_unsupported_reason

from .synthetic import SyntheticSource, tiny_config

BF16_UNSUPPORTED = cpu_bf16_unsupported_reason()
needs_cpu_bf16 = pytest.mark.skipif(
    BF16_UNSUPPORTED is not None,
    reason=f"bf16 unsupported on this CPU ({torch.backends.cpu.get_cpu_capability()}): {BF16_UNSUPPORTED}",
)
NO_BF16 = "it has no bfloat16 matrix instructions (AVX512-BF16 or AMX)"


def _pair(seed: int = 0):
    torch.manual_seed(seed)
    a = nn.LSTM(5, 16, 2, batch_first=True)
    b = nn.LSTM(5, 16, 2, batch_first=True)
    b.load_state_dict(a.state_dict())
    return a, b


@needs_cpu_bf16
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


@needs_cpu_bf16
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


def test_bf16_is_refused_with_the_capability_and_the_alternative_where_the_cpu_lacks_it(monkeypatch):
    monkeypatch.setattr(cores, "cpu_bf16_unsupported_reason", lambda: NO_BF16)
    lstm = nn.LSTM(3, 4)
    with pytest.raises(Bf16UnsupportedError) as caught:
        configure_cores([lstm], bf16=True)
    message = str(caught.value)
    assert f"get_cpu_capability() = '{torch.backends.cpu.get_cpu_capability()}'" in message
    assert NO_BF16 in message and "train.precision=fp32" in message
    assert not lstm._forward_pre_hooks and not getattr(lstm, "_core_context_set", False), "nothing is configured"
    assert configure_cores([lstm]) == 1, "float32 cores are still configured"
    on_meta = nn.LSTM(3, 4, device="meta")
    assert configure_cores([on_meta], bf16=True) == 1, "only modules on the CPU need the CPU's bfloat16"


def test_training_with_bf16_stops_before_its_first_step_where_the_cpu_lacks_it(monkeypatch, tmp_path):
    monkeypatch.setattr(cores, "cpu_bf16_unsupported_reason", lambda: NO_BF16)
    cfg = tiny_config("bc_rnn/low_dim/ph", tmp_path, "train.precision=bf16")
    with pytest.raises(Bf16UnsupportedError, match="train.precision=fp32"):
        train(cfg, source=SyntheticSource(num_episodes=4, length=12))
    assert not list(tmp_path.rglob("*.pt")), "no checkpoint: no training step ran"


def test_an_x86_cpu_without_bf16_instructions_is_unsupported_without_running_the_probe(monkeypatch):
    monkeypatch.setattr(platform, "machine", lambda: "x86_64")
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    monkeypatch.setattr(cores, "_bf16_lstm_failure", lambda: pytest.fail("the probe ran"))
    assert cpu_bf16_unsupported_reason.__wrapped__() == NO_BF16
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: True)
    monkeypatch.setattr(cores, "_bf16_lstm_failure", lambda: "probe result")
    assert cpu_bf16_unsupported_reason.__wrapped__() == "probe result", "with AMX the probe decides"


@needs_cpu_bf16
def test_bf16_probe_passes_under_no_grad_and_leaves_the_random_state_alone():
    state = torch.get_rng_state()
    with torch.no_grad():
        assert cores._bf16_lstm_failure() is None
    assert torch.equal(torch.get_rng_state(), state), "a bf16 run is seeded like a float32 one"


@pytest.mark.slow
@pytest.mark.skipif(platform.machine().lower() not in ("x86_64", "amd64"), reason="oneDNN's ISA limit is x86-only")
def test_a_cpu_limited_to_avx2_reports_bf16_unsupported_and_fails_clearly_without_a_kernel_crash():
    script = textwrap.dedent(
        """
        import doctest
        import torch
        from torch import nn
        from manipagents.trainers import cores

        print("reason:", cores.cpu_bf16_unsupported_reason())
        try:
            cores.configure_cores([nn.LSTM(3, 4)], bf16=True)
        except cores.Bf16UnsupportedError as error:
            print("error:", error)
        print("doctest failures:", doctest.testmod(cores).failed)
        """
    )
    # oneDNN then has no bfloat16 LSTM, and PyTorch reports the capability of an AVX2-only CPU
    env = {**os.environ, "ONEDNN_MAX_CPU_ISA": "AVX2", "ATEN_CPU_CAPABILITY": "avx2"}
    done = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    lines = dict(line.split(": ", 1) for line in done.stdout.splitlines())
    assert lines["reason"] != "None"
    assert "get_cpu_capability() = 'AVX2'" in lines["error"] and "train.precision=fp32" in lines["error"]
    assert lines["doctest failures"] == "0"
