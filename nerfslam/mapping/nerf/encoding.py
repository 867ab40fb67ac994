"""Spherical-harmonics encoding of view directions (Instant-NGP's colour-network input)."""

from __future__ import annotations

import torch

SH_COEFFICIENTS = {1: 1, 2: 4, 3: 9, 4: 16}
"""Number of coefficients of each supported degree (``degree`` bands ``l = 0 .. degree - 1``)."""


def spherical_harmonics(directions: torch.Tensor, degree: int = 4) -> torch.Tensor:
    """Real spherical harmonics of unit ``directions (..., 3)``: ``(..., degree**2)``.

    Bands ``l = 0 .. degree - 1`` with ``m = -l .. l`` in order, orthonormal on the sphere and with the
    Condon-Shortley phase (the basis of Sloan's "Stupid SH tricks" and Instant-NGP): ``Y_{l,m}`` equals
    ``sqrt(2) Re Y_l^m`` for ``m > 0``, ``sqrt(2) Im Y_l^|m|`` for ``m < 0`` and ``Y_l^0`` for ``m = 0``,
    with ``Y_l^m`` the complex harmonics of colatitude ``acos(z)`` and azimuth ``atan2(y, x)``.

    Example:
        >>> spherical_harmonics(torch.tensor([[0.0, 0.0, 1.0]]), degree=2)
        tensor([[0.2821, 0.0000, 0.4886, 0.0000]])
    """
    if degree not in SH_COEFFICIENTS:
        raise ValueError(f"spherical_harmonics: degree must be one of {sorted(SH_COEFFICIENTS)}, got {degree}")
    x, y, z = directions.unbind(-1)
    out = [torch.full_like(x, 0.28209479177387814)]
    if degree > 1:
        out += [-0.48860251190291987 * y, 0.48860251190291987 * z, -0.48860251190291987 * x]
    if degree > 2:
        xx, yy, zz = x * x, y * y, z * z
        out += [
            1.0925484305920792 * x * y,
            -1.0925484305920792 * y * z,
            0.94617469575755997 * zz - 0.31539156525251999,
            -1.0925484305920792 * x * z,
            0.54627421529603959 * (xx - yy),
        ]
    if degree > 3:
        out += [
            0.59004358992664352 * y * (yy - 3 * xx),
            2.8906114426405538 * x * y * z,
            0.45704579946446572 * y * (1 - 5 * zz),
            0.3731763325901154 * z * (5 * zz - 3),
            0.45704579946446572 * x * (1 - 5 * zz),
            1.4453057213202769 * z * (xx - yy),
            0.59004358992664352 * x * (3 * yy - xx),
        ]
    return torch.stack(out, dim=-1)
