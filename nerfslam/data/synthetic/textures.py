"""Textures for the synthetic scenes and their filtered lookup.

Natural images come from scikit-image's bundled data (no download); grey ones are tinted.  Weakly
textured "paint" is a flat colour with a faint smooth noise, so that photometric trackers have
little to hold on to there.  Lookup is trilinear over a mip pyramid (mirrored repeat), all textures
packed in one flat atlas so that a whole frame's hits are shaded in one vectorised pass.
"""

from __future__ import annotations

import dataclasses
import functools

import cv2
import numpy as np

MAX_TEXTURE_SIZE = 512
"""Longest side a natural image is reduced to before building its mip pyramid."""

NATURAL_IMAGES = {
    # name: tint applied to grey images (None: the image is in colour)
    "astronaut": None,
    "chelsea": None,
    "coffee": None,
    "rocket": None,
    "cat": None,
    "hubble_deep_field": None,
    "immunohistochemistry": None,
    "colorwheel": None,
    "retina": None,
    "stereo_motorcycle": None,
    "brick": (0.78, 0.45, 0.36),
    "grass": (0.45, 0.68, 0.32),
    "gravel": (0.72, 0.66, 0.58),
    "camera": (0.85, 0.85, 0.9),
    "moon": (0.8, 0.78, 0.7),
    "page": (0.95, 0.92, 0.82),
    "text": (0.9, 0.93, 0.95),
    "clock": (0.85, 0.8, 0.7),
    "coins": (0.8, 0.72, 0.5),
    "cell": (0.7, 0.8, 0.9),
    "checkerboard": (0.9, 0.85, 0.8),
    "microaneurysms": (0.9, 0.7, 0.6),
}
"""The scikit-image images used as textures (all bundled with the package)."""


@functools.lru_cache(maxsize=None)
def natural_image(name: str) -> np.ndarray:
    """scikit-image's image ``name`` as ``(H, W, 3)`` float32 in [0, 1], longest side at most
    :data:`MAX_TEXTURE_SIZE` (grey images tinted, alpha dropped)."""
    import skimage.data

    if name not in NATURAL_IMAGES:
        raise KeyError(f"unknown texture {name!r}; known: {', '.join(sorted(NATURAL_IMAGES))}")
    image = getattr(skimage.data, name)()
    if isinstance(image, tuple):  # stereo pairs: the left view
        image = image[0]
    image = np.asarray(image, dtype=np.float32) / 255.0
    if image.ndim == 2:
        image = image[..., None] * np.asarray(NATURAL_IMAGES[name], dtype=np.float32)
    image = np.ascontiguousarray(image[..., :3])
    scale = MAX_TEXTURE_SIZE / max(image.shape[:2])
    if scale < 1:
        size = (round(image.shape[1] * scale), round(image.shape[0] * scale))
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    return image


def paint(colour: tuple[float, float, float], rng: np.random.Generator, contrast: float = 0.04, size: int = 64) -> np.ndarray:
    """A weakly textured ``(size, size, 3)`` float32 image: ``colour`` times ``1 + contrast * noise``
    with smooth (blurred) noise of unit spread."""
    noise = cv2.GaussianBlur(rng.standard_normal((size, size)).astype(np.float32), (0, 0), size / 12,
                             borderType=cv2.BORDER_REFLECT)
    noise /= max(float(noise.std()), 1e-6)
    return np.clip(np.asarray(colour, np.float32) * (1 + contrast * noise[..., None]), 0, 1).astype(np.float32)


