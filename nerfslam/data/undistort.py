"""Lens distortion taken out of a sequence's images, so that everything downstream is pinhole.

The tracker, the mapper and the evaluation all project with
:class:`~nerfslam.geometry.camera.Intrinsics` alone. A format whose camera is distorted (TUM's fr1
and fr2, a transforms.json written from COLMAP with ``camera_model: OPENCV``) hands
:class:`~nerfslam.data.sequence.Sequence` a :class:`Distortion`, and every frame is resampled once,
as it is read, onto an ideal pinhole camera of the same size: OpenCV's ``getOptimalNewCameraMatrix``
with ``alpha = 0`` (or its fisheye counterpart with ``balance = 0``) chooses one whose pixels see
the source image, zoomed in where needed until every one does, so no black border enters the flow or
the map. Colour is interpolated bilinearly; depth takes the nearest source pixel (a z-depth belongs
to its ray, which undistortion moves but does not change, and blending would invent depths across
edges).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import cv2
import numpy as np

from nerfslam.geometry.camera import Intrinsics

ZOOM_STEP, ZOOM_STEPS = 0.005, 100
"""Focal-length growth per try, and tries, fitting the pinhole camera inside the source image."""
RADTAN_LENGTHS = (4, 5, 8)
"""How many OpenCV radial-tangential coefficients may be given: ``k1 k2 p1 p2 [k3 [k4 k5 k6]]``."""


@dataclasses.dataclass(frozen=True)
class Distortion:
    """A lens model and its coefficients.

    Attributes:
        model: ``radtan``: OpenCV's (and COLMAP's ``OPENCV``/``FULL_OPENCV``) radial-tangential model,
            ``coefficients = (k1, k2, p1, p2[, k3[, k4, k5, k6]])``; ``fisheye``: OpenCV's fisheye
            (COLMAP's ``OPENCV_FISHEYE``), ``coefficients = (k1, k2, k3, k4)``.
        coefficients: as the model says, dimensionless.
    """

    model: Literal["radtan", "fisheye"]
    coefficients: tuple[float, ...]

    def __post_init__(self) -> None:
        lengths = {"radtan": RADTAN_LENGTHS, "fisheye": (4,)}.get(self.model)
        if lengths is None:
            raise ValueError(f"Distortion: unknown model {self.model!r}; radtan or fisheye")
        if len(self.coefficients) not in lengths or not all(np.isfinite(self.coefficients)):
            raise ValueError(f"Distortion: the {self.model} model takes {' or '.join(map(str, lengths))} finite "
                             f"coefficients, got {list(self.coefficients)}")

    @property
    def is_identity(self) -> bool:
        """True when there is nothing to undo: a radial-tangential model with every coefficient zero (a
        fisheye without coefficients is still equidistant, not pinhole)."""
        return self.model == "radtan" and not any(self.coefficients)


class Undistortion:
    """Resamples images of a distorted camera onto the pinhole camera :attr:`intrinsics`.

    Attributes:
        intrinsics: the pinhole camera of the output, the size of the input.
    """

    def __init__(self, distorted: Intrinsics, distortion: Distortion) -> None:
        size = (distorted.width, distorted.height)
        K, D = distorted.K, np.asarray(distortion.coefficients, dtype=np.float64)
        fisheye = distortion.model == "fisheye"
        if fisheye:
            new_K = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(K, D, size, np.eye(3), balance=0.0)
        else:
            new_K, _ = cv2.getOptimalNewCameraMatrix(K, D, size, 0.0, size)
        # Both choices are approximate at the image's edge (the fisheye one by up to a pixel): zoom in
        # until every output pixel's source lies inside the image.
        for _ in range(ZOOM_STEPS):
            self._maps = (cv2.fisheye.initUndistortRectifyMap(K, D, np.eye(3), new_K, size, cv2.CV_32FC1) if fisheye
                          else cv2.initUndistortRectifyMap(K, D, None, new_K, size, cv2.CV_32FC1))
            map_u, map_v = self._maps
            if map_u.min() >= 0 and map_v.min() >= 0 and map_u.max() <= size[0] - 1 and map_v.max() <= size[1] - 1:
                break
            new_K = new_K.copy()
            new_K[0, 0] *= 1.0 + ZOOM_STEP
            new_K[1, 1] *= 1.0 + ZOOM_STEP
        else:
            raise ValueError(f"Undistortion: no pinhole camera of {size[0]}x{size[1]} sees only the image of "
                             f"{distorted} with {distortion}")
        self.intrinsics = Intrinsics(float(new_K[0, 0]), float(new_K[1, 1]), float(new_K[0, 2]), float(new_K[1, 2]),
                                     distorted.width, distorted.height)

    def rgb(self, image: np.ndarray) -> np.ndarray:
        """``image (H, W, 3)`` of the distorted camera -> the same of :attr:`intrinsics` (bilinear)."""
        return cv2.remap(image, *self._maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def depth(self, depth: np.ndarray) -> np.ndarray:
        """``depth (H, W)`` z-depth (0 = invalid) -> the same of :attr:`intrinsics` (nearest pixel)."""
        return cv2.remap(depth, *self._maps, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
