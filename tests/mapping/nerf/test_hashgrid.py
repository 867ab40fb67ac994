"""HashGrid: the fused CPU kernel against the plain PyTorch reference, and the encoding's own properties."""

import os
import pickle
import time
import warnings

import pytest
import torch

from nerfslam.mapping.nerf import hashgrid_fused
from nerfslam.mapping.nerf.hashgrid import PRIMES, HashGrid
from nerfslam.mapping.nerf.hashgrid_fused import FusedHashEncoding

# Small grids with both dense and hashed levels: (R + 1)^3 <= 2^12 holds for R = 4, 6, 10, 15.
SMALL = dict(num_levels=6, log2_table_size=12, base_resolution=4, max_resolution=40)
needs_kernel = pytest.mark.skipif(hashgrid_fused.load_kernel() is None,
                                  reason=f"fused kernel unavailable: {hashgrid_fused.kernel_error()}")


def pair(dtype=torch.float32, **kwargs):
    """A fused and a plain grid sharing one table."""
    torch.manual_seed(0)
    fused = HashGrid(implementation="fused", dtype=dtype, **kwargs)
    with torch.no_grad():
        fused.table.uniform_(-1.0, 1.0)  # larger than the init so that differences are visible
    plain = HashGrid(implementation="plain", dtype=dtype, **kwargs)
    plain.load_state_dict(fused.state_dict())
    return fused, plain


OUTSIDE = torch.tensor([[-0.5, 0.3, 1.0], [1.5, 0.0, 0.7], [0.2, 2.0, -1.0]])


def sample_points(n, dtype=torch.float32):
    """Random points plus the cube's corners, faces at exactly 0 and 1, and OUTSIDE last."""
    g = torch.Generator().manual_seed(1)
    points = torch.rand(n, 3, generator=g, dtype=dtype)
    corners = torch.tensor([[c & 1, (c >> 1) & 1, c >> 2] for c in range(8)], dtype=dtype)
    faces = points[:12].clone()
    faces[torch.arange(12), torch.arange(12) % 3] = (torch.arange(12) % 2).to(dtype)
    return torch.cat([points, corners, faces, OUTSIDE.to(dtype)])


def values_and_grads(grid, points, grad_out):
    points = points.clone().requires_grad_(True)
    features = grid(points)
    (features * grad_out).sum().backward()
    return features.detach(), grid.table.grad, points.grad


@needs_kernel
@pytest.mark.parametrize("features, config", [(2, SMALL), (3, SMALL), (2, {})])
def test_fused_matches_plain(features, config):
    fused, plain = pair(features_per_level=features, **config)
    points = sample_points(1500 if config else 1000)
    grad_out = torch.randn(points.shape[0], fused.output_dim, generator=torch.Generator().manual_seed(2))
    grad_out /= points.shape[0] ** 0.5  # keeps the table gradient O(1), so 1e-5 is a tight bound
    f_val, f_table, f_points = values_and_grads(fused, points, grad_out)
    p_val, p_table, p_points = values_and_grads(plain, points, grad_out)
    assert fused.fused_active and not plain.fused_active
    torch.testing.assert_close(f_val, p_val, rtol=0, atol=1e-5)
    torch.testing.assert_close(f_table, p_table, rtol=0, atol=1e-5)
    torch.testing.assert_close(f_points, p_points, rtol=1e-5, atol=1e-5)
    assert p_table.abs().max() > 1e-2 and p_points.abs().max() > 1e-2
    outside = (OUTSIDE < 0) | (OUTSIDE > 1)
    assert torch.all(f_points[-3:][outside] == 0) and torch.all(f_points[-3:][~outside] != 0)  # clamped