def mip_pyramid(image: np.ndarray) -> list[np.ndarray]:
    """``image (H, W, 3)`` and its successive halvings (area averaged) down to a side of 4."""
    levels = [image]
    while min(levels[-1].shape[:2]) >= 8:
        h, w = levels[-1].shape[:2]
        levels.append(cv2.resize(levels[-1], (w // 2, h // 2), interpolation=cv2.INTER_AREA))
    return levels


@dataclasses.dataclass
class TextureAtlas:
    """Mip pyramids of ``M`` textures packed in one flat array, for vectorised lookup.

    Attributes:
        texels: ``(T, 3)`` float32, every level of every texture, row-major.
        offsets: ``(M, L)`` int64 first texel of each level (levels past a texture's last repeat it).
        widths, heights: ``(M, L)`` int64 size of each level.
        levels: ``(M,)`` number of levels of each texture.
    """

    texels: np.ndarray
    offsets: np.ndarray
    widths: np.ndarray
    heights: np.ndarray
    levels: np.ndarray

    @classmethod
    def build(cls, images: list[np.ndarray]) -> "TextureAtlas":
        pyramids = [mip_pyramid(np.ascontiguousarray(image, dtype=np.float32)) for image in images]
        depth = max(len(p) for p in pyramids)
        offsets = np.zeros((len(images), depth), np.int64)
        widths = np.zeros((len(images), depth), np.int64)
        heights = np.zeros((len(images), depth), np.int64)
        chunks, start = [], 0
        for m, pyramid in enumerate(pyramids):
            for level in range(depth):
                image = pyramid[min(level, len(pyramid) - 1)]
                if level < len(pyramid):
                    chunks.append(image.reshape(-1, 3))
                    offsets[m, level] = start
                    start += image.shape[0] * image.shape[1]
                else:
                    offsets[m, level] = offsets[m, level - 1]
                heights[m, level], widths[m, level] = image.shape[:2]
        return cls(np.concatenate(chunks), offsets, widths, heights, np.array([len(p) for p in pyramids]))

    def sample(self, texture: np.ndarray, u: np.ndarray, v: np.ndarray, lod: np.ndarray) -> np.ndarray:
        """Trilinear lookup with mirrored repeat.

        Args:
            texture: ``(N,)`` texture index of each sample.
            u, v: ``(N,)`` texel coordinates at level 0 (u along a row, v down the columns).
            lod: ``(N,)`` level of detail, log2 of texels per sample footprint (clamped to the pyramid).

        Returns:
            ``(N, 3)`` float32 colours.
        """
        lod = np.clip(lod, 0.0, self.levels[texture] - 1.0)
        base = lod.astype(np.int64)
        frac = (lod - base).astype(np.float32)[:, None]
        top = self.offsets.shape[1] - 1
        key = texture * self.offsets.shape[1]
        u0, v0 = u / self.widths[texture, 0], v / self.heights[texture, 0]  # in texture widths
        colour = self._bilinear(key + base, u0, v0)
        blend = np.flatnonzero(frac[:, 0] > 0)  # magnified or at the coarsest level: one level is enough
        coarse = self._bilinear(key[blend] + np.minimum(base[blend] + 1, top), u0[blend], v0[blend])
        colour[blend] += frac[blend] * (coarse - colour[blend])
        return colour

    def _bilinear(self, key: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Bilinear lookup at ``u, v (N,)`` (in texture widths/heights) in level ``key (N,)`` (flat
        texture * levels + level)."""
        w, h = self.widths.ravel()[key], self.heights.ravel()[key]
        x, y = u * w - 0.5, v * h - 0.5
        x0, y0 = np.floor(x), np.floor(y)
        fx, fy = (x - x0).astype(np.float32)[:, None], (y - y0).astype(np.float32)[:, None]
        x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
        xa, xb = _mirror(x0, w), _mirror(x0 + 1, w)
        rows = self.offsets.ravel()[key] + _mirror(y0, h) * w
        below = self.offsets.ravel()[key] + _mirror(y0 + 1, h) * w
        t = self.texels
        top = t[rows + xa] * (1 - fx) + t[rows + xb] * fx
        bottom = t[below + xa] * (1 - fx) + t[below + xb] * fx
        return top + fy * (bottom - top)


def _mirror(i: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Index ``i`` folded into ``[0, n)`` by mirrored repeat (..., 1, 0, 0, 1, ..., n-1, n-1, ...)."""
    m = np.mod(i, 2 * n)
    return np.minimum(m, 2 * n - 1 - m)
