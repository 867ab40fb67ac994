"""Distance from points to their nearest candidate triangle (numba): the inner loop of
:func:`nerfslam.eval.mesh_metrics.surface_distances`.

The closest point on a triangle is found by the region tests of Ericson, *Real-Time Collision
Detection* (2004), Sec. 5.1.5: a vertex, an edge or the interior, decided by barycentric signs.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, fastmath=False, inline="always")
def _dot(x0: float, x1: float, x2: float, y0: float, y1: float, y2: float) -> float:
    return x0 * y0 + x1 * y1 + x2 * y2


@numba.njit(cache=True, fastmath=False)
def _squared_distance(p: np.ndarray, t: np.ndarray) -> float:
    """Squared distance from ``p (3,)`` to the triangle ``t (3, 3)`` (scalars only: no temporaries)."""
    ax, ay, az = t[0, 0], t[0, 1], t[0, 2]
    abx, aby, abz = t[1, 0] - ax, t[1, 1] - ay, t[1, 2] - az
    acx, acy, acz = t[2, 0] - ax, t[2, 1] - ay, t[2, 2] - az
    apx, apy, apz = p[0] - ax, p[1] - ay, p[2] - az
    d1, d2 = _dot(abx, aby, abz, apx, apy, apz), _dot(acx, acy, acz, apx, apy, apz)
    d3 = d1 - _dot(abx, aby, abz, abx, aby, abz)  # ab . (p - b)
    d4 = d2 - _dot(acx, acy, acz, abx, aby, abz)  # ac . (p - b)
    d5 = d1 - _dot(abx, aby, abz, acx, acy, acz)  # ab . (p - c)
    d6 = d2 - _dot(acx, acy, acz, acx, acy, acz)  # ac . (p - c)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    if d1 <= 0.0 and d2 <= 0.0:  # vertex a
        s, u = 0.0, 0.0
    elif d3 >= 0.0 and d4 <= d3:  # vertex b
        s, u = 1.0, 0.0
    elif d6 >= 0.0 and d5 <= d6:  # vertex c
        s, u = 0.0, 1.0
    elif vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:  # edge ab
        s, u = d1 / (d1 - d3), 0.0
    elif vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:  # edge ac
        s, u = 0.0, d2 / (d2 - d6)
    elif va <= 0.0 and d4 - d3 >= 0.0 and d5 - d6 >= 0.0:  # edge bc
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        s, u = 1.0 - w, w
    elif va + vb + vc > 0.0:  # interior
        s, u = vb / (va + vb + vc), vc / (va + vb + vc)
    else:  # a degenerate (zero-area) triangle whose regions all failed: its nearest vertex
        s, u = 0.0, 0.0
    rx, ry, rz = apx - s * abx - u * acx, apy - s * aby - u * acy, apz - s * abz - u * acz
    return _dot(rx, ry, rz, rx, ry, rz)


# Serial: a few tens of ms for 10^6 pairs, and a cached parallel kernel once failed to load
# ("_numba_unpickle returned a result with an exception set") after a process was killed mid-write.
@numba.njit(cache=True, fastmath=False)
def nearest_candidate_distance(points: np.ndarray, triangles: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """``(N,)`` distance from each of ``points (N, 3)`` to the nearest of its candidate triangles
    ``triangles[candidates[n]]`` (``triangles (F, 3, 3)`` float64, ``candidates (N, k)`` int64)."""
    out = np.empty(points.shape[0])
    for n in range(points.shape[0]):
        best = np.inf
        for j in range(candidates.shape[1]):
            best = min(best, _squared_distance(points[n], triangles[candidates[n, j]]))
        out[n] = np.sqrt(best)
    return out