@pytest.mark.parametrize("implementation", ["plain", pytest.param("fused", marks=needs_kernel)])
def test_gradcheck_float64(implementation):
    torch.manual_seed(0)
    grid = HashGrid(num_levels=3, features_per_level=2, log2_table_size=6, base_resolution=2, max_resolution=8,
                    implementation=implementation, dtype=torch.float64)
    # Away from cell faces of every level, so finite differences stay within one cell.
    points = (torch.tensor([[0.13, 0.41, 0.77], [0.62, 0.29, 0.05], [0.91, 0.57, 0.36]], dtype=torch.float64)
              .requires_grad_(True))
    table = grid.table.detach().clone().requires_grad_(True)
    encode = lambda points, table: torch.func.functional_call(grid, {"table": table}, (points,))
    assert torch.autograd.gradcheck(encode, (points, table))


@pytest.mark.parametrize("implementation", ["plain", pytest.param("fused", marks=needs_kernel)])
def test_vertices_read_their_rows_dense_without_collisions(implementation):
    grid = HashGrid(**SMALL, implementation=implementation, dtype=torch.float64)
    with torch.no_grad():  # each row holds its own index, so a vertex's feature names its row
        grid.table.copy_(torch.arange(grid.table.shape[0], dtype=torch.float64)[:, None].expand_as(grid.table))
    hashed_rows = 2 ** SMALL["log2_table_size"]
    assert grid.dense_levels == (True, True, True, True, False, False)
    generator = torch.Generator().manual_seed(0)
    for level, res in enumerate(grid.resolutions):
        axis = torch.arange(res + 1, dtype=torch.float64)
        vertex = torch.cartesian_prod(axis, axis, axis).long()  # (V, 3) integer vertices
        if not grid.dense_levels[level]:
            vertex = vertex[torch.randperm(len(vertex), generator=generator)[:3000]]
        rows = grid(vertex.double() / res)[:, 2 * level].round().long() - grid.level_offsets[level]
        if grid.dense_levels[level]:
            assert grid.level_rows[level] == (res + 1) ** 3
            assert rows.unique().numel() == (res + 1) ** 3  # distinct vertices, distinct rows
        else:
            expected = (vertex[:, 0] * PRIMES[0] ^ vertex[:, 1] * PRIMES[1] ^ vertex[:, 2] * PRIMES[2]) % hashed_rows
            assert torch.equal(rows, expected)


@pytest.mark.parametrize("implementation", ["plain", pytest.param("fused", marks=needs_kernel)])
def test_trilinear_interpolation(implementation):
    torch.manual_seed(0)
    grid = HashGrid(**SMALL, implementation=implementation, dtype=torch.float64)
    res, level = grid.resolutions[1], 1
    cell = torch.tensor([2, 1, 3])
    corners = torch.stack([cell + torch.tensor([c & 1, (c >> 1) & 1, c >> 2]) for c in range(8)])
    features = lambda p: grid(p.double())[:, 2 * level:2 * level + 2]
    at_corners = features(corners / res)
    torch.testing.assert_close(features(((cell + 0.5) / res)[None]), at_corners.mean(0, keepdim=True))
    # Along an edge the feature moves linearly between the edge's two vertices.
    edge = features(((cell + torch.tensor([0.25, 0.0, 0.0])) / res)[None])
    torch.testing.assert_close(edge, 0.75 * at_corners[0:1] + 0.25 * at_corners[1:2])
    rows = grid.level_offsets[level] + corners[:, 0] + corners[:, 1] * (res + 1) + corners[:, 2] * (res + 1) ** 2
    torch.testing.assert_close(at_corners, grid.table.detach()[rows])


def test_layout_and_output_shape():
    grid = HashGrid(implementation="plain")
    assert grid.resolutions[0] == 16 and grid.resolutions[-1] == 2048 and len(grid.resolutions) == 16
    assert all(a < b for a, b in zip(grid.resolutions, grid.resolutions[1:]))
    assert sum(grid.dense_levels) == 5  # 58^3 fits 2^19 rows, 81^3 does not
    assert grid.table.shape == (sum(grid.level_rows), 2) and grid.level_offsets[-1] == grid.table.shape[0]
    assert grid.table.abs().max() <= 1e-4
    assert grid.output_dim == 32


