"""The field's small ReLU MLPs, with a hand-written backward in the compute dtype.

Under bfloat16 autocast, PyTorch's own ``Linear -> ReLU`` stack spent much of a mapper step outside
the matrix products on the 2-core CPU (torch 2.13; one thread, 4096 rays x 48 samples: 36 ms in the
out-of-place ReLU, 4x slower than in place, and 17 ms in its backward, against ~100 ms of products),
plus dtype copies of activations and gradients.  :class:`ReluMLP` keeps the layers'
parameters as an ``nn.Sequential`` (so that checkpoints and optimisers see ordinary ``Linear``
modules), but runs them through :class:`_ReluMLPFunction`: weights cast once per call, activations
rectified in place and kept for the backward.  On CPU each layer is oneDNN's linear with the bias and
ReLU fused into the product (the op torch.compile emits; :func:`linear`): ``addmm`` first copies
the broadcast bias into its output, and ReLU then passes over it again (7.8 against 10.7 ms for a
(196608, 64) x (64, 64) bf16 layer, one thread).
"""

from __future__ import annotations

import functools

import torch
from torch import nn


ROW_BUCKETS_PER_OCTAVE = 16
"""Row counts :func:`row_bucket` rounds to per doubling: at most 1/16 of extra rows."""


def row_bucket(rows: int) -> int:
    """``rows`` rounded up to one of :data:`ROW_BUCKETS_PER_OCTAVE` sizes per octave (multiples of 256
    below 8192).

    oneDNN builds and caches a primitive, with its own scratch memory, for every input shape it
    meets, up to 1024 of them: an MLP fed a different number of rows at every step (the samples a
    mapper colours) grew a 120 s mapping run by ~1.5 GB that way (2.4 GB against 1.9 GB plateaued
    after 5 evaluation cycles, fp32 on 2 cores).  Bucketed counts keep the shapes to ~16 per octave.
    """
    granularity = max(256, (1 << max(rows.bit_length() - 1, 0)) // ROW_BUCKETS_PER_OCTAVE)
    return -(-rows // granularity) * granularity


@functools.cache
def _onednn_serves_cpu(dtype: torch.dtype) -> bool:
    """Whether oneDNN's fused linear runs ``dtype`` on this CPU (asked once per dtype, not per layer)."""
    if not torch.backends.mkldnn.is_available():
        return False
    return dtype == torch.float32 or (dtype == torch.bfloat16 and torch.ops.mkldnn._is_mkldnn_bf16_supported())


def _onednn_serves(x: torch.Tensor) -> bool:
    """Whether oneDNN's fused linear runs ``x``'s device and dtype."""
    return x.device.type == "cpu" and _onednn_serves_cpu(x.dtype)


def linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, relu: bool) -> torch.Tensor:
    """``x (N, in) @ weight.T + bias``, rectified when ``relu``; ``weight (out, in)``, ``bias (out,)``,
    all of one dtype.  Returns ``(N, out)``."""
    if _onednn_serves(x):
        return torch.ops.mkldnn._linear_pointwise(x, weight, bias, "relu" if relu else "none", [], "")
    out = torch.addmm(bias, x, weight.t())
    return out.relu_() if relu else out


class _ReluMLPFunction(torch.autograd.Function):
    """``x (N, in)`` through ``Linear``s with ReLU between them, every product in ``dtype``;
    ``params`` are ``(W_0, b_0, W_1, b_1, ...)`` with ``W_i (out_i, in_i)``.  Returns ``(N, out)`` in
    ``dtype``; gradients come back in the dtypes of ``x`` and the parameters."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, dtype: torch.dtype, *params: torch.Tensor) -> torch.Tensor:
        weights = [w.to(dtype) for w in params[0::2]]
        biases = [b.to(dtype) for b in params[1::2]]
        inputs = [x.to(dtype)]
        for i, (w, b) in enumerate(zip(weights, biases)):
            out = linear(inputs[-1], w, b, relu=i < len(weights) - 1)
            if i < len(weights) - 1:
                inputs.append(out)
        ctx.save_for_backward(*inputs, *weights)
        ctx.x_dtype = x.dtype
        ctx.param_dtypes = [p.dtype for p in params]
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: torch.Tensor):
        saved = ctx.saved_tensors
        layers = len(saved) // 2
        inputs, weights = saved[:layers], saved[layers:]
        grad = grad.to(weights[0].dtype)
        ones = grad.new_ones(1, grad.shape[0])
        param_grads: list[torch.Tensor | None] = [None] * (2 * layers)
        for i in reversed(range(layers)):
            param_grads[2 * i] = (grad.t() @ inputs[i]).to(ctx.param_dtypes[2 * i])
            # A product with ones: bfloat16 sum(0) converts the whole gradient to float32 first (2x slower).
            param_grads[2 * i + 1] = (ones @ grad)[0].to(ctx.param_dtypes[2 * i + 1])
            if i > 0 or ctx.needs_input_grad[0]:
                grad = grad @ weights[i]
                if i > 0:  # through the ReLU that made inputs[i]; in place: 2.4 against 3-15 ms out of place
                    grad = torch.ops.aten.threshold_backward.grad_input(grad, inputs[i], 0, grad_input=grad)
        grad_x = grad.to(ctx.x_dtype) if ctx.needs_input_grad[0] else None
        return (grad_x, None, *param_grads)


class ReluMLP(nn.Sequential):
    """``layers`` hidden ReLU layers of ``hidden`` units between ``width_in`` and ``width_out``,
    computing in ``dtype`` (float32 or bfloat16; parameters stay float32).

    ``mlp(x)``: ``x (N, width_in)`` -> ``(N, width_out)`` in ``dtype``.  The modules are the
    ``nn.Sequential`` of ``Linear`` and ``ReLU`` layers this is equivalent to.
    """

    def __init__(self, width_in: int, hidden: int, layers: int, width_out: int, dtype: torch.dtype = torch.float32):
        modules: list[nn.Module] = []
        for i in range(layers):
            modules += [nn.Linear(width_in if i == 0 else hidden, hidden), nn.ReLU()]
        modules.append(nn.Linear(hidden if layers else width_in, width_out))
        super().__init__(*modules)
        self.dtype = dtype

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        params = [p for layer in self if isinstance(layer, nn.Linear) for p in (layer.weight, layer.bias)]
        return _ReluMLPFunction.apply(x, self.dtype, *params)
