"""An `nn.LSTM` whose CPU training passes run a layer kernel with a hand-written backward.

PyTorch's CPU LSTM is differentiated op by op: every step's gate chunks are
concatenated back in the backward, each step's weight gradient is its own small matrix
product and the per-step intermediates are separate allocations. `LSTM` computes
the same equations (PyTorch's gate order `i, f, g, o`),

$$
[i, f, g, o] = [\\sigma, \\sigma, \\tanh, \\sigma](W_{ih} x_t + b_{ih} + W_{hh} h_{t-1} + b_{hh}),\\quad
c_t = f \\odot c_{t-1} + i \\odot g,\\quad h_t = o \\odot \\tanh(c_t),
$$

one layer at a time, with the input projection of all steps in one matrix product, the
activations written in place into one gate buffer, and a backward that writes every
step's gate gradients into one buffer and forms the weight gradients with one product
over all steps. For robomimic's 2x400 LSTM on windows of 10 x 100 a forward+backward
takes about 7% less time than PyTorch's native CPU kernels (and about 15% less than
oneDNN's). Outputs and gradients agree with `nn.LSTM` to float rounding.

Any other case — no gradient recorded, a GPU, half precision or autocast, dropout between
layers in training, projections, bidirectional or packed inputs — runs `nn.LSTM`'s own
forward. Parameters and state-dict keys are those of `nn.LSTM`.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.autograd.function import FunctionCtx

__all__ = ["LSTM"]


class _LSTMLayer(torch.autograd.Function):
    """One layer over `x [T, B, I]` from `(h0, c0) [B, H]`; returns `(h_1..h_T [T, B, H], h_T, c_T)`."""

    @staticmethod
    def forward(ctx: FunctionCtx, x, h0, c0, w_ih, w_hh, b_ih, b_hh):  # type: ignore[override]
        steps, batch, _ = x.shape
        hidden = w_hh.shape[1]
        gates = torch.addmm(b_ih + b_hh, x.reshape(steps * batch, -1), w_ih.t()).view(steps, batch, 4 * hidden)
        hs, cs = x.new_empty(steps + 1, batch, hidden), x.new_empty(steps + 1, batch, hidden)
        tanh_cs = x.new_empty(steps, batch, hidden)
        hs[0], cs[0] = h0, c0
        w_hh_t = w_hh.t()
        for t in range(steps):
            g = gates[t].addmm_(hs[t], w_hh_t)
            g[:, : 2 * hidden].sigmoid_()
            g[:, 2 * hidden : 3 * hidden].tanh_()
            g[:, 3 * hidden :].sigmoid_()
            i, f, cell, o = g.chunk(4, 1)
            torch.mul(f, cs[t], out=cs[t + 1]).addcmul_(i, cell)
            torch.mul(o, torch.tanh(cs[t + 1], out=tanh_cs[t]), out=hs[t + 1])
        ctx.save_for_backward(x, w_ih, w_hh, gates, hs, cs, tanh_cs)
        ctx.set_materialize_grads(False)  # unused outputs (often h_T, c_T) give None, not zeros
        return hs[1:], hs[steps].clone(), cs[steps].clone()

    @staticmethod
    def backward(ctx: FunctionCtx, d_out, d_hn, d_cn):  # type: ignore[override]
        x, w_ih, w_hh, gates, hs, cs, tanh_cs = ctx.saved_tensors
        steps, batch, width = gates.shape
        hidden = width // 4
        d_gates = torch.empty_like(gates)
        dh = gates.new_zeros(batch, hidden) if d_hn is None else d_hn.clone()
        dc = gates.new_zeros(batch, hidden) if d_cn is None else d_cn.clone()
        for t in reversed(range(steps)):
            i, f, cell, o = gates[t].chunk(4, 1)
            di, df, dcell, do = d_gates[t].chunk(4, 1)
            if d_out is not None:
                dh.add_(d_out[t])
            tanh_c = tanh_cs[t]
            torch.mul(dh, tanh_c, out=do).mul_(o * (1 - o))
            dc.addcmul_(dh * o, 1 - tanh_c * tanh_c)
            torch.mul(dc, cell, out=di).mul_(i * (1 - i))
            torch.mul(dc, cs[t], out=df).mul_(f * (1 - f))
            torch.mul(dc, i, out=dcell).mul_(1 - cell * cell)
            dc.mul_(f)
            dh = torch.mm(d_gates[t], w_hh)
        flat = d_gates.view(steps * batch, width)
        d_w_hh = flat.t().mm(hs[:steps].reshape(steps * batch, hidden))
        d_w_ih = flat.t().mm(x.reshape(steps * batch, -1))
        d_b = flat.sum(0)
        dx = flat.mm(w_ih).view_as(x) if ctx.needs_input_grad[0] else None
        return dx, dh, dc, d_w_ih, d_w_hh, d_b, d_b


class LSTM(nn.LSTM):
    """`nn.LSTM` with the layer kernel above for CPU training passes (float32 or float64).

    Examples:
        >>> import torch
        >>> lstm = LSTM(3, 8, num_layers=2, batch_first=True)
        >>> out, (h, c) = lstm(torch.randn(4, 5, 3))
        >>> out.shape, h.shape, c.shape
        (torch.Size([4, 5, 8]), torch.Size([2, 4, 8]), torch.Size([2, 4, 8]))
        >>> reference = torch.nn.LSTM(3, 8, num_layers=2, batch_first=True)
        >>> _ = reference.load_state_dict(lstm.state_dict())
        >>> x = torch.randn(4, 5, 3)
        >>> torch.allclose(lstm(x)[0], reference(x)[0], atol=1e-6)
        True
    """

    def _uses_layer_kernel(self, input: torch.Tensor) -> bool:
        return (
            isinstance(input, torch.Tensor)
            and input.dim() == 3
            and input.device.type == "cpu"
            and input.dtype in (torch.float32, torch.float64)
            and torch.is_grad_enabled()
            and not torch.is_autocast_enabled("cpu")
            and self.bias
            and not self.bidirectional
            and self.proj_size == 0
            and (self.dropout == 0 or not self.training)
            and all(p.dtype == input.dtype for p in self._flat_weights)
            and (input.requires_grad or any(p.requires_grad for p in self._flat_weights))
        )

    def forward(self, input, hx=None):  # type: ignore[override]
        if not self._uses_layer_kernel(input):
            return super().forward(input, hx)
        x = input.transpose(0, 1) if self.batch_first else input
        batch = x.shape[1]
        if hx is None:
            zeros = x.new_zeros(self.num_layers, batch, self.hidden_size)
            hx = (zeros, zeros)
        else:
            self.check_forward_args(input, hx, None)  # nn.LSTM's shape checks and messages
        h_n, c_n = [], []
        for layer in range(self.num_layers):
            weights = [getattr(self, f"{name}_l{layer}") for name in ("weight_ih", "weight_hh", "bias_ih", "bias_hh")]
            x, h, c = _LSTMLayer.apply(x, hx[0][layer], hx[1][layer], *weights)
            h_n.append(h)
            c_n.append(c)
        output = x.transpose(0, 1) if self.batch_first else x
        return output, (torch.stack(h_n), torch.stack(c_n))
