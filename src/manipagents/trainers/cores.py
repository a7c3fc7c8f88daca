"""How the compute-heavy cores run: bfloat16 autocast and the CPU recurrent kernels.

Nearly all the time of a BC-RNN step goes into the LSTM, and most of an image model's
into the convolutional trunks. [`configure_cores`][manipagents.trainers.cores.configure_cores]
changes how these modules compute, without touching their parameters or state-dict keys:

* `bf16=True` (`train.precision=bf16`): the recurrent cores (`nn.LSTM` / `nn.GRU`) and
  the image trunks run under `torch.autocast(dtype=torch.bfloat16)` — bfloat16 matrix
  units (AMX / AVX512-BF16 CPUs, recent GPUs) — and their outputs are cast back to
  float32. Heads, distributions, losses, parameters and optimiser states stay float32:
  a GMM log-likelihood with scales down to 1e-4 needs float32 means and scales.
  On a CPU without bfloat16 matrix support, `configure_cores` refuses with a
  [`Bf16UnsupportedError`][manipagents.trainers.cores.Bf16UnsupportedError] before
  any training step: there oneDNN has no bfloat16 LSTM (its kernel creation fails),
  and PyTorch's native kernels under autocast ran a 2x400 LSTM step much slower
  than in float32 (12-13x, with and without AVX512), so no bfloat16 path is worth taking.
  [`cpu_bf16_unsupported_reason`][manipagents.trainers.cores.cpu_bf16_unsupported_reason]
  decides once per process.
* `native_cpu_rnn=True`: in float32 on CPU, the recurrent cores use PyTorch's native
  LSTM/GRU kernels instead of oneDNN's, which measured about 9% faster for robomimic's
  2x400 LSTM on windows of 10 (`benchmarks/train_throughput.py`). Both are float32;
  results agree to float rounding. The LSTM of a
  [`RecurrentCore`][manipagents.modules.RecurrentCore] is a
  [`LSTM`][manipagents.modules.LSTM], whose training passes on CPU bypass both with a
  layer kernel of its own (about 7% faster again); its gradient-free passes (rollouts,
  validation) are the ones this switch applies to.
"""

from __future__ import annotations

import functools
import platform
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from typing import Any

import torch
from torch import nn
from torch.utils._pytree import tree_map

from .config import ConfigError

__all__ = [
    "Bf16UnsupportedError",
    "check_precision",
    "configure_cores",
    "cpu_bf16_unsupported_reason",
    "require_cpu_bf16",
]

_PROBE_TOLERANCE = 0.05  # LSTM outputs lie in (-1, 1); bfloat16 keeps 8 significant bits


class Bf16UnsupportedError(ConfigError):
    """`train.precision=bf16` was asked for on a CPU that cannot run the cores in bfloat16.

    >>> issubclass(Bf16UnsupportedError, ValueError)
    True
    """


def _bf16_lstm_failure() -> str | None:
    """Run a tiny LSTM forward and backward under CPU bfloat16 autocast, as the cores do.

    Returns what went wrong (the kernel's error, or outputs further than
    `_PROBE_TOLERANCE` from float32), or None. The global random state is left as it was.
    """
    with torch.random.fork_rng(devices=[]), torch.enable_grad():
        torch.manual_seed(0)
        lstm = nn.LSTM(4, 8, batch_first=True)
        x = torch.randn(2, 3, 4)
        expected = lstm(x)[0].detach()
        try:
            with torch.autocast(device_type="cpu", dtype=torch.bfloat16):
                out = lstm(x)[0]
            out.float().square().sum().backward()
        except RuntimeError as error:
            return f"a bfloat16 LSTM under torch.autocast fails ({str(error).split('. ')[0]})"
    deviation = (out.detach().float() - expected).abs().max().item()
    if not deviation <= _PROBE_TOLERANCE:  # also catches NaN
        return f"a bfloat16 LSTM under torch.autocast is off by {deviation:.3g} from float32"
    return None


