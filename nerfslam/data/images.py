"""Reading, writing and resampling the image files of a dataset (RGB and depth maps).

Reading goes through Pillow, which raises on a truncated file where OpenCV would warn and return
a partly grey image.  Every error names the file and the frame it belongs to.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from nerfslam.data.checks import check_depth
from nerfslam.data.errors import DataError

DEPTH_PNG_MAX = 65535
"""Largest value of a 16-bit depth PNG (0 marks an invalid pixel)."""
DEPTH_EDGE_TOLERANCE = 0.01
"""How far (mean depth x mean inverse depth) may exceed 1 in a footprint still resampled smoothly:
about a 20 % spread of depths, far more than a smooth surface spans within one pixel."""


def _open(path: Path, frame: int) -> Image.Image:
    if not path.is_file():
        raise DataError(f"{path}: frame {frame}: file not found")
    try:
        image = Image.open(path)
        image.load()
    except (OSError, SyntaxError, ValueError) as err:
        raise DataError(f"{path}: frame {frame}: unreadable or truncated image ({err})") from err
    return image


def read_rgb(path: Path, frame: int) -> np.ndarray:
    """The colour image at ``path`` as ``(H, W, 3)`` float32 in [0, 1] (grey and RGBA converted)."""
    image = _open(path, frame)
    if image.mode in ("I;16", "I;16B", "I", "F"):
        raise DataError(f"{path}: frame {frame}: expected an 8-bit colour image, found mode {image.mode}")
    return np.asarray(image.convert("RGB"), dtype=np.float32) / 255.0


def read_depth(path: Path, scale: float, frame: int) -> np.ndarray:
    """The depth map at ``path`` in metres, ``(H, W)`` float32, 0 = invalid.

    A 16-bit PNG holds ``metres * scale``; a ``.npy`` file holds metres as floats (NaN = invalid).
    Non-finite (other than NaN in ``.npy``) or negative values raise :class:`DataError`.
    """
    if path.suffix == ".npy":
        if not path.is_file():
            raise DataError(f"{path}: frame {frame}: file not found")
        try:
            depth = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as err:
            raise DataError(f"{path}: frame {frame}: unreadable or truncated depth file ({err})") from err
        if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
            raise DataError(f"{path}: frame {frame}: expected a 2-D float array, found {depth.dtype} {depth.shape}")
        depth = np.nan_to_num(depth.astype(np.float32), nan=0.0, posinf=np.inf, neginf=-np.inf)
        check_depth(depth, path, frame)
        return depth
    image = _open(path, frame)
    raw = np.asarray(image)
    if raw.ndim != 2 or raw.dtype not in (np.uint16, np.int32):
        raise DataError(
            f"{path}: frame {frame}: expected a single-channel 16-bit depth PNG, found mode {image.mode}"
        )
    if raw.dtype == np.int32 and raw.min() < 0:
        raise DataError(f"{path}: frame {frame}: {int((raw < 0).sum())} negative depth values")
    return (raw.astype(np.float32) / np.float32(scale)).astype(np.float32)


def write_rgb(path: Path, rgb: np.ndarray) -> None:
    """Write ``rgb (H, W, 3)`` float in [0, 1] as an 8-bit PNG or JPEG (by suffix)."""
    data = np.round(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8)
    options = {"quality": 95} if path.suffix.lower() in (".jpg", ".jpeg") else {"compress_level": 4}
    Image.fromarray(data, "RGB").save(path, **options)


def write_depth(path: Path, depth: np.ndarray, scale: float) -> None:
    """Write ``depth (H, W)`` metres as a 16-bit PNG of ``round(depth * scale)``; 0/NaN stay 0.

    Raises ValueError where a depth is negative, infinite or beyond what 16 bits hold at ``scale``.
    """
    depth = np.nan_to_num(np.asarray(depth, dtype=np.float64), nan=0.0)
    if not np.isfinite(depth).all() or (depth < 0).any():
        raise ValueError(f"{path}: depth to write has infinite or negative values")
    raw = np.round(depth * scale)
    if raw.max(initial=0) > DEPTH_PNG_MAX:
        raise ValueError(f"{path}: depth {depth.max():.3f} m exceeds the 16-bit range at scale {scale}")
    Image.fromarray(raw.astype(np.uint16)).save(path, compress_level=4)


def resize_rgb(rgb: np.ndarray, width: int, height: int) -> np.ndarray:
    """Resample ``rgb (H, W, 3)`` to ``(height, width, 3)``: area averaging when shrinking, bilinear
    when enlarging (both corner-aligned, matching :meth:`Intrinsics.scaled`)."""
    h, w = rgb.shape[:2]
    if (w, h) == (width, height):
        return rgb
    shrink = width < w and height < h
    return cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def resize_depth(depth: np.ndarray, width: int, height: int) -> np.ndarray:
    """Resample ``depth (H, W)`` (0 = invalid) to ``(height, width)`` without blending across edges.

    Inverse depth is resampled (area averaging when shrinking, bilinear otherwise, as
    :func:`resize_rgb`): inverse depth is affine in the pixel coordinates on a plane, so planar
    surfaces come out exact.  Where the footprint holds an invalid pixel or straddles a depth edge
    (the mean depth times the mean inverse depth exceeds ``1 + DEPTH_EDGE_TOLERANCE``, which it only
    does where depths differ), the nearest source pixel is taken instead.
    """
    h, w = depth.shape
    if (w, h) == (width, height):
        return depth
    valid = np.isfinite(depth) & (depth > 0)
    z = np.where(valid, depth, 0).astype(np.float32)
    inverse = np.where(valid, 1 / np.where(valid, depth, 1), 0).astype(np.float32)
    interpolation = cv2.INTER_AREA if width < w and height < h else cv2.INTER_LINEAR
    size = (width, height)
    cover = cv2.resize(valid.astype(np.float32), size, interpolation=interpolation)
    mean_z = cv2.resize(z, size, interpolation=interpolation)
    mean_inverse = cv2.resize(inverse, size, interpolation=interpolation)
    smooth = (cover > 0.999) & (mean_z * mean_inverse < 1 + DEPTH_EDGE_TOLERANCE)
    rows = np.minimum(((np.arange(height) + 0.5) * (h / height)).astype(np.int64), h - 1)
    cols = np.minimum(((np.arange(width) + 0.5) * (w / width)).astype(np.int64), w - 1)
    out = depth[rows[:, None], cols[None, :]].astype(np.float32)
    out[smooth] = 1 / mean_inverse[smooth]
    return out
