"""How the compute-heavy cores run: bfloat16 autocast and the CPU recurrent kernels.

Nearly all the time of a BC-RNN step goes into the LSTM, and most of an image model's
into the convolutional trunks. :func:`configure_cores` changes how these modules
compute, without touching their parameters or state-dict keys:

* ``bf16=True`` (``train.precision=bf16``): the recurrent cores (``nn.LSTM`` /
  ``nn.GRU``) and the image trunks run under ``torch.autocast(dtype=torch.bfloat16)``
  — bfloat16 matrix units (AMX / AVX512-BF16 CPUs, recent GPUs) — and their outputs
  are cast back to float32. Heads, distributions, losses, parameters and optimiser
  states stay float32: a GMM log-likelihood with scales down to 1e-4 needs float32
  means and scales.
* ``native_cpu_rnn=True``: in float32 on CPU, the recurrent cores use PyTorch's native
  LSTM/GRU kernels instead of oneDNN's, which measured about 9% faster for robomimic's
  2x400 LSTM on windows of 10 (``benchmarks/train_throughput.py``). Both are float32;
  results agree to float rounding. The LSTM of a
  :class:`~manipagents.modules.RecurrentCore` is a :class:`~manipagents.modules.LSTM`,
  whose training passes on CPU bypass both with a layer kernel of its own (about 7%
  faster again); its gradient-free passes (rollouts, validation) are the ones this
  switch applies to.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from typing import Any

import torch
from torch import nn
from torch.utils._pytree import tree_map

__all__ = ["configure_cores"]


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
    """Set how the recurrent cores and image trunks inside ``modules`` compute.

    Returns the number of submodules configured (each at most once; a module that was
    configured before is left as it is).

    >>> lstm = nn.LSTM(3, 8, batch_first=True)
    >>> configure_cores([nn.Sequential(lstm)], bf16=True)
    1
    >>> lstm(torch.zeros(2, 4, 3))[0].dtype
    torch.float32
    """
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