@pytest.mark.parametrize("implementation", ["plain", pytest.param("fused", marks=needs_kernel)])
@pytest.mark.parametrize("n", [0, 7])
def test_output_shape(implementation, n):
    grid = HashGrid(**SMALL, features_per_level=3, implementation=implementation)
    points = torch.rand(n, 3, dtype=torch.float64, requires_grad=True)  # cast to the table's float32
    features = grid(points)
    assert features.shape == (n, 6 * 3) and features.dtype == torch.float32
    features.sum().backward()
    assert points.grad.shape == (n, 3) and grid.table.grad.shape == grid.table.shape


@pytest.mark.parametrize("bad", [torch.rand(5, 2), torch.rand(5, 3, 1), torch.rand(3),
                                 torch.zeros(5, 3, dtype=torch.long)])
def test_bad_points_raise(bad):
    with pytest.raises(ValueError, match="HashGrid expects"):
        HashGrid(**SMALL, implementation="plain")(bad)


@pytest.mark.parametrize("implementation", ["plain", pytest.param("fused", marks=needs_kernel)])
def test_nan_points_stay_local(implementation):
    grid = HashGrid(**SMALL, implementation=implementation)
    points = torch.rand(4, 3)
    points[1, 2] = float("nan")
    features = grid(points)
    assert features[1].isnan().all() and not features[[0, 2, 3]].isnan().any()


@needs_kernel
def test_fused_backward_is_deterministic_across_thread_counts():
    fused, _ = pair(**SMALL)
    points = torch.rand(40000, 3)  # enough work for 3 threads (see hashgrid_fused.GRAIN)
    grad_out = torch.randn(points.shape[0], fused.output_dim)
    threads = torch.get_num_threads()
    try:
        grads = []
        for n in (1, 3):
            torch.set_num_threads(n)
            assert hashgrid_fused._threads(points.shape[0], fused.num_levels) == n
            fused.table.grad = None
            grads.append(values_and_grads(fused, points, grad_out)[1:])
    finally:
        torch.set_num_threads(threads)
    # Each level is summed by one thread in point order; point gradients by one thread per level.
    assert torch.equal(grads[0][0], grads[1][0])
    torch.testing.assert_close(grads[0][1], grads[1][1])


def test_pickle_and_state_dict_round_trip():
    grid = HashGrid(**SMALL)
    points = torch.rand(50, 3)
    clone = pickle.loads(pickle.dumps(grid))
    torch.testing.assert_close(clone(points), grid(points), rtol=0, atol=0)
    assert list(grid.state_dict()) == ["table"]
    fresh = HashGrid(**SMALL)
    assert not torch.equal(fresh(points), grid(points))
    fresh.load_state_dict(grid.state_dict())
    torch.testing.assert_close(fresh(points), grid(points), rtol=0, atol=0)


def test_auto_falls_back_when_the_kernel_cannot_build(monkeypatch, tmp_path):
    monkeypatch.setattr(hashgrid_fused, "_state", {})
    monkeypatch.setenv("NERFSLAM_KERNEL_CACHE", str(tmp_path))
    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    grid = HashGrid(**SMALL)
    assert not grid.fused_active and "no C compiler" in hashgrid_fused.kernel_error()
    with pytest.warns(RuntimeWarning, match="plain PyTorch path"):
        features = grid(torch.rand(5, 3))
    assert features.shape == (5, grid.output_dim)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        grid(torch.rand(5, 3))  # warns once, not per call
    with pytest.raises(RuntimeError, match="kernel unavailable"):
        HashGrid(**SMALL, implementation="fused")


@needs_kernel
@pytest.mark.parametrize("flags", hashgrid_fused.CFLAGS, ids=["openmp", "single-thread"])
def test_kernel_builds_into_the_cache(monkeypatch, tmp_path, flags):
    monkeypatch.setattr(hashgrid_fused, "_state", {})
    monkeypatch.setattr(hashgrid_fused, "CFLAGS", (flags,))
    monkeypatch.setenv("NERFSLAM_KERNEL_CACHE", str(tmp_path))
    fused, plain = pair(**SMALL)
    points = torch.rand(30000, 3)  # two threads' worth of work
    torch.testing.assert_close(fused(points), plain(points), rtol=0, atol=1e-5)
    assert [p.suffix for p in tmp_path.iterdir()] == [".so"]  # the build, and no temporary left over


