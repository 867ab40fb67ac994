"""Edge-aware smoothing of a keyframe's inverse depths that fills where the flow measured little.

Textureless pixels get flow that DIS interpolated, and a triangulated depth that is mostly the BA's
prior: on the benchmark scenes they are ~60 % of the image and carry most of the depth error.  After
the BA (so that its depth block P stays diagonal), each keyframe's inverse depths ``rho`` with
information ``c = 1 / var(rho)`` (its marginal variances; 0 where unmeasured) are replaced by the
minimiser of the weighted least squares

    sum_i c_i (x_i - rho_i)^2 + lambda sum_(i,j) w_ij (x_i - x_j)^2,

over 4-neighbour pixel pairs, with ``w_ij = exp(-|I_i - I_j|^2 / (2 s^2))`` from the keyframe's
grey levels (so the fill follows the image and stops at its edges) and ``lambda`` the
``smoothness`` times the median information (the same fill whatever the map's scale).  ``s`` is the
median grey-level difference between neighbours (the image's own contrast, not a constant), at
least one 8-bit grey level; the weights stop at ``exp(-20)``, so that every pixel stays linked to a
measurement.  The smoothing reaches every pixel: one at the median information in a flat region
keeps at least ``c_i / (c_i + 4 lambda)`` of its own value, and only pixels well above the median
keep theirs.

``x = A^-1 c rho`` with ``A = diag(c) + lambda L_w`` (``L_w`` the weighted graph Laplacian), so every
``x_i`` is an average of the measurements with weights ``M_ik = (A^-1)_ik c_k >= 0`` summing to one
(``A`` is an M-matrix and ``A 1 = c``).  Its variance is that of the mixture of its sources, as in
:func:`nerfslam.tracking.covariance.upsample_depth`: ``sum_k M_ik var_k + sum_k M_ik (rho_k - x_i)^2``
(the first term bounds the variance whatever the sources' correlation, the second is their spread).
A well-measured pixel keeps its value and variance; a filled one gets at least the variance of the
measurements it averages, plus their disagreement.  The posterior variance of the same least
squares, ``diag(A^-1)``, treats the BA's depths as independent and shrinks with averaging: with
``smoothness`` 10 it put 26-38 % of pixels within one sigma of their error on diorama, office and
kitchen, where the mixture put 64-73 % (a one-off ``experiments/depth_calibration.py`` measurement
of that variant).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse
import scipy.sparse.linalg


def fill_inverse_depth(
    inv_depth: np.ndarray, variance: np.ndarray, grey: np.ndarray, smoothness: float
) -> tuple[np.ndarray, np.ndarray]:
    """The fill of the module docstring for one keyframe.

    Args:
        inv_depth: ``(h, w)`` inverse depths ``rho`` (map units^-1).
        variance: ``(h, w)`` their variances; unmeasured where not finite or not positive.
        grey: ``(h, w)`` grey levels of the keyframe at the same resolution, in [0, 1].
        smoothness: ``lambda`` over the median information (dimensionless, > 0).

    Returns:
        ``(inv_depth, variance)``, ``(h, w)`` float64 each; inf variance (and the input value) where
        no measurement reaches a pixel (every measurement missing).
    """
    if not smoothness > 0:
        raise ValueError(f"fill_inverse_depth: smoothness must be positive, got {smoothness!r}")
    h, w = inv_depth.shape
    n = h * w
    measured = (np.isfinite(variance) & (variance > 0)).ravel()
    info = np.zeros(n)
    info[measured] = 1.0 / variance.ravel()[measured]
    if not measured.any():
        return inv_depth.astype(np.float64), np.full((h, w), np.inf)
    rho = np.where(measured, inv_depth.ravel(), 0.0).astype(np.float64)
    index = np.arange(n).reshape(h, w)
    a = np.r_[index[:, :-1].ravel(), index[:-1].ravel()]  # 4-neighbour pairs (a, b): right, then down
    b = np.r_[index[:, 1:].ravel(), index[1:].ravel()]
    g = grey.astype(np.float64).ravel()
    difference = (g[a] - g[b]) ** 2
    contrast = max(float(np.median(np.sqrt(difference))), 1.0 / 255.0)
    weight = smoothness * float(np.median(info[measured])) * np.exp(-np.minimum(difference / (2.0 * contrast**2), 20.0))
    laplacian = scipy.sparse.coo_matrix(
        (np.concatenate([weight, weight, -weight, -weight]), (np.concatenate([a, b, a, b]), np.concatenate([a, b, b, a]))),
        shape=(n, n),
    )
    system = (laplacian + scipy.sparse.diags(info)).tocsc()
    factor = scipy.sparse.linalg.splu(system, permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True})
    # x = A^-1 c rho;  sum_k M_ik var_k = sum over measured k of (A^-1)_ik;  sum_k M_ik rho_k^2 - x_i^2.
    value, source_variance, second_moment = factor.solve(np.stack([info * rho, measured.astype(np.float64), info * rho**2], 1)).T
    mixture = source_variance + np.clip(second_moment - value**2, 0.0, None)
    return value.reshape(h, w), mixture.reshape(h, w)
