"""Dense optical flow between keyframes, with per-pixel confidence, at the BA resolution.

The classical stand-in for DROID-SLAM's learned flow: OpenCV's DIS estimator on grey images (at most
``max_width`` wide), then averaged onto the BA grid with the confidences as weights.  Confidence is
the product of

- forward-backward consistency, ``exp(-|f_ab(x) + f_ba(x + f_ab(x))|^2 / (2 sigma^2))``: occluded or
  mismatched pixels do not map back to where they came from;
- local texture, ``g / (g + tau^2)`` with ``g`` twice the smaller eigenvalue of the box-filtered
  structure tensor: flow in untextured regions is interpolated by DIS, not measured, and along a
  straight edge only its component across the edge is;
- a zero where the target leaves the image.

Any object with the :class:`FlowEstimator` methods (e.g. a RAFT-style network) can replace it.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol

import cv2
import numpy as np

_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


@dataclasses.dataclass
class FlowConfig:
    """The DIS flow frontend."""

    preset: str = "medium"
    """DIS preset: ``ultrafast``, ``fast`` or ``medium``."""
    finest_scale: int = 0
    """Finest pyramid level DIS refines for the BA's flow pairs (0 = full resolution); -1 keeps the
    preset's (``medium``: 1, half resolution).  The per-frame keyframe test, which needs only the
    mean flow, always keeps the preset's.  At 0, with ``tracker.init_estimator: lmeds`` (which the
    more precise flow needs at the start), ``experiments/depth_calibration.py conf/slam.yaml``
    (one thread) had a lower ATE on all ten benchmark scenes and the TUM clip (gallery 3.39 ->
    1.41, library 1.54 -> 0.70, studio 2.74 -> 1.73, diorama 0.54 -> 0.20 cm; TUM 0.88 -> 0.70)
    and a lower mean depth error on all eleven (lounge 42.7 -> 20.2, library 16.5 -> 8.3, gallery
    22.8 -> 14.9 cm; kitchen 20.0 -> 19.9); on diorama a NeRF (350 steps) on its depths reached
    9.50 cm Depth L1 weighted and 10.63 raw (11.27 and 11.59 before).  It costs tracking speed:
    diorama 8.2-8.7 frames/s against 10.0-12.0 on one core, TUM 12.7 against 20.1 (a full-resolution
    DIS call takes 4x the half-resolution one).  -1 is what the runs before it computed."""
    max_width: int = 320
    """Images wider than this are downscaled before the flow is computed (:func:`flow_size`); the
    dense BA tracker counts a frame at most twice that size (``ba_downsample``), so that its cost and its
    keyframe spacing stop growing with the camera's resolution."""
    fb_sigma_px: float = 0.5
    """Forward-backward error (flow-resolution pixels) at which the confidence falls to exp(-1/2)."""
    texture_tau: float = 0.12
    """Gradient magnitude (intensity per pixel, intensities in [0, 1]) in the weaker of the structure
    tensor's two directions at which the texture confidence is one half."""

    def __post_init__(self) -> None:
        if self.preset not in _PRESETS:
            raise ValueError(f"tracker.flow.preset: unknown DIS preset {self.preset!r}; choose from {', '.join(_PRESETS)}")
        if self.max_width < 16:
            raise ValueError(f"tracker.flow.max_width must be at least 16, got {self.max_width}")


@dataclasses.dataclass
class FlowImage:
    """An image prepared once for every pair it takes part in.

    Attributes:
        gray: ``(h, w)`` uint8 at flow resolution.
        texture: ``(h, w)`` float32 texture confidence in [0, 1].
    """

    gray: np.ndarray
    texture: np.ndarray