def test_unserved_tables():
    half = HashGrid(**SMALL, dtype=torch.bfloat16)
    assert not half.fused_active and half(torch.rand(4, 3)).dtype == torch.bfloat16
    if hashgrid_fused.load_kernel() is not None:
        with pytest.raises(RuntimeError, match="serves float32/float64 CPU tables"):
            HashGrid(**SMALL, implementation="fused", dtype=torch.bfloat16)(torch.rand(4, 3))


@needs_kernel
def test_fused_function_refuses_what_the_kernel_cannot_read():
    grid = HashGrid(**SMALL)
    with pytest.raises(ValueError, match="FusedHashEncoding needs"):
        FusedHashEncoding.apply(torch.rand(5, 3, dtype=torch.float64), grid.table, grid._layout)
    with pytest.raises(ValueError, match="FusedHashEncoding needs"):
        FusedHashEncoding.apply(torch.rand(3, 5).t(), grid.table, grid._layout)  # not contiguous
    with pytest.raises(ValueError, match="FusedHashEncoding needs"):  # bfloat16 features need a float32 table
        FusedHashEncoding.apply(torch.rand(5, 3, dtype=torch.float64), grid.table.double(), grid._layout,
                                torch.bfloat16)


@needs_kernel
def test_bfloat16_features_are_the_rounded_float32_ones_and_give_the_same_gradients():
    fused, _ = pair(**SMALL)
    points = sample_points(2000)
    points[0] = float("nan")
    grad_out = torch.randn(points.shape[0], fused.output_dim, generator=torch.Generator().manual_seed(3))
    grad_out = grad_out.to(torch.bfloat16)
    f32_val, f32_table, f32_points = values_and_grads(fused, points, grad_out.float())
    fused.table.grad = None
    points = points.clone().requires_grad_(True)
    features = fused(points, dtype=torch.bfloat16)
    (features.float() * grad_out.float()).sum().backward()
    assert features.dtype == torch.bfloat16 and bool(features[0].isnan().all())
    # Bit for bit: the kernel rounds as torch does, and reads the bfloat16 gradient exactly.
    assert torch.equal(features[1:], f32_val[1:].to(torch.bfloat16))
    torch.testing.assert_close(fused.table.grad, f32_table, rtol=0, atol=0, equal_nan=True)  # NaN at point 0's rows
    torch.testing.assert_close(points.grad, f32_points, rtol=0, atol=0, equal_nan=True)


def test_plain_path_casts_to_the_asked_dtype():
    grid = HashGrid(**SMALL, implementation="plain")
    points = torch.rand(7, 3)
    features = grid(points, dtype=torch.bfloat16)
    assert features.dtype == torch.bfloat16
    assert torch.equal(features, grid(points).to(torch.bfloat16))


