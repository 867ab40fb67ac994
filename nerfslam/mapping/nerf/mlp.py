"""The field's small ReLU MLPs, with a hand-written backward in the compute dtype.

Under bfloat16 autocast, PyTorch's own ``Linear -> ReLU`` stack spent much of a mapper step outside
the matrix products on the 2-core CPU (torch 2.13; one thread, 4096 rays x 48 samples: 36 ms in the
out-of-place ReLU, 4x slower than in place, and 17 ms in its backward, against ~100 ms of products),
plus dtype copies of activations and gradients.  :class:`ReluMLP` keeps the layers'
parameters as an ``nn.Sequential`` (so that checkpoints and optimisers see ordinary ``Linear``
modules), but runs them through :class:`_ReluMLPFunction`: weights cast once per call, rows in
cache-sized chunks through all layers, forward and backward.  On CPU each layer is oneDNN's linear
with the bias and ReLU fused into the product (the op torch.compile emits; :func:`linear`):
``addmm`` first copies the broadcast bias into its output, and ReLU then passes over it again (7.8
against 10.7 ms for a (196608, 64) x (64, 64) bf16 layer, one thread).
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


def linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, relu: bool) -> torch.Tensor:
    """``x (N, in) @ weight.T + bias``, rectified when ``relu``; ``weight (out, in)``, ``bias (out,)``
    or None, all of one dtype.  Returns ``(N, out)``."""
    if _onednn_serves(x):
        return torch.ops.mkldnn._linear_pointwise(x, weight, bias, "relu" if relu else "none", [], "")
    out = x @ weight.t() if bias is None else torch.addmm(bias, x, weight.t())
    return out.relu_() if relu else out


CPU_CHUNK_ROWS = 8192
"""Rows that pass through all layers together on CPU, forward and backward.  A chunk's activations
(2 MiB in float32) stay in cache from one layer to the next: alone, a (196608, 64) x (64, 64)
layer's forward took 43 ms in one call and 21-22 ms in chunks of 4096-16384 rows (one thread).
The forward keeps each chunk's hidden activations for the backward, which goes through the same
chunks.  Against the unchunked MLP, in mapper steps of 4096 rays x 48 samples (medians of 8
interleaved steps, two threads, AVX2 EPYC): 325 -> 279 ms with oneDNN and ATen at AVX2, 439 -> 447
ms with them at SSE4.1 and the scalar hash kernel (776 -> 809 ms on one thread); and a mapping
run's peak RSS 1914 -> 1647 MB (ablation_depth raw depth, 320x240).  Recomputing the activations
in the backward instead held 1436 MB, but cost a forward: 505 ms a step at SSE4.1 (921 on one
thread), where products are slow.  On other devices the batch is one chunk."""


def _chunks(rows: int, device: torch.device) -> list[slice]:
    """Row slices of a batch of ``rows`` (see :data:`CPU_CHUNK_ROWS`)."""
    step = CPU_CHUNK_ROWS if device.type == "cpu" else max(rows, 1)
    return [slice(start, start + step) for start in range(0, rows, step)]


def _weight_gradient(grad: torch.Tensor, inputs: torch.Tensor) -> torch.Tensor:
    """``grad (C, out)^T @ inputs (C, in)``, ``(out, in)``: a layer's weight gradient, computed as the
    product whose result has no more rows than columns (the transpose's when ``out > in``).  MKL's
    products of a tall ``(C, k)`` pair are slow with few output columns: 32 against 16 ms per
    196608 rows for the (64, 31) gradient of the colour MLP's first layer, one thread."""
    return grad.t() @ inputs if grad.shape[1] <= inputs.shape[1] else (inputs.t() @ grad).t()


def _cast(params: list[torch.Tensor] | tuple[torch.Tensor, ...], dtype: torch.dtype) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """``(W_0, b_0, W_1, b_1, ...)`` -> the weights and the biases, in ``dtype``."""
    return [w.to(dtype) for w in params[0::2]], [b.to(dtype) for b in params[1::2]]


def _chunked_forward(
    x: torch.Tensor, weights: list[torch.Tensor], biases: list[torch.Tensor], keep: bool
) -> tuple[torch.Tensor, list[list[torch.Tensor]]]:
    """``x (N, in)`` through the layers chunk by chunk: the output ``(N, out)`` and, when ``keep``,
    every chunk's hidden activations (the inputs of layers 1, 2, ...)."""
    out = x.new_empty(x.shape[0], weights[-1].shape[0])
    hidden = []
    for rows in _chunks(x.shape[0], x.device):
        activations = [x[rows]]
        for w, b in zip(weights[:-1], biases[:-1]):
            activations.append(linear(activations[-1], w, b, relu=True))
        out[rows] = linear(activations[-1], weights[-1], biases[-1], relu=False)
        if keep:
            hidden.append(activations[1:])
    return out, hidden


class _ReluMLPFunction(torch.autograd.Function):
    """``x (N, in)`` through ``Linear``s with ReLU between them, every product in ``dtype``;
    ``params`` are ``(W_0, b_0, W_1, b_1, ...)`` with ``W_i (out_i, in_i)``.  Returns ``(N, out)`` in
    ``dtype``; gradients come back in the dtypes of ``x`` and the parameters.

    Rows go through in chunks (:data:`CPU_CHUNK_ROWS`), forward and backward; the chunks' hidden
    activations wait for the backward on ``ctx`` (intermediates, not inputs or outputs)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, dtype: torch.dtype, *params: torch.Tensor) -> torch.Tensor:
        weights, biases = _cast(params, dtype)
        ctx.x_dtype = x.dtype
        x = x.to(dtype)
        out, ctx.hidden = _chunked_forward(x, weights, biases, keep=True)
        ctx.save_for_backward(x, *weights)
        ctx.param_dtypes = [p.dtype for p in params]
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: torch.Tensor):
        x, *weights = ctx.saved_tensors
        layers = len(weights)
        # The input gradient's product is a linear layer with the transposed weight (oneDNN's fused
        # linear beats a matmul of the weight: 21 against 27 ms per 196608 x 64 x 64, one thread).
        transposed = [w.t().contiguous() for w in weights]
        grad = grad.to(x.dtype)
        weight_grads = [torch.zeros(w.shape, dtype=dtype, device=w.device) for w, dtype in zip(weights, ctx.param_dtypes[0::2])]
        bias_grads = [torch.zeros(w.shape[0], dtype=dtype, device=w.device) for w, dtype in zip(weights, ctx.param_dtypes[1::2])]
        grad_x = torch.empty_like(x) if ctx.needs_input_grad[0] else None
        for rows, hidden in zip(_chunks(x.shape[0], x.device), ctx.hidden):
            inputs = [x[rows], *hidden]
            g = grad[rows]
            for i in reversed(range(layers)):
                weight_grads[i].add_(_weight_gradient(g, inputs[i]))
                bias_grads[i].add_(g.sum(0, dtype=bias_grads[i].dtype))
                if i > 0 or grad_x is not None:
                    g = linear(g, transposed[i], None, relu=False)
                    if i > 0:  # through the ReLU that made inputs[i], in place
                        g = torch.ops.aten.threshold_backward.grad_input(g, inputs[i], 0, grad_input=g)
            if grad_x is not None:
                grad_x[rows] = g
        param_grads = [g for pair in zip(weight_grads, bias_grads) for g in pair]
        return (None if grad_x is None else grad_x.to(ctx.x_dtype), None, *param_grads)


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
        if torch.is_grad_enabled() and (x.requires_grad or any(p.requires_grad for p in params)):
            return _ReluMLPFunction.apply(x, self.dtype, *params)
        # Without gradients (renders, density snapshots) nothing is kept for a backward.
        return _chunked_forward(x.to(self.dtype), *_cast(params, self.dtype), keep=False)[0]
