"""Recurrent core that carries its state through TensorDicts (robomimic App. C.1, D.1).

`RecurrentCore` follows the contract of TorchRL's
`LSTMModule` / `GRUModule`:

* step mode (the default, used in rollouts): reads its state from
  `"recurrent_state_h"` / `"recurrent_state_c"` (LSTM) or `"recurrent_state"`
  (GRU), each `[..., num_layers, hidden_size]`, zeroes it where `"is_init"` is set,
  and writes the next state to `("next", <state key>)`;
* recurrent mode (inside `torchrl.modules.set_recurrent_mode(True)`, which every
  `LossModule.forward` enters): runs over the last batch dimension of a `[B, T]`
  window from the state stored at its first step (zero when absent or where
  `is_init` is set) and restarts from zero wherever `is_init` is set later on.

Environments need `InitTracker()` and `RecurrentCore.make_tensordict_primer`.

It is not TorchRL's module itself because, in recurrent mode, `LSTMModule` also
materialises a `[B, T, num_layers, hidden]` next-state entry per state (zeros but
for the last step) and routes through extra copies; on CPU that made a 2x400 LSTM
forward+backward on `[100, 10]` windows about 30% slower than the bare
`nn.LSTM` it wraps. Here a window without inner resets is one LSTM call, and
recurrent mode writes only the per-step output (no next-state entries, which
TorchRL documents as not to be trusted in that mode anyway). The LSTM is a
[`LSTM`][manipagents.modules.LSTM]: `nn.LSTM` with a faster layer kernel for CPU
training passes.
"""

from __future__ import annotations

from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Unbounded
from torchrl.envs.transforms import TensorDictPrimer
from torchrl.modules import recurrent_mode

from manipagents.modules.lstm import LSTM

__all__ = ["RecurrentCore", "RECURRENT_KINDS"]

RECURRENT_KINDS = ("lstm", "gru")


class RecurrentCore(TensorDictModuleBase):
    """A `num_layers`-layer LSTM (robomimic: 2 layers, 400 low-dim / 1000 image) or GRU.

    The last layer's hidden state at every step is written to `out_key`.

    Args:
        input_size: size of the `in_key` features.
        hidden_size, num_layers: RNN size.
        kind: `"lstm"` or `"gru"`.
        in_key, out_key: input features and per-step output.
        state_key: prefix of the state entries (`<state_key>_h` / `_c` for an
            LSTM, `<state_key>` for a GRU), TorchRL's names by default.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.modules import set_recurrent_mode
        >>> core = RecurrentCore(3, hidden_size=8, num_layers=2, in_key="x", out_key="y")
        >>> is_init = torch.zeros(4, 10, 1, dtype=torch.bool)
        >>> window = TensorDict({"x": torch.randn(4, 10, 3), "is_init": is_init}, [4, 10])
        >>> with set_recurrent_mode(True):
        ...     core(window)["y"].shape
        torch.Size([4, 10, 8])
        >>> step = TensorDict({"x": torch.randn(4, 3), "is_init": torch.ones(4, 1, dtype=torch.bool)}, [4])
        >>> core(step)["next", "recurrent_state_h"].shape
        torch.Size([4, 2, 8])
    """

    def __init__(
        self,
        input_size: int,
        *,
        hidden_size: int = 400,
        num_layers: int = 2,
        kind: Literal["lstm", "gru"] = "lstm",
        in_key: NestedKey = "embedding",
        out_key: NestedKey = "rnn_output",
        state_key: str = "recurrent_state",
    ) -> None:
        super().__init__()
        if kind == "lstm":
            self.rnn = LSTM(input_size, hidden_size, num_layers, batch_first=True)
            self.state_keys = [f"{state_key}_h", f"{state_key}_c"]
        elif kind == "gru":
            self.rnn = nn.GRU(input_size, hidden_size, num_layers, batch_first=True)
            self.state_keys = [state_key]
        else:
            raise ValueError(f"unknown recurrent core kind {kind!r}: expected one of {RECURRENT_KINDS}")
        self.kind = kind
        self.hidden_size, self.num_layers = hidden_size, num_layers
        self.in_keys = [in_key, *self.state_keys, "is_init"]
        self.out_keys = [out_key, *[("next", key) for key in self.state_keys]]

    @property
    def recurrent_mode(self) -> bool:
        """Whether the module runs over `[B, T]` windows (set by `set_recurrent_mode`)."""
        return bool(recurrent_mode())

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """Environment transform that adds zero-initialised state entries."""
        shape = (self.num_layers, self.hidden_size)
        return TensorDictPrimer({key: Unbounded(shape=shape) for key in self.state_keys}, expand_specs=True)

    def _initial_state(self, tensordict: TensorDictBase, batch: int, reset: torch.Tensor, x: torch.Tensor):
        """Entering states `[num_layers, batch, hidden]`: stored ones (at the first step of a
        window in recurrent mode), zero where `reset` or when none are stored."""
        states = []
        for key in self.state_keys:
            value = tensordict.get(key, None)
            if value is None:
                states.append(x.new_zeros(self.num_layers, batch, self.hidden_size))
                continue
            if self.recurrent_mode:
                value = value[..., 0, :, :]
            value = value.reshape(batch, self.num_layers, self.hidden_size)
            value = torch.where(reset.view(batch, 1, 1), torch.zeros_like(value), value)
            states.append(value.transpose(0, 1).contiguous())
        return states[0] if self.kind == "gru" else tuple(states)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        x = tensordict.get(self.in_keys[0])
        is_init = tensordict.get("is_init", None)
        if is_init is None:
            raise KeyError("RecurrentCore needs an 'is_init' entry (add InitTracker() to environments)")
        batch = tensordict.shape
        if self.recurrent_mode:
            if tensordict.batch_dims < 1:
                raise ValueError("RecurrentCore in recurrent mode needs a time dimension")
            x = x.reshape(-1, batch[-1], x.shape[-1])
            is_init = is_init.reshape(x.shape[:2])
            state = self._initial_state(tensordict, x.shape[0], is_init[:, 0], x)
            tensordict.set(self.out_keys[0], self._run_window(x, state, is_init).reshape(*batch, -1))
            return tensordict
        x = x.reshape(-1, 1, x.shape[-1])
        state = self._initial_state(tensordict, x.shape[0], is_init.reshape(-1), x)
        out, state = self.rnn(x, state)
        tensordict.set(self.out_keys[0], out.reshape(*batch, -1))
        for key, value in zip(self.out_keys[1:], (state,) if self.kind == "gru" else state):
            tensordict.set(key, value.transpose(0, 1).reshape(*batch, self.num_layers, self.hidden_size))
        return tensordict

    def _run_window(self, x: torch.Tensor, state, is_init: torch.Tensor) -> torch.Tensor:
        """One RNN call over `[B, T]`, or a step loop when episodes restart inside the window."""
        if not bool(is_init[:, 1:].any()):
            return self.rnn(x, state)[0]
        outputs = []
        for t in range(x.shape[1]):
            if t > 0:
                keep = (~is_init[:, t]).to(x.dtype).view(1, -1, 1)
                state = state * keep if self.kind == "gru" else tuple(s * keep for s in state)
            out, state = self.rnn(x[:, t : t + 1], state)
            outputs.append(out)
        return torch.cat(outputs, dim=1)