@dataclasses.dataclass
class FlowPair:
    """Flow both ways between keyframes ``a`` and ``b`` on the ``H x W`` BA grid.

    Attributes:
        flow_ab: ``(H, W, 2)`` float32 displacement ``(du, dv)`` of each pixel of ``a`` in BA pixels.
        flow_ba: ``(H, W, 2)`` the same from ``b`` to ``a``.
        conf_ab: ``(H, W)`` float32 confidence of ``flow_ab`` in [0, 1].
        conf_ba: ``(H, W)`` confidence of ``flow_ba``.
    """

    flow_ab: np.ndarray
    flow_ba: np.ndarray
    conf_ab: np.ndarray
    conf_ba: np.ndarray

    def consistent_share(self) -> float:
        """The share of ``a``'s pixels whose flow passes the forward-backward check (confidence
        above 0): low where DIS has lost track."""
        return float((self.conf_ab > 0).mean())


class FlowEstimator(Protocol):
    """What the dense BA tracker needs from a flow frontend."""

    def prepare(self, rgb: np.ndarray) -> FlowImage:
        """``rgb (H_img, W_img, 3)`` float32 in [0, 1] -> an image ready for :meth:`pair`."""

    def forward(self, a: FlowImage, b: FlowImage) -> np.ndarray:
        """Flow ``(H, W, 2)`` from ``a`` to ``b`` on the BA grid, no confidence (keyframe test)."""

    def pair(self, a: FlowImage, b: FlowImage, initial_ab: np.ndarray | None = None,
             initial_ba: np.ndarray | None = None) -> FlowPair:
        """Flow both ways with confidences on the BA grid, each direction refined from an initial
        ``(H, W, 2)`` BA-grid flow where one is given (a prediction from the poses and depths)."""


