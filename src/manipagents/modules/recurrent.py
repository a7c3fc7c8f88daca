"""Recurrent cores that carry their state through TensorDicts (robomimic App. C.1, D.1).

The core is TorchRL's :class:`~torchrl.modules.LSTMModule` (or
:class:`~torchrl.modules.GRUModule`): in step mode (the default, used in rollouts) it
reads its state from ``"recurrent_state_*"`` entries, zeroes it where ``"is_init"`` is
set, and writes the next state to ``("next", "recurrent_state_*")``; inside
``torchrl.modules.set_recurrent_mode(True)`` (which every ``LossModule.forward``
enters) it runs over the last batch dimension of a ``[B, T]`` window, starting from
zero state and restarting wherever ``is_init`` is set. Environments need
``InitTracker()`` and the core's ``make_tensordict_primer()``.
"""

from __future__ import annotations

from typing import Literal

from tensordict.utils import NestedKey
from torchrl.modules import GRUModule, LSTMModule

__all__ = ["make_recurrent_core", "RECURRENT_KINDS"]

RECURRENT_KINDS = ("lstm", "gru")


def make_recurrent_core(
    input_size: int,
    *,
    hidden_size: int = 400,
    num_layers: int = 2,
    kind: Literal["lstm", "gru"] = "lstm",
    in_key: NestedKey = "embedding",
    out_key: NestedKey = "rnn_output",
) -> LSTMModule | GRUModule:
    """A ``num_layers``-layer LSTM (robomimic: 2 layers, 400 low-dim / 1000 image) or GRU.

    The final layer's hidden state at every step is written to ``out_key``.
    """
    sizes = {"input_size": input_size, "hidden_size": hidden_size, "num_layers": num_layers}
    if kind == "lstm":
        return LSTMModule(**sizes, in_key=in_key, out_key=out_key)
    if kind == "gru":
        return GRUModule(**sizes, in_key=in_key, out_key=out_key)
    raise ValueError(f"unknown recurrent core kind {kind!r}: expected one of {RECURRENT_KINDS}")