@pytest.mark.parametrize("path", [p for p in hashgrid_fused.SIMD_PATHS if p != "scalar"])
@pytest.mark.parametrize("config", [SMALL, {}], ids=["small", "default"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_vector_kernels_are_bit_identical_to_the_scalar_loops(path, config, dtype):
    if path not in hashgrid_fused.simd_paths():
        pytest.skip(f"this CPU cannot run the {path} kernels")
    fused, _ = pair(**config)
    with torch.no_grad():  # exact ties between bfloat16 neighbours, one to round down and one up (to even)
        fused.table[0::2, 0], fused.table[0::2, 1] = 1 + 2**-8, 1 + 3 * 2**-8
    # The cube's corners first, which read single rows (ties included), then 3015 points: full blocks
    # of 16 (or 8) and a scalar tail, the faces at exactly 0 and 1 and the points outside the cube among them.
    points = sample_points(3000).roll(8 + 12 + 3, 0)
    points[5 + 8, 1] = float("nan")
    grad_out = torch.randn(points.shape[0], fused.output_dim, generator=torch.Generator().manual_seed(4)).to(dtype)
    bits = {torch.float32: torch.int32, torch.bfloat16: torch.int16}[dtype]
    try:
        results = {}
        for cap in (path, "scalar"):
            assert hashgrid_fused.simd_path(cap) == cap
            x = points.clone().requires_grad_(True)
            fused.table.grad = None
            features = fused(x, dtype=dtype)
            features.backward(grad_out)
            results[cap] = features.detach(), x.grad, fused.table.grad
    finally:
        hashgrid_fused.simd_path(hashgrid_fused.DEFAULT_SIMD_CAP)
    (features, point_grad, table_grad), (scalar_features, scalar_point_grad, scalar_table_grad) = results[path], results["scalar"]
    assert bool(features[13].isnan().all()) and not features[14:].isnan().any()
    assert torch.equal(features.view(bits), scalar_features.view(bits))
    assert point_grad[14:].abs().max() > 1e-2 and (point_grad[20:23] == 0).any()  # clamped outside the cube
    assert torch.equal(point_grad.view(torch.int32), scalar_point_grad.view(torch.int32))
    assert (table_grad != 0).sum() > 1000  # rows many points scatter into, in the scalar loop's order
    assert torch.equal(table_grad.view(torch.int32), scalar_table_grad.view(torch.int32))


def test_simd_environment_variable_caps_the_path_at_load(tmp_path):
    import subprocess
    import sys

    code = "from nerfslam.mapping.nerf import hashgrid_fused as h; print(h.simd_path(), h.simd_paths()[-1])"
    env = {**os.environ, hashgrid_fused.SIMD_ENV: "scalar"}
    capped, widest = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                                    check=True).stdout.split()
    assert capped == "scalar" and widest == hashgrid_fused.simd_paths()[-1]
    env[hashgrid_fused.SIMD_ENV] = "avx3"
    result = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert result.returncode != 0 and f"{hashgrid_fused.SIMD_ENV}: expected one of scalar, avx2, avx512, auto" in result.stderr


class _TimedKernel:
    """Stands in for the kernel library in :func:`hashgrid_fused.fastest_path`: runs paths up to
    ``widest`` and spends ``seconds[path]`` in a forward."""

    def __init__(self, widest: int, seconds: dict[str, float]):
        self.widest, self.seconds, self.cap = widest, seconds, widest

    def hashgrid_simd(self, request: int) -> int:
        self.cap = min(request, self.widest) if request >= 0 else self.cap
        return self.cap

    def hashgrid_forward_f32_bf16(self, *args) -> None:
        time.sleep(self.seconds[hashgrid_fused.SIMD_PATHS[self.cap]])


@pytest.mark.parametrize("seconds, fastest", [({"avx2": 0.002, "avx512": 0.006}, "avx2"),
                                              ({"avx2": 0.006, "avx512": 0.002}, "avx512")])
def test_auto_cap_picks_the_vector_path_that_is_faster_here(seconds, fastest):
    assert hashgrid_fused.fastest_path(_TimedKernel(2, seconds), points=64) == fastest
    assert hashgrid_fused.fastest_path(_TimedKernel(1, seconds), points=64) == "avx2"  # the only vector path
    assert hashgrid_fused.fastest_path(_TimedKernel(0, seconds), points=64) == "scalar"


def test_auto_cap_serves_a_path_this_cpu_runs():
    try:
        assert hashgrid_fused.simd_path(hashgrid_fused.AUTO) in hashgrid_fused.simd_paths()
    finally:
        hashgrid_fused.simd_path(hashgrid_fused.DEFAULT_SIMD_CAP)
    with pytest.raises(ValueError, match="simd_path: expected one of scalar, avx2, avx512, auto"):
        hashgrid_fused.simd_path("avx3")
