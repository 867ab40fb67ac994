"""The CPU integration kernel: one fused pass over the voxels of the visible blocks (numba).

Does exactly what :meth:`nerfslam.mapping.fusion.grid.TSDFVolume.integrate` does with tensors, but
voxel by voxel without temporaries, in parallel over blocks (blocks are disjoint, so no two threads
touch the same voxel).
"""

from __future__ import annotations

import numba
import numpy as np

BLOCK = 8


@numba.njit(parallel=True, fastmath=False, cache=True)
def integrate_blocks(
    blocks: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    camera: np.ndarray,
    width: int,
    height: int,
    depth: np.ndarray,
    weight: np.ndarray,
    rgb: np.ndarray,
    truncation: float,
    voxel_size: float,
    dropoff: bool,
    sign: float,
    strides: np.ndarray,
    tsdf_volume: np.ndarray,
    weight_volume: np.ndarray,
    color_volume: np.ndarray,
) -> int:
    """Fuse one depth map into the voxels of ``blocks (M, 3)`` (block indices).

    ``A (3, 3)``, ``b (3,)`` map voxel indices to camera coordinates; ``camera`` is ``(fx, fy, cx,
    cy)``; ``depth``, ``weight`` are ``(H * W,)`` and ``rgb`` ``(H * W, 3)``; the volumes are flat
    ``(N,)``, ``(N,)``, ``(N, 3)`` and are updated in place.  Returns the number of voxels updated.
    """
    fx, fy, cx, cy = camera[0], camera[1], camera[2], camera[3]
    counts = np.zeros(blocks.shape[0], dtype=np.int64)
    for n in numba.prange(blocks.shape[0]):
        for o in range(BLOCK * BLOCK * BLOCK):
            i = blocks[n, 0] * BLOCK + o // (BLOCK * BLOCK)
            j = blocks[n, 1] * BLOCK + (o // BLOCK) % BLOCK
            k = blocks[n, 2] * BLOCK + o % BLOCK
            z = A[2, 0] * i + A[2, 1] * j + A[2, 2] * k + b[2]
            if z <= 1e-6:
                continue
            x = A[0, 0] * i + A[0, 1] * j + A[0, 2] * k + b[0]
            y = A[1, 0] * i + A[1, 1] * j + A[1, 2] * k + b[1]
            u = np.rint(fx * x / z + cx)
            v = np.rint(fy * y / z + cy)
            if u < 0 or u > width - 1 or v < 0 or v > height - 1:
                continue
            p = int(v) * width + int(u)
            w = weight[p]
            if w <= 0:
                continue
            sdf = depth[p] - z
            if sdf < -truncation:
                continue
            obs = min(sdf / truncation, 1.0)
            if dropoff and sdf < -voxel_size:
                w *= min(max((truncation + sdf) / (truncation - voxel_size), 0.0), 1.0)
            w *= sign
            index = i * strides[0] + j * strides[1] + k
            old_w = weight_volume[index]
            new_w = old_w + w
            if new_w > 1e-6 * max(abs(w), 1e-12):
                tsdf_volume[index] = min(max((tsdf_volume[index] * old_w + obs * w) / new_w, -1.0), 1.0)
                for c in range(3):
                    mixed = (color_volume[index, c] * old_w + rgb[p, c] * w) / new_w
                    color_volume[index, c] = min(max(mixed, 0.0), 1.0)
                weight_volume[index] = new_w
            else:  # the voxel's weight returned to (about) zero: unobserved again
                tsdf_volume[index] = 1.0
                weight_volume[index] = 0.0
                for c in range(3):
                    color_volume[index, c] = 0.0
            counts[n] += 1
    return int(counts.sum())