def forward_backward_error(flow_ab: np.ndarray, flow_ba: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``|f_ab(x) + f_ba(x + f_ab(x))|`` per pixel of ``a``, and whether ``x + f_ab(x)`` is inside.

    Args:
        flow_ab: ``(H, W, 2)`` flow from ``a`` to ``b``.
        flow_ba: ``(H, W, 2)`` flow from ``b`` to ``a``.

    Returns:
        ``error (H, W)`` in pixels and ``inside (H, W)`` bool.
    """
    h, w = flow_ab.shape[:2]
    grid_u, grid_v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    map_u = grid_u + flow_ab[..., 0]
    map_v = grid_v + flow_ab[..., 1]
    back = cv2.remap(flow_ba, map_u, map_v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    inside = (map_u >= 0) & (map_u <= w - 1) & (map_v >= 0) & (map_v <= h - 1)
    return np.linalg.norm(flow_ab + back, axis=-1), inside


def texture_confidence(gray: np.ndarray, tau: float) -> np.ndarray:
    """``g / (g + tau^2)`` with ``g`` twice the smaller eigenvalue of the 5x5 box-filtered structure
    tensor of ``gray (H, W)`` uint8 (Sobel gradients, intensities scaled to [0, 1]); ``(H, W)``
    float32.  The smaller eigenvalue, not the gradient energy: along a straight edge only the flow
    across it is measured (the aperture problem), so an edge is as unreliable as a flat region."""
    image = gray.astype(np.float32) / 255.0
    gx = cv2.Sobel(image, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(image, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    jxx, jyy, jxy = (cv2.blur(g, (5, 5)) for g in (gx * gx, gy * gy, gx * gy))
    energy = np.maximum(jxx + jyy - np.sqrt((jxx - jyy) ** 2 + 4.0 * jxy * jxy), 0.0)
    return energy / (energy + tau * tau)


def flow_size(width: int, height: int, max_width: int) -> tuple[int, int]:
    """``(width, height)`` of the images the flow is computed on, for ``width x height`` frames:
    the frames' own size, or at most ``max_width`` wide with the aspect ratio kept."""
    if width <= max_width:
        return width, height
    return max_width, max(1, round(height * max_width / width))


def _resized(field: np.ndarray, size: tuple[int, int], vector: bool, interpolation: int) -> np.ndarray:
    """``field (h, w[, 2])`` resampled to ``size = (width, height)``, float32; a flow field's vectors
    (``vector``) also scaled to the new pixels."""
    h, w = field.shape[:2]
    out = cv2.resize(field, size, interpolation=interpolation)
    if vector:
        out = out * np.array([size[0] / w, size[1] / h], dtype=np.float32)
    return out.astype(np.float32)


class DISFlow:
    """OpenCV DIS optical flow resampled to a ``ba_width x ba_height`` grid (see module docstring)."""

    def __init__(self, config: FlowConfig, ba_width: int, ba_height: int) -> None:
        self.config = config
        self.ba_size = (ba_width, ba_height)
        # The keyframe test only needs the mean flow: the preset's own finest level serves it.
        self._dis_test = self._dis = cv2.DISOpticalFlow_create(_PRESETS[config.preset])
        if config.finest_scale >= 0:
            self._dis = cv2.DISOpticalFlow_create(_PRESETS[config.preset])
            self._dis.setFinestScale(config.finest_scale)

    def prepare(self, rgb: np.ndarray) -> FlowImage:
        if rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(f"DISFlow.prepare: expected an (H, W, 3) image, got shape {rgb.shape}")
        gray = cv2.cvtColor(np.clip(rgb * 255.0 + 0.5, 0, 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
        size = flow_size(gray.shape[1], gray.shape[0], self.config.max_width)
        if size != gray.shape[::-1]:
            gray = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
        return FlowImage(gray, texture_confidence(gray, self.config.texture_tau))

    def _raw(self, a: FlowImage, b: FlowImage, initial: np.ndarray | None = None) -> np.ndarray:
        """DIS flow from ``a`` to ``b`` at flow resolution, refined from ``initial`` (BA grid) if given."""
        if initial is not None:
            initial = _resized(initial, a.gray.shape[::-1], vector=True, interpolation=cv2.INTER_LINEAR)
        return self._dis.calc(a.gray, b.gray, initial)

    def _to_ba(self, field: np.ndarray, vector: bool) -> np.ndarray:
        """Area-average a flow-resolution ``field`` onto the BA grid (flow vectors also rescaled)."""
        return _resized(field, self.ba_size, vector, cv2.INTER_AREA)

    def forward(self, a: FlowImage, b: FlowImage) -> np.ndarray:
        return self._to_ba(self._dis_test.calc(a.gray, b.gray, None), vector=True)

    def pair(self, a: FlowImage, b: FlowImage, initial_ab: np.ndarray | None = None,
             initial_ba: np.ndarray | None = None) -> FlowPair:
        flow_ab, flow_ba = self._raw(a, b, initial_ab), self._raw(b, a, initial_ba)
        sigma2 = 2.0 * self.config.fb_sigma_px**2
        confidences = []
        for fwd, bwd, source in ((flow_ab, flow_ba, a), (flow_ba, flow_ab, b)):
            error, inside = forward_backward_error(fwd, bwd)
            confidences.append(np.exp(-(error**2) / sigma2) * source.texture * inside)
        (flow_ab, conf_ab), (flow_ba, conf_ba) = (
            self._confident_to_ba(flow, conf) for flow, conf in zip((flow_ab, flow_ba), confidences)
        )
        return FlowPair(flow_ab, flow_ba, conf_ab, conf_ba)

    def _confident_to_ba(self, flow: np.ndarray, conf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flow ``(h, w, 2)`` and its confidence ``(h, w)`` at flow resolution onto the BA grid: the
        confidence area-averaged, the flow averaged with the confidences as weights (a BA pixel
        straddling an occlusion or an untextured patch takes the flow of its reliable part); the plain
        average where no part is reliable (its confidence is zero anyway)."""
        conf = conf.astype(np.float32)
        mean_conf = self._to_ba(conf, vector=False)
        weighted = self._to_ba(flow * conf[..., None], vector=True)
        ok = mean_conf > 1e-6
        plain = self._to_ba(flow, vector=True)
        mean_flow = np.where(ok[..., None], weighted / np.where(ok, mean_conf, 1.0)[..., None], plain)
        return mean_flow, mean_conf
