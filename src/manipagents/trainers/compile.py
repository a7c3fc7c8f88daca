"""Compiled training steps (`train.compile`): the loss and its backward, and the optimiser
steps, through `torch.compile`.

The offline trainer's step is three calls: the loss forward (which returns the summed
`loss_*` terms), `total.backward()`, and the parameter update (gradient clipping, every
optimiser's step, the soft target updates). With `train.compile=true` the forward and
the update each run as a compiled function, as TorchRL's sota-implementations compile
their `update` (`torch.compile(update, mode=compile_mode)`): the forward's graph is
differentiated ahead of time, so the backward runs compiled too. `backward()` itself
stays outside, where Dynamo would break the graph anyway.

`train.compile_mode` is `torch.compile`'s `mode`: `"default"`, or `"reduce-overhead"`
to replay the step as CUDA graphs on a GPU (no kernel-launch cost per operator; on a
CPU there is nothing to capture and it compiles as `"default"`), `"max-autotune"` and
`"max-autotune-no-cudagraphs"`. Compilation happens on the first step and takes seconds
to minutes; [`CompiledStep.compile_seconds`][manipagents.trainers.compile.CompiledStep]
holds how long that first step took.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import torch

__all__ = ["COMPILE_MODES", "CompiledStep"]

COMPILE_MODES = ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")


class CompiledStep:
    """The forward and the update of a training step, each through `torch.compile`.

    Args:
        forward: `forward(batch) -> (out, total)`: the loss's output and the sum of the
            terms to back-propagate.
        update: `update() -> None`: clip, step every optimiser, update the targets.
        mode: a `torch.compile` mode of `COMPILE_MODES`.

    Outputs of a CUDA-graph replay are overwritten by the next replay, so the forward's
    outputs are cloned under `"reduce-overhead"` (scalars: a negligible copy).

    Compilation is lazy: nothing compiles before the first `forward` call.

    Examples:
        >>> import torch
        >>> w = torch.nn.Parameter(torch.ones(3))
        >>> opt = torch.optim.SGD([w], lr=0.5)
        >>> step = CompiledStep(lambda x: (None, (w * x).sum()), opt.step)
        >>> step.mode, step.compile_seconds
        ('default', None)
    """

    def __init__(self, forward: Callable[[Any], tuple[Any, torch.Tensor]], update: Callable[[], None], mode: str = "default"):
        if mode not in COMPILE_MODES:
            raise ValueError(f"unknown train.compile_mode {mode!r}: expected one of {COMPILE_MODES}")
        self.mode = mode
        self._forward = torch.compile(forward, mode=mode)
        self._update = torch.compile(update, mode=mode)
        self._clone = mode == "reduce-overhead"
        self.compile_seconds: float | None = None
        self._first_started: float | None = None

    def forward(self, batch: Any) -> tuple[Any, torch.Tensor]:
        """The compiled loss forward (compiled on the first call)."""
        if self.compile_seconds is None:
            self._first_started = time.perf_counter()
        out, total = self._forward(batch)
        if self._clone:
            out = out.clone()
        return out, total

    def update(self) -> None:
        """The compiled parameter update; the first call also records `compile_seconds`
        (the first step's forward, backward and update, compilation included)."""
        self._update()
        if self.compile_seconds is None and self._first_started is not None:
            self.compile_seconds = time.perf_counter() - self._first_started
