"""The oracle tracker: keyframes, poses and depths from ground truth, optionally with controlled noise.

For ablations that must not depend on a real tracker's failures: ``poses: gt | noisy`` and
``depth: none | gt | noisy``, all seeded.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Literal

import numpy as np
import torch
from scipy import ndimage

from nerfslam.config.errors import ConfigError
from nerfslam.config.registry import ComponentConfig, register
from nerfslam.geometry.camera import Intrinsics
from nerfslam.geometry.lie import se3_exp
from nerfslam.interfaces import Frame, KeyframePacket
from nerfslam.tracking.keyframing import KeyframeSelector, induced_flow, mean_flow_magnitude
from nerfslam.tracking.window import ActiveWindow, WindowKeyframe

_POSE_STREAM, _DEPTH_STREAM = 1, 2
"""Random streams, so that a keyframe's pose noise does not depend on whether depth noise is drawn."""


@dataclasses.dataclass
class OracleTrackerConfig(ComponentConfig):
    """Oracle tracker: ground-truth keyframes, poses and depths, optionally perturbed."""

    name: str = "oracle"
    """Registered name."""
    poses: Literal["gt", "noisy"] = "gt"
    """Keyframe poses: ``gt`` exact (zero covariance), ``noisy`` with per-keyframe left perturbations."""
    rotation_noise_deg: float = 1.0
    """Standard deviation of each rotation component of the pose noise, degrees (``poses: noisy``)."""
    translation_noise_m: float = 0.02
    """Standard deviation of each translation component of the pose noise, metres (``poses: noisy``)."""
    depth: Literal["none", "gt", "noisy"] = "gt"
    """Keyframe depths: ``none`` (packets carry no depth), ``gt`` exact, ``noisy`` (see OracleTracker)."""
    gt_depth_std_m: float = 0.001
    """Standard deviation reported for exact depth (``depth: gt``), so that weights stay finite."""
    depth_noise_floor_m: float = 0.005
    """Depth-independent part of the inlier depth noise std, metres."""
    depth_noise_quadratic: float = 0.005
    """Growth of the inlier depth noise std with depth squared, 1/metres (triangulation: z^2 / (f b))."""
    texture_gain: float = 2.0
    """Extra inlier noise in textureless regions: the std is multiplied by up to ``1 + texture_gain``."""
    texture_gradient: float = 0.02
    """Image-gradient magnitude (intensity per pixel) at which the textureless factor has decayed to 1/e."""
    texture_window_px: float = 2.0
    """Gaussian std (pixels) of the neighbourhood over which the gradient magnitude is averaged."""
    edge_gain: float = 3.0
    """Extra inlier noise near depth discontinuities (occlusion boundaries, where flow is ambiguous):
    the std is multiplied by ``1 + edge_gain`` there."""
    edge_width_px: int = 2
    """Pixels within this distance of a depth discontinuity count as near it."""
    edge_jump: float = 0.1
    """A relative depth change between neighbouring pixels above this is a discontinuity."""
    noise_correlation_px: float = 2.0
    """Gaussian std (pixels) of the spatial correlation of the inlier noise (0 = independent pixels)."""
    outlier_fraction: float = 0.05
    """Fraction of valid pixels replaced by gross outliers."""
    outlier_max_ratio: float = 2.0
    """Outlier depths are the true depth times or divided by a factor between 1.25 and this."""
    outlier_flagged_fraction: float = 0.7
    """``variance: exact_error``: fraction of outliers whose reported variance includes their actual
    error; the others are reported with the ordinary inlier variance."""
    variance: Literal["model", "exact_error"] = "model"
    """Reported depth variance: ``model``, what an estimator of this noise could know, the noise
    model's own variance at the pixel (inlier ``sigma^2`` plus the outliers' share,
    ``outlier_fraction * E[outlier error^2]``), independent of the drawn noise; ``exact_error``, the
    former behaviour and an upper bound on what weighting can gain: flagged outliers report
    ``sigma^2 + error^2``, reading the error that was drawn."""
    flow_threshold_px: float = 2.5
    """A frame becomes a keyframe when its mean flow from the last keyframe exceeds this, in pixels
    of the image downsampled by ``flow_downsample``."""
    flow_downsample: float = 4.0
    """Flow is measured at 1/this of the image resolution, as the dense BA tracker measures it on its
    BA grid (``ba_downsample``; DROID-SLAM measures at 1/8), so both trackers keyframe alike on frames
    320 to 640 wide.  The dense tracker's grid stops growing at 640 (twice its flow's ``max_width``)
    and shrinking below 320 (``ba_min_width``): on wider frames multiply this by width / 640, on
    narrower ones divide it by 320 / width, for the same keyframes."""
    window: int = 8
    """Keyframes in the active window, all sent in every packet."""
    seed: int | None = None
    """Seed of the noise; None = the run's seed."""

    def __post_init__(self) -> None:
        _check_config(self)


