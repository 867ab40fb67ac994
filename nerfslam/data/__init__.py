"""Frames and sequences, the dataset formats and the synthetic benchmark.

``from nerfslam.data import Frame, Sequence, GroundTruth, DatasetConfig, DataError``; the names are
imported on first use (``Frame`` is the contract's, :mod:`nerfslam.interfaces`).
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "Frame": "nerfslam.interfaces",
    "Sequence": "nerfslam.data.sequence",
    "GroundTruth": "nerfslam.data.sequence",
    "DatasetConfig": "nerfslam.data.sequence",
    "DataError": "nerfslam.data.errors",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'nerfslam.data' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)
