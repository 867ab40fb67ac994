"""Depth maps as colour images, and contact sheets of RGB beside depth."""

from __future__ import annotations

import numpy as np
from matplotlib import colormaps


def colourise_depth(depth: np.ndarray, near: float | None = None, far: float | None = None,
                    colormap: str = "turbo") -> np.ndarray:
    """``depth (H, W)`` metres as ``(H, W, 3)`` float32 colours in [0, 1]; invalid (0/NaN) pixels black.

    ``near``/``far`` default to the 2nd/98th percentiles of the valid depths.
    """
    valid = np.isfinite(depth) & (depth > 0)
    if not valid.any():
        return np.zeros((*depth.shape, 3), np.float32)
    near = float(np.percentile(depth[valid], 2)) if near is None else near
    far = float(np.percentile(depth[valid], 98)) if far is None else far
    scaled = np.clip((np.where(valid, depth, near) - near) / max(far - near, 1e-6), 0, 1)
    colours = colormaps[colormap](scaled)[..., :3].astype(np.float32)
    colours[~valid] = 0
    return colours


def contact_sheet(rgbs: list[np.ndarray], depths: list[np.ndarray | None], columns: int = 2,
                  gap: int = 4) -> np.ndarray:
    """One image of ``N`` frames, each its ``rgb (H, W, 3)`` beside its colour-mapped ``depth (H, W)``
    (black where None), ``columns`` frames per row, all depths on one colour scale: ``(H', W', 3)``."""
    if not rgbs or len(rgbs) != len(depths):
        raise ValueError("contact_sheet needs one depth (or None) per rgb, and at least one frame")
    valid = [d[np.isfinite(d) & (d > 0)] for d in depths if d is not None]
    valid = np.concatenate(valid) if valid else np.empty(0)
    near, far = (np.percentile(valid, [2, 98]) if valid.size else (0.0, 1.0))
    h, w = rgbs[0].shape[:2]
    tiles = [np.concatenate([rgb, np.zeros((h, gap, 3), np.float32),
                             colourise_depth(d, near, far) if d is not None else np.zeros_like(rgb)], axis=1)
             for rgb, d in zip(rgbs, depths)]
    rows = -(-len(tiles) // columns)
    tile_h, tile_w = h + gap, 2 * w + 3 * gap
    sheet = np.ones((rows * tile_h + gap, columns * tile_w + gap, 3), np.float32)
    for n, tile in enumerate(tiles):
        r, c = divmod(n, columns)
        sheet[gap + r * tile_h : gap + r * tile_h + h, gap + c * tile_w : gap + c * tile_w + tile.shape[1]] = tile
    return sheet