class PoseNoise:
    """Left perturbations ``T = exp(xi) T_gt`` with ``xi = (omega, v) ~ N(0, diag(s_r^2 I, s_t^2 I))``."""

    def __init__(self, rotation_std_rad: float, translation_std_m: float) -> None:
        self.stds = np.array([rotation_std_rad] * 3 + [translation_std_m] * 3)

    @property
    def covariance(self) -> np.ndarray:
        """``(6, 6)`` covariance of ``xi``, (rotation, translation) order."""
        return np.diag(self.stds**2)

    def perturb(self, pose: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """``pose (4, 4)`` perturbed: ``(noisy pose (4, 4), xi (6,))``, float64."""
        xi = rng.standard_normal(6) * self.stds
        return se3_exp(torch.from_numpy(xi)).numpy() @ pose, xi


@dataclasses.dataclass
class NoisyDepth:
    """A noisy depth map drawn by :class:`DepthNoise`, all ``(H, W)``.

    Attributes:
        depth: float32, 0 where invalid (no ground truth, or a non-positive draw).
        variance: float32 reported variance, inf where invalid.
        sigma: float64 inlier noise std the pixel's noise was drawn with.
        outlier: bool, pixels replaced by a gross outlier.
        flagged: bool, outliers reported with a variance that includes their error.
    """

    depth: np.ndarray
    variance: np.ndarray
    sigma: np.ndarray
    outlier: np.ndarray
    flagged: np.ndarray


class DepthNoise:
    """Heteroscedastic depth noise with gross outliers, mimicking dense monocular SLAM depth.

    See :class:`OracleTracker` for the model; parameters as in :class:`OracleTrackerConfig`.
    """

    def __init__(self, config: OracleTrackerConfig) -> None:
        self.config = config

    def sigma(self, depth: np.ndarray, image: np.ndarray) -> np.ndarray:
        """Inlier noise std ``(H, W)`` for ``depth (H, W)`` and ``image (H, W, 3)``."""
        c = self.config
        gray = np.asarray(image, np.float64).mean(axis=-1)
        # Sobel / 8 is the central-difference gradient in intensity per pixel.
        gradient = np.hypot(ndimage.sobel(gray, axis=1), ndimage.sobel(gray, axis=0)) / 8.0
        if c.texture_window_px > 0:
            gradient = ndimage.gaussian_filter(gradient, c.texture_window_px)
        textureless = np.exp(-gradient / c.texture_gradient)
        sigma = (c.depth_noise_floor_m + c.depth_noise_quadratic * depth**2) * (1.0 + c.texture_gain * textureless)
        return sigma * (1.0 + c.edge_gain * self.near_edges(depth))

    def near_edges(self, depth: np.ndarray) -> np.ndarray:
        """Pixels ``(H, W)`` bool within ``edge_width_px`` of a depth discontinuity of ``depth (H, W)``
        (invalid pixels, depth 0, border on a discontinuity)."""
        log_depth = np.log(np.maximum(depth, 1e-6))
        threshold = math.log1p(self.config.edge_jump)
        jump = np.zeros(depth.shape, dtype=bool)
        rows = np.abs(np.diff(log_depth, axis=0)) > threshold
        jump[1:] |= rows
        jump[:-1] |= rows
        cols = np.abs(np.diff(log_depth, axis=1)) > threshold
        jump[:, 1:] |= cols
        jump[:, :-1] |= cols
        width = self.config.edge_width_px
        if width <= 0 or not jump.any():
            return jump
        return ndimage.binary_dilation(jump, iterations=width)

    def unit_noise(self, shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
        """Zero-mean, unit-variance Gaussian field ``shape``, correlated over ``noise_correlation_px``."""
        white = rng.standard_normal(shape)
        s = self.config.noise_correlation_px
        if s <= 0:
            return white
        # Dividing by the kernel's L2 norm restores unit variance (exactly, away from the borders).
        impulse = np.zeros((int(8 * s) + 1,) * 2)
        impulse[impulse.shape[0] // 2, impulse.shape[1] // 2] = 1.0
        kernel_norm = np.sqrt((ndimage.gaussian_filter(impulse, s) ** 2).sum())
        return ndimage.gaussian_filter(white, s) / kernel_norm

    def sample(self, depth: np.ndarray, image: np.ndarray, rng: np.random.Generator) -> NoisyDepth:
        """Noisy version of ground-truth ``depth (H, W)`` (0/NaN invalid) seen in ``image (H, W, 3)``."""
        c = self.config
        depth = np.nan_to_num(np.asarray(depth, np.float64), nan=0.0)
        valid = depth > 0
        sigma = self.sigma(depth, image)
        noisy = depth + sigma * self.unit_noise(depth.shape, rng)
        outlier = valid & (rng.random(depth.shape) < c.outlier_fraction)
        log_ratio = rng.uniform(math.log(1.25), math.log(c.outlier_max_ratio), depth.shape)
        sign = np.where(rng.random(depth.shape) < 0.5, -1.0, 1.0)
        noisy = np.where(outlier, depth * np.exp(sign * log_ratio), noisy)
        flagged = outlier & (rng.random(depth.shape) < c.outlier_flagged_fraction)
        if c.variance == "exact_error":
            variance = sigma**2 + np.where(flagged, (noisy - depth) ** 2, 0.0)
        else:
            variance = sigma**2 + c.outlier_fraction * outlier_relative_error_moment(c.outlier_max_ratio) * depth**2
        valid &= noisy > 0
        return NoisyDepth(
            depth=np.where(valid, noisy, 0.0).astype(np.float32),
            variance=np.where(valid, variance, np.inf).astype(np.float32),
            sigma=sigma,
            outlier=outlier & valid,
            flagged=flagged & valid,
        )


def outlier_relative_error_moment(max_ratio: float) -> float:
    """``E[(d_out / d - 1)^2]`` of the outlier model: ``d_out = d * exp(+-u)``, ``u ~ U(log 1.25,
    log max_ratio)``, either sign with probability 1/2."""
    a, b = math.log(1.25), math.log(max_ratio)

    def mean_exp(k: float) -> float:  # E[exp(k u)]
        return math.exp(k * a) if b <= a else (math.exp(k * b) - math.exp(k * a)) / (k * (b - a))

    return 0.5 * sum(mean_exp(2 * s) - 2 * mean_exp(s) + 1 for s in (1.0, -1.0))


def _check_config(c: OracleTrackerConfig) -> None:
    def fail(key: str, why: str) -> ConfigError:
        return ConfigError(f"tracker.{key}: {why}, got {getattr(c, key)!r}")

    choices = {"poses": ("gt", "noisy"), "depth": ("none", "gt", "noisy"), "variance": ("model", "exact_error")}
    for key, allowed in choices.items():
        if getattr(c, key) not in allowed:
            raise fail(key, "must be one of " + ", ".join(allowed))
    non_negative = (
        "rotation_noise_deg", "translation_noise_m", "depth_noise_floor_m", "depth_noise_quadratic",
        "texture_gain", "texture_window_px", "noise_correlation_px", "edge_gain", "edge_width_px",
    )
    for key in non_negative:
        if not getattr(c, key) >= 0:
            raise fail(key, "must be non-negative")
    for key in ("gt_depth_std_m", "texture_gradient", "edge_jump", "flow_threshold_px", "flow_downsample"):
        if not getattr(c, key) > 0:
            raise fail(key, "must be positive")
    for key in ("outlier_fraction", "outlier_flagged_fraction"):
        if not 0 <= getattr(c, key) <= 1:
            raise fail(key, "must be within [0, 1]")
    if not c.outlier_max_ratio > 1.25:
        raise fail("outlier_max_ratio", "must exceed 1.25")
    if not (isinstance(c.window, int) and c.window >= 1):
        raise fail("window", "must be an integer of at least 1")
    if c.seed is not None and not (isinstance(c.seed, int) and c.seed >= 0):
        raise fail("seed", "must be a non-negative integer or null")


@register("tracker", "oracle", OracleTrackerConfig)
class OracleTracker:
    """Keyframes, poses and depths from ground truth, optionally perturbed (``tracker.name: oracle``).

    Keyframing as in the paper: the first frame, then each frame whose mean optical flow from the last
    keyframe exceeds ``flow_threshold_px`` (pixels at 1/``flow_downsample`` resolution); the flow is the one ground-truth geometry induces (the
    frame's ground-truth depth projected into the last keyframe through the ground-truth relative
    pose; the keyframe's depth projected into the frame when the frame has none).  Every keyframe
    emits a packet with the whole active window (the last ``window`` keyframes).  Estimates never
    change once made, so a re-sent keyframe carries the same values.

    Pose noise (``poses: noisy``): each keyframe independently, ``T = exp(xi) T_gt`` with
    ``xi = (omega, v) ~ N(0, diag(s_r^2 I3, s_t^2 I3))``, ``s_r = rotation_noise_deg`` (in radians),
    ``s_t = translation_noise_m``; the reported pose covariance is exactly that diagonal.  With
    ``poses: gt`` the covariance is zero.

    Depth noise (``depth: noisy``), per keyframe pixel with true depth ``z``:

    - inliers: ``z + sigma * n`` with ``sigma = (floor + quadratic * z^2) * (1 + gain * exp(-g / g0))``,
      growing quadratically with depth like a triangulated (stereo / optical-flow) depth, and up to
      ``1 + gain`` times larger where the image is textureless (``g`` the image-gradient magnitude
      averaged over ``texture_window_px``, ``g0 = texture_gradient``), times ``1 + edge_gain``
      within ``edge_width_px`` of a depth discontinuity (a relative jump above ``edge_jump``
      between neighbours: occlusion boundaries, where flow is ambiguous); ``n`` is a unit-variance
      Gaussian field correlated over ``noise_correlation_px`` pixels, as depth from coarse flow is;
    - outliers: a fraction ``outlier_fraction`` of pixels get ``z * r`` or ``z / r`` with
      ``log r ~ U(log 1.25, log outlier_max_ratio)``;
    - reported variance (``variance: model``, the default): the model's variance at the pixel,
      ``sigma^2 + outlier_fraction * E[(d_out / d - 1)^2] * d^2``, the same whatever noise was drawn
      (weighting can then only use the inlier noise's dependence on depth, texture and edges);
      ``variance: exact_error``, an upper bound: for a fraction ``outlier_flagged_fraction`` of the
      outliers ``sigma^2 + error^2`` (reading the drawn error), for the rest ``sigma^2``;
    - invalid pixels (no ground truth, or a non-positive draw): depth 0, variance inf.

    With ``depth: gt`` the reported variance is ``gt_depth_std_m^2``; with ``depth: none`` packets
    carry ``depths = None``.  All noise comes from generators seeded by ``(seed, frame index,
    stream)``, so it is deterministic and does not depend on which other frames became keyframes.

    Args:
        config: the tracker config.
        ground_truth: the sequence's ground truth: ``poses (N, 4, 4)`` camera-to-world and
            ``depth(i) -> (H, W) | None``.
        seed: the run's seed, used when ``config.seed`` is None.
    """

    map_frame_is_world = True
    """Estimates are ground truth (plus zero-mean noise): the engine may give the mapper the scene's bounds."""
    uses_ground_truth = True

    def __init__(self, config: OracleTrackerConfig, ground_truth: Any = None, seed: int = 0, **_: Any) -> None:
        if ground_truth is None:
            raise ConfigError("tracker.name: the oracle tracker needs the dataset's ground truth, and none was given")
        poses = np.asarray(ground_truth.poses, dtype=np.float64)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4):
            raise ValueError(f"oracle tracker: ground-truth poses have shape {poses.shape}, expected (N, 4, 4)")
        self.config = config
        self._ground_truth = ground_truth
        self._gt_poses = poses
        self._seed = int(config.seed if config.seed is not None else seed)
        self._pose_noise = PoseNoise(math.radians(config.rotation_noise_deg), config.translation_noise_m)
        self._depth_noise = DepthNoise(config)
        self._selector = KeyframeSelector(config.flow_threshold_px)
        self._window = ActiveWindow(config.window)
        self._estimates: dict[int, torch.Tensor] = {}
        self._reference_depth: np.ndarray | None = None
        """Ground-truth depth of the last keyframe (for frames without their own)."""

    # -- Tracker protocol ---------------------------------------------------------------------------

    def track(self, frame: Frame) -> KeyframePacket | None:
        """Decide whether ``frame`` is a keyframe; if so, the packet of the updated window."""
        index = frame.index
        pose = self._gt_pose(index)
        depth = self._gt_depth(index, frame)
        mean_flow = self._flow_from_keyframe(index, pose, depth, frame.intrinsics) if self._selector.needs_flow() else None
        if not self._selector.decide(index, mean_flow):
            return None
        self._reference_depth = depth
        keyframe = self._make_keyframe(frame, pose, depth)
        self._window.add(keyframe)
        self._estimates[index] = keyframe.pose
        return self._window.packet(frame.intrinsics, frame_index=index)

    def finish(self) -> KeyframePacket | None:
        """Nothing left to refine: the oracle's estimates are final when made."""
        return None

    def trajectory(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Every keyframe made so far: ``(frame_ids (K,) int64, poses (K, 4, 4) float32)``."""
        ids = sorted(self._estimates)
        poses = torch.stack([self._estimates[i] for i in ids]) if ids else torch.zeros(0, 4, 4)
        return torch.tensor(ids, dtype=torch.int64), poses

    # -- internals ----------------------------------------------------------------------------------

    def _rng(self, index: int, stream: int) -> np.random.Generator:
        return np.random.default_rng([self._seed, index, stream])

    def _gt_pose(self, index: int) -> np.ndarray:
        if not (0 <= index < len(self._gt_poses) and np.isfinite(self._gt_poses[index]).all()):
            raise ValueError(f"oracle tracker: frame {index} has no ground-truth pose ({len(self._gt_poses)} poses)")
        return self._gt_poses[index]

    def _gt_depth(self, index: int, frame: Frame) -> np.ndarray | None:
        depth = self._ground_truth.depth(index)
        if depth is None:
            return None
        depth = np.asarray(depth, dtype=np.float32)
        if depth.shape != frame.rgb.shape[:2]:
            raise ValueError(
                f"oracle tracker: frame {index} has ground-truth depth of shape {depth.shape} but an image of {frame.rgb.shape[:2]}"
            )
        return depth

    def _flow_from_keyframe(self, index: int, pose: np.ndarray, depth: np.ndarray | None, intrinsics: Intrinsics) -> float:
        keyframe = self._selector.last_keyframe
        keyframe_pose = self._gt_poses[keyframe]
        if depth is not None:
            source_depth, target_from_source = depth, np.linalg.inv(keyframe_pose) @ pose
        elif self._reference_depth is not None:
            source_depth, target_from_source = self._reference_depth, np.linalg.inv(pose) @ keyframe_pose
        else:
            raise ValueError(
                f"oracle tracker: frame {index}: keyframing needs ground-truth depth of the frame or of keyframe {keyframe}, and neither has any"
            )
        flow, valid = induced_flow(torch.from_numpy(source_depth), intrinsics, torch.from_numpy(target_from_source))
        return mean_flow_magnitude(flow, valid) / self.config.flow_downsample

    def _make_keyframe(self, frame: Frame, gt_pose: np.ndarray, gt_depth: np.ndarray | None) -> WindowKeyframe:
        c = self.config
        if c.poses == "noisy":
            pose, _ = self._pose_noise.perturb(gt_pose, self._rng(frame.index, _POSE_STREAM))
            covariance = self._pose_noise.covariance
        else:
            pose, covariance = gt_pose, np.zeros((6, 6))
        keyframe = WindowKeyframe(
            frame_id=frame.index,
            pose=torch.from_numpy(pose).float(),
            pose_covariance=torch.from_numpy(covariance).float(),
            image=torch.from_numpy(np.asarray(frame.rgb, dtype=np.float32)),
        )
        if c.depth == "none":
            return keyframe
        if gt_depth is None:
            raise ValueError(f"oracle tracker: frame {frame.index}: tracker.depth={c.depth} needs ground-truth depth, and the dataset has none for it")
        if c.depth == "gt":
            depth = np.nan_to_num(gt_depth, nan=0.0)
            variance = np.where(depth > 0, c.gt_depth_std_m**2, np.inf).astype(np.float32)
        else:
            drawn = self._depth_noise.sample(gt_depth, frame.rgb, self._rng(frame.index, _DEPTH_STREAM))
            depth, variance = drawn.depth, drawn.variance
        keyframe.depth = torch.from_numpy(depth)
        keyframe.depth_variance = torch.from_numpy(variance)
        return keyframe
