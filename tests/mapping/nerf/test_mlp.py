import pytest
import torch
from torch import nn

from nerfslam.mapping.nerf import mlp as mlp_module
from nerfslam.mapping.nerf.mlp import ReluMLP, linear


def _reference(mlp: ReluMLP, x: torch.Tensor) -> torch.Tensor:
    """The same layers through PyTorch's own modules (autocast for bfloat16)."""
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=mlp.dtype == torch.bfloat16):
        return nn.Sequential.forward(mlp, x)


def _grads(mlp: ReluMLP, x: torch.Tensor, forward) -> list[torch.Tensor]:
    x = x.clone().requires_grad_()
    out = forward(mlp, x)
    weights = torch.linspace(-1, 1, out.numel()).view_as(out)  # a loss whose gradient varies per entry
    (out.float() * weights).sum().backward()
    grads = [x.grad, *(p.grad for p in mlp.parameters())]
    mlp.zero_grad(set_to_none=True)
    return grads


@pytest.mark.parametrize("chunk_rows", [mlp_module.CPU_CHUNK_ROWS, 16])
@pytest.mark.parametrize("layers", [0, 1, 2])
def test_float32_values_and_gradients_equal_torch_layers(layers, chunk_rows, monkeypatch):
    """Also with 50 rows in chunks of 16: gradients summed over chunks, a short last one."""
    monkeypatch.setattr(mlp_module, "CPU_CHUNK_ROWS", chunk_rows)
    torch.manual_seed(0)
    mlp = ReluMLP(7, 16, layers, 5)
    x = torch.randn(50, 7)
    out = mlp(x)
    assert out.shape == (50, 5) and out.dtype == torch.float32
    torch.testing.assert_close(out, _reference(mlp, x), rtol=1e-5, atol=1e-6)
    for a, b in zip(_grads(mlp, x, ReluMLP.__call__), _grads(mlp, x, _reference)):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)  # float32 sums in another order


def test_without_gradients_the_same_values_and_no_graph(monkeypatch):
    monkeypatch.setattr(mlp_module, "CPU_CHUNK_ROWS", 16)
    torch.manual_seed(3)
    mlp = ReluMLP(7, 16, 2, 5)
    x = torch.randn(50, 7)
    with torch.no_grad():
        out = mlp(x)
    assert out.grad_fn is None
    torch.testing.assert_close(out, _reference(mlp, x).detach(), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("chunk_rows", [mlp_module.CPU_CHUNK_ROWS, 4])
def test_gradcheck_in_float64(chunk_rows, monkeypatch):
    monkeypatch.setattr(mlp_module, "CPU_CHUNK_ROWS", chunk_rows)
    torch.manual_seed(1)
    mlp = ReluMLP(4, 6, 2, 3, dtype=torch.float64).double()
    x = torch.randn(9, 4, dtype=torch.float64, requires_grad=True)
    params = [p for p in mlp.parameters()]
    fn = lambda x, *ps: torch.func.functional_call(mlp, dict(zip([n for n, _ in mlp.named_parameters()], ps)), (x,))
    assert torch.autograd.gradcheck(fn, (x, *params))


def test_bfloat16_matches_autocast():
    torch.manual_seed(2)
    mlp = ReluMLP(32, 64, 1, 16, dtype=torch.bfloat16)
    x = torch.randn(256, 32)
    out = mlp(x)
    assert out.dtype == torch.bfloat16
    torch.testing.assert_close(out.float(), _reference(mlp, x).float(), rtol=2e-2, atol=2e-2)
    for a, b in zip(_grads(mlp, x, ReluMLP.__call__), _grads(mlp, x, _reference)):
        assert a.dtype == b.dtype == torch.float32
        torch.testing.assert_close(a, b, rtol=5e-2, atol=5e-2 * float(b.abs().max()))


def test_no_input_gradient_unless_asked():
    mlp = ReluMLP(3, 4, 1, 2)
    mlp(torch.randn(5, 3)).sum().backward()
    assert all(p.grad is not None for p in mlp.parameters())


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("relu", [False, True])
def test_fused_linear_equals_addmm(dtype, relu, monkeypatch):
    torch.manual_seed(3)
    x, w, b = torch.randn(300, 31).to(dtype), torch.randn(64, 31).to(dtype), torch.randn(64).to(dtype)
    if not mlp_module._onednn_serves(x):
        pytest.skip(f"oneDNN does not serve {dtype} here")
    fused = linear(x, w, b, relu)
    monkeypatch.setattr(mlp_module, "_onednn_serves", lambda x: False)
    reference = linear(x, w, b, relu)
    assert fused.dtype == reference.dtype == dtype and (not relu or bool((fused >= 0).all()))
    tolerance = 1e-5 if dtype == torch.float32 else 1e-2
    torch.testing.assert_close(fused.float(), reference.float(), rtol=tolerance, atol=tolerance * 10)