@functools.cache
def cpu_bf16_unsupported_reason() -> str | None:
    """Why this CPU cannot run the cores in bfloat16, or None when it can.

    An x86 CPU needs bfloat16 matrix instructions (AVX512-BF16 or AMX), and on any CPU
    a tiny LSTM must run forward and backward under bfloat16 autocast with values close
    to float32. Decided on the first call and cached for the process.

    >>> reason = cpu_bf16_unsupported_reason()
    >>> reason is None or isinstance(reason, str)
    True
    """
    x86 = platform.machine().lower() in ("x86_64", "amd64", "i386", "i686")
    if x86 and not (torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported()):
        return "it has no bfloat16 matrix instructions (AVX512-BF16 or AMX)"
    return _bf16_lstm_failure()


def check_precision(precision: str, device: torch.device) -> None:
    """Refuse `train.precision=bf16` up front (before any data loads) where `device` is a
    CPU without bfloat16 matrix support; see `require_cpu_bf16`."""
    if precision == "bf16" and torch.device(device).type == "cpu":
        require_cpu_bf16()


def require_cpu_bf16() -> None:
    """Raise `Bf16UnsupportedError` unless this CPU can run the cores in bfloat16.

    The error names the CPU capability (`torch.backends.cpu.get_cpu_capability()`) and
    the alternative, `train.precision=fp32`.
    """
    reason = cpu_bf16_unsupported_reason()
    if reason is not None:
        raise Bf16UnsupportedError(
            f"train.precision=bf16 needs a CPU with bfloat16 matrix support, and this one "
            f"(torch.backends.cpu.get_cpu_capability() = {torch.backends.cpu.get_cpu_capability()!r}) "
            f"lacks it: {reason}. Use train.precision=fp32 (the default) on this machine."
        )


def _trunk_types() -> tuple[type[nn.Module], ...]:
    from manipagents.modules.encoders import ResNet18Conv, ShallowConv

    return (ResNet18Conv, ShallowConv)


def _device_type(args: tuple[Any, ...]) -> str:
    return next((a.device.type for a in args if isinstance(a, torch.Tensor)), "cpu")


def _enter_bf16(module: nn.Module, args: tuple[Any, ...]) -> None:
    module._core_context = torch.autocast(device_type=_device_type(args), dtype=torch.bfloat16)
    module._core_context.__enter__()


@contextmanager
def _onednn(enabled: bool) -> Iterator[None]:
    """Switch oneDNN kernels on or off, leaving its other settings alone."""
    previous = torch.backends.mkldnn.enabled
    torch.backends.mkldnn.enabled = enabled
    try:
        yield
    finally:
        torch.backends.mkldnn.enabled = previous


def _enter_native_rnn(module: nn.Module, args: tuple[Any, ...]) -> None:
    module._core_context = _onednn(_device_type(args) != "cpu")
    module._core_context.__enter__()


def _exit(module: nn.Module, args: tuple[Any, ...], output: Any) -> Any:
    module._core_context.__exit__(None, None, None)
    return tree_map(lambda t: t.float() if isinstance(t, torch.Tensor) and t.dtype == torch.bfloat16 else t, output)


def configure_cores(modules: Iterable[nn.Module], *, bf16: bool = False, native_cpu_rnn: bool = True) -> int:
    """Set how the recurrent cores and image trunks inside `modules` compute.

    Returns the number of submodules configured (each at most once; a module that was
    configured before is left as it is).

    Raises:
        Bf16UnsupportedError: `bf16=True` with a module on the CPU, on a CPU without
            bfloat16 matrix support (see `cpu_bf16_unsupported_reason`). Nothing is
            configured then.

    Examples:
        >>> lstm = nn.LSTM(3, 8, batch_first=True)
        >>> configure_cores([nn.Sequential(lstm)])  # native float32 CPU kernels
        1
        >>> lstm(torch.zeros(2, 4, 3))[0].dtype
        torch.float32
    """
    modules = list(modules)
    if bf16:
        devices = {t.device.type for root in modules for t in (*root.parameters(), *root.buffers())}
        if not devices or "cpu" in devices:
            require_cpu_bf16()
    rnn_types, trunk_types = (nn.RNNBase,), _trunk_types()
    count = 0
    for root in modules:
        for module in root.modules():
            if getattr(module, "_core_context_set", False):
                continue
            if isinstance(module, trunk_types + rnn_types) and bf16:
                enter = _enter_bf16
            elif isinstance(module, rnn_types) and native_cpu_rnn:
                enter = _enter_native_rnn
            else:
                continue
            module.register_forward_pre_hook(enter)
            module.register_forward_hook(_exit, always_call=True)
            module._core_context_set = True
            count += 1
    return count
