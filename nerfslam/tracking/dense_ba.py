"""The dense monocular tracker: flow between keyframes, dense BA over the window, marginal covariances.

Per frame, the flow from the last keyframe decides whether the frame becomes a keyframe (mean flow
above ``keyframe_flow_px`` BA pixels).  The first two keyframes are initialised from the essential
matrix of their flow, once disjoint subsets of the flow agree on its translation (where they do
not, the baseline is too small for the flow to tell translation from rotation, and a start there
can mirror the whole trajectory), with the scale set so that the first keyframe's median depth is 1
(a pixel whose flow informs its depth less than the BA's depth prior starts at that median); each later
keyframe starts at the previous keyframe's pose, refined by motion-only BA against the window's
depths, with its depths propagated from the previous keyframe through the flow.  A candidate whose
flow from the newest keyframe mostly fails the forward-backward check is placed against an older
keyframe of the window that it matches instead (one tried per candidate; with
``lost_max_residual_px`` set, which also rejects a candidate whose flow the motion-only BA leaves
unexplained), or not added: tracking is lost until a frame passes again.  Then the window
(at most ``window`` keyframes, each linked by flow edges both ways to its ``neighbors`` predecessors,
and to ``seeded_neighbors`` before those by flow that DIS refines from the flow the current poses and
depths predict) is bundle-adjusted with its oldest ``fixed_keyframes`` poses fixed (while the window is short,
fewer, and the scale pinned by a prior; see :mod:`nerfslam.tracking.ba_problem`), and a packet with
the window's poses, depths and covariances goes out.  With ``global_ba`` the keyframes that leave
the window are kept, and the sequence ends with one BA over all of them, linked also by seeded flow
to earlier keyframes that see the same surfaces (loop edges), whose packet holds every keyframe.
The tracker never reads ground truth; a diagnostic may hand it the poses instead (``known_poses``),
and then the same flow and BA estimate the depths alone, in metres: the matcher's own limit,
without the tracker's pose errors.

Flow confidences become BA weights ``confidence / flow_noise_px^2`` (a flow noise model in BA
pixels), so the covariances are in map units.  The packet's covariances are those of the BA's
system scaled by its a-posteriori variance factor
(:func:`~nerfslam.tracking.ba_problem.linearize`): they describe the residuals the flow left in
this window, not the noise ``flow_noise_px`` assumed.  Packet depths are ``1 / rho``, filled where the
flow measured little when ``fill_smoothness`` is set (:mod:`nerfslam.tracking.depth_fill`), upsampled to
the image (:func:`nerfslam.tracking.covariance.upsample_depth`); a pixel whose inverse depth sits
at a clamp bound was never measured and is sent invalid (depth 0, variance inf), unless filled.
Sending invalid also the depths whose flow information does not bound them (``p rho^2 < 1`` before
the variance factor: what propagation and the prior left, e.g. the start's median on a textureless
wall) was measured and dropped: it keeps 37-39 % of the pixels of diorama and the TUM clip, and
their error falls (diorama mean 12.1 -> 5.1 cm, TUM median 59.5 -> 2.9 cm), but a NeRF on diorama
(350 steps, raw depth) goes from 13.0 to 44.5 cm Depth L1 in a scene box padded to about the
same size, and on TUM from 172.8 to 177.3 cm: those depths are weak, not worthless, to the mapper.  The fixed
keyframes of the window are the gauge: their pose covariances are zero.

Per-pixel terms are float32 and the normal equations float64.  The work is many small tensor
operations: on a busy machine, run with ``torch.set_num_threads(1)`` (run config ``threads: 1``).
"""

from __future__ import annotations

import dataclasses
import logging

import cv2
import numpy as np
import torch

from nerfslam.config.errors import ConfigError
from nerfslam.config.registry import ComponentConfig, register
from nerfslam.geometry.camera import Intrinsics
from nerfslam.geometry.lie import se3_inverse
from nerfslam.interfaces import Frame, KeyframePacket
from nerfslam.memory import available_memory_bytes
from nerfslam.tracking.ba_problem import BAOptions, Edges, Gauge, bundle_adjust, median_residual, project_edges
from nerfslam.tracking.covariance import CovarianceEstimator, MarginalConfig, MarginalCovariance, upsample_depth
from nerfslam.tracking.depth_fill import fill_inverse_depth
from nerfslam.tracking.flow import DISFlow, FlowConfig, FlowImage, FlowPair, flow_size

log = logging.getLogger(__name__)

END_BYTES_PER_EDGE_PIXEL = 620
"""Peak memory of :meth:`DenseBATracker.finish` with ``global_ba`` per edge and BA pixel (its BA, the
covariances, the last packet of every keyframe), measured as resident memory above that before it:
6.1 GB on office's 300-frame, 13.8 m path (261 keyframes, 2048 edges of 4800 pixels), the largest
measured; 395 bytes on diorama (54 keyframes, 392 edges) and 390 on the TUM clip at 640x480 (37
keyframes, 256 edges of 19200 pixels)."""

_ESTIMATORS = {"ransac": cv2.RANSAC, "lmeds": cv2.LMEDS}
"""The two-view start's robust estimators of the essential matrix (``init_estimator``)."""


@dataclasses.dataclass
class DenseBAConfig(ComponentConfig):
    """Dense bundle-adjustment tracker (paper Sec. 3.1 with a classical flow frontend)."""

    name: str = "dense_ba"
    """Registered name."""
    ba_downsample: int = 4
    """The BA grid is the image downsampled by this factor (4 or 8 in DROID-SLAM terms), the image
    counted at most twice the size of the flow's (the frame, at most ``flow.max_width`` wide): more
    pixels add nothing the flow measures; a smaller factor where the grid would be narrower than
    ``ba_min_width``.  By default a BA pixel then averages at least 2 x 2 flow
    pixels: 80x60 at 320x240, 160x120 at 640x480, 160x90 (not 300x170) at Replica's 1200x680.  On
    the 300x170 grid, a 60-frame synthetic clip at 1200x680 tracked at 0.27 frames/s with a
    keyframe at 58 of its 60 frames (the keyframe test's ``keyframe_flow_px`` is in BA pixels)."""
    ba_min_width: int = 80
    """The BA grid is at least this wide (the image's width if narrower): ``ba_downsample`` gives way
    below it.  The flow thresholds are in BA pixels (``keyframe_flow_px``, ``init_max_flow_px``,
    ``lost_max_residual_px``) and were set on the 80x60 grid of 320x240 frames; on a coarser grid
    they grow as a share of the image.  At 160x120 frames a 40x30 grid's ``keyframe_flow_px`` of 2.5
    is 6 % of the width: the TUM teddy clip's slow start passed it at two of its 100 frames, whose
    starts failed, and the run ended without a keyframe (on the 80x60 grid: 16 keyframes, ATE 1.04 cm)."""
    window: int = 8
    """Keyframes in the optimised window (the oldest leaves it beyond this)."""
    fixed_keyframes: int = 4
    """The window BA holds the poses of this many of its oldest keyframes fixed (at most all but
    two of them; at least the first, the gauge).  Holding only the first and pinning the scale by
    one distance lets the scale drift: under flow noise a window's poses next to its fixed end come
    out slightly too far from it, and re-pinning the scale on that distance at every new keyframe
    shrinks the map, by some 20 % over 200 frames of the benchmark scenes.  Poses that have been
    through several BAs held fixed carry the scale on from window to window instead."""
    neighbors: int = 2
    """Each new keyframe gets flow edges, both ways, to this many preceding keyframes."""
    seeded_neighbors: int = 0
    """... and to this many window keyframes before those (the nearest first), with the flow seeded
    by the flow the current poses and depths predict: DIS alone loses track over the long
    displacements of these longer baselines (``neighbors: 4`` with plain DIS made office, lounge and
    library worse), and refined from the prediction it does not.  ``neighbors: 1, seeded_neighbors:
    1`` (as many edges as the default) lowered the ATE on 9 of the 10 benchmark scenes (library
    5.81 -> 4.85 cm, attic 3.27 -> 2.29; workshop 1.60 -> 1.69 and the TUM clip 0.67 -> 0.72 got
    worse) and the mean depth error on 9 (lounge 94 -> 19 cm; kitchen 26.8 -> 29.4 got worse) at
    about the same frames/s; ``seeded_neighbors: 2`` more so, at about 25 % fewer frames/s.  Those
    figures are with half-resolution flow (``flow.finest_scale: -1``); with the full-resolution
    default it is unmeasured, so the default stays 0."""
    fill_smoothness: float = 0.0
    """Edge-aware fill of the packets' depths where the flow measured little, after the BA
    (:mod:`nerfslam.tracking.depth_fill`): the smoothness weight over the median information; 0
    sends the BA's depths as they are. The fill reaches every pixel, and a pixel at the median
    information in a flat region keeps ``1 / (1 + 4 fill_smoothness)`` of its own value: 10 smooths
    the whole map along the image, 1 mostly what the flow left weak. The BA never sees the filled
    depths, so poses and ATE do not change. With the full-resolution flow (``depth_calibration
    conf/slam.yaml``, one thread, 2026-12-21), 0 / 0.1 / 1 gave mean depth errors of diorama 10.89 /
    9.78 / 8.60 cm, lounge 20.23 / 10.05 / 9.63, kitchen 19.85 / 18.15 / 16.76, gallery 14.95 /
    14.27 / 12.51, office 17.16 / 16.87 / 15.70, bedroom 16.09 / 15.81 / 14.95, studio 14.63 / 14.35
    / 13.38, attic 11.83 / 11.18 / 11.38, library 8.34 / 7.77 / 7.63, workshop 5.23 / 4.61 / 4.37:
    lower on all ten at 1. ``within_1sigma`` rose on all ten at 1 (bedroom 0.47 -> 0.51, studio 0.49
    -> 0.57; diorama 0.82 -> 0.86 and lounge 0.81 -> 0.87 went past 0.85); the Spearman of sigma
    against error fell on five (workshop 0.37 -> 0.32, studio 0.35 -> 0.33) and rose on five. The
    TUM clip (640x480) got worse: median 24.7 / 25.9 / 27.4 cm, mean 87.2 / 87.4 / 88.3,
    ``within_1sigma`` 0.45 / 0.44 / 0.43. At 1 the fill took 4.3 s of diorama's 41.6 s of tracking
    (py-spy; ~15 ms per keyframe and packet on the 80x60 grid). In the depth ablation on diorama at
    800 iterations each (``trainer.max_time_s=0 trainer.max_steps=800``), 1 lowered the NeRF's train
    Depth L1 from 10.53 to 8.53 cm with raw depth and from 8.97 to 7.68 with weighted depth
    (held-out 10.19 -> 8.00, 8.43 -> 7.19), and weighted PSNR from 33.71 to 34.02 dB; weighted over
    raw went from 0.85x to 0.90x, since the fill mends mostly the pixels that weighting already
    discounts. So 1 is the candidate default for the regenerated reference results; it stays 0 until
    then, because the committed runs' hashes are those of 0, and because the one real clip got
    worse."""
    global_ba: bool = True
    """At the end of the sequence, one BA over every keyframe (those that left the window are kept,
    with their depths and edges) and over loop edges between keyframes that never shared a window
    (``loop_edges``); the last packet then holds every keyframe.  The window BA alone never relates
    keyframes more than a window apart, so its drift stays.  On, with ``depth_calibration`` (one
    thread): ATE lower on all 10 benchmark scenes and the TUM clip (library 5.81 -> 1.54, gallery
    5.83 -> 3.91, office 2.44 -> 0.97, attic 3.27 -> 1.85 cm; TUM 0.67 -> 0.60), mean depth error
    lower on all 11 (library 33.1 -> 16.5, workshop 16.1 -> 10.3 cm); the end costs about as much
    as the tracking before it (frames / total time: diorama 15.3 -> 9.5, library 11.5 -> 6.5).  Off,
    the tracker is what the runs before it computed, and their hashes still match (the key is
    hashed only when on)."""
    global_ba_max_gb: float = 0.0
    """With ``global_ba``: the most memory (GiB) the end's BA may take, by
    :data:`END_BYTES_PER_EDGE_PIXEL`; 0 is half of what the system has available when the sequence
    ends.  A longer sequence ends with the window's BA alone (as ``global_ba: false``), and the log
    says so, instead of taking the machine's memory and the run with it (a few hundred keyframes at
    640x480 would need more than 24 GB)."""
    loop_edges: int = 2
    """With ``global_ba``: each keyframe gets seeded flow edges (as ``seeded_neighbors``) to at most
    this many keyframes at least ``window`` before it that see the same surfaces: at least
    ``loop_min_overlap`` of its pixels project, by the current estimates, into their images (the
    most first)."""
    loop_min_overlap: float = 0.5
    """The share of a keyframe's pixels another must see for a loop edge (see ``loop_edges``)."""
    keyframe_flow_px: float = 2.5
    """A frame becomes a keyframe when its mean flow from the last keyframe exceeds this (BA pixels)."""
    iterations: int = 4
    """LM iterations of the window BA per new keyframe."""
    motion_iterations: int = 3
    """LM iterations of the motion-only BA that initialises a new keyframe's pose."""
    init_iterations: int = 10
    """LM iterations of the BA of the first two keyframes."""
    final_iterations: int = 8
    """LM iterations of the last window BA when the sequence ends."""
    init_min_parallax_deg: float = 1.0
    """The first two keyframes need this median parallax (after removing rotation) to initialise."""
    init_max_flow_px: float = 12.0
    """While not initialised, a frame this far (mean flow, BA pixels) from the first keyframe
    replaces it as the reference when the two-view start still fails."""
    init_min_consistent: float = 0.5
    """... and so does a frame where fewer than this share of the pixels' flow from the first
    keyframe passes the forward-backward check (DIS loses track over large displacements, and then
    returns short, wrong vectors that ``init_max_flow_px`` does not catch)."""
    lost_min_consistent: float = 0.5
    """Once tracking, a keyframe candidate whose flow from the newest keyframe passes the
    forward-backward check on fewer than this share of the pixels is not added: DIS has lost track
    (a cut, a blurred or covered view, a jump), and a keyframe on its flow would pull the window's
    poses and depths into garbage.  With ``lost_max_residual_px`` set, such a candidate is matched
    against one older keyframe of the window too (in turn from the newest down, one per candidate)
    and placed against it if that flow passes both checks: the camera may be back at a part of the
    map that the newest keyframe does not see.  Tracking is lost until a later frame passes (the
    camera is back where the map is); lost frames add nothing and are logged.  Measured on the ten
    benchmark scenes and the TUM clip, a keyframe's flow from its newest neighbour passed on 0.74 of
    the pixels at least (attic; medians 0.91-0.97), so the check never fired there; 0 turns it off."""
    lost_max_residual_px: float = 0.0
    """When set, nor is one that, placed by motion-only BA against the window's depths, leaves its
    flow unexplained: a confidence-weighted median residual above this (BA pixels); and a lost
    candidate is re-localised against the window's older keyframes (above).  The forward-backward
    check passes a consistent but wrong flow (DIS matching a jump to the wrong surfaces), which no
    rigid motion explains: on the toy jumps of the tests such keyframes left 1.0-3.6 px, and 0.5
    separates them.  Off (0) by default because no fixed value holds on real video: the true
    keyframes of the ten benchmark scenes left at most 0.02-0.12 px, but those of the TUM clip up to
    0.35 px (0.43 at every 2nd or 4th frame, 3.0 at every 7th), so 0.5 has no margin there and a
    level relative to the sequence's own residuals is the next step."""
    init_estimator: str = "lmeds"
    """How the two-view start fits the essential matrix: ``ransac`` (OpenCV's, inliers within 0.5 BA
    pixels) or ``lmeds`` (least median of squares, no inlier threshold).  The start's flow is often
    precise to a few hundredths of a pixel while its baseline is small, so that every essential
    matrix of a wide family fits all of it within 0.5 pixel and RANSAC returns any of them:
    bedroom at full-resolution DIS (``flow.finest_scale: 0``) gave translation directions 96-102 deg
    off at 4.7 and 7.8 cm baselines (LMedS 0.2-1.2 deg), a start that its subsets confirmed and whose
    error the fixed start keyframes kept (ATE 7.7 cm against 1.6; 1.04 with ``lmeds``).  With
    half-resolution flow (``flow.finest_scale: -1``) ``lmeds`` alone is no better (ATE higher on
    gallery, kitchen, library; lower on attic, studio, lounge), so it is the default together with
    full-resolution flow.  ``ransac`` is what runs before it computed."""
    init_top_fraction: float = 0.3
    """The essential matrix is estimated from this fraction of pixels with the most confident flow."""
    init_subsets: int = 4
    """The two-view start is checked on this many disjoint random subsets of those pixels (see
    ``init_max_disagreement_deg``); 0 skips the check."""
    init_max_disagreement_deg: float = 30.0
    """The start commits only when each subset's own essential matrix gives a translation direction
    within this angle of the whole set's.  Where the flow does not determine the translation (a
    small baseline that rotation can mimic), the subsets scatter, often to the opposite direction,
    and an accepted start would mirror the whole trajectory; the tracker waits for more parallax."""
    flow_noise_px: float = 0.25
    """Standard deviation (BA pixels) of a flow vector of confidence 1: BA weights are
    ``confidence / flow_noise_px^2``, so the covariances come out in map units."""
    ba: BAOptions = dataclasses.field(default_factory=BAOptions)
    """Robust kernel, priors and damping of the BA."""
    flow: FlowConfig = dataclasses.field(default_factory=FlowConfig)
    """The DIS flow frontend."""

    def __post_init__(self) -> None:
        for key, ok in (("ba_downsample", self.ba_downsample >= 1), ("ba_min_width", self.ba_min_width >= 1),
                        ("window", self.window >= 2),
                        ("fixed_keyframes", self.fixed_keyframes >= 1), ("fill_smoothness", self.fill_smoothness >= 0),
                        ("loop_edges", self.loop_edges >= 0), ("loop_min_overlap", 0 < self.loop_min_overlap <= 1),
                        ("global_ba_max_gb", self.global_ba_max_gb >= 0),
                        ("neighbors", self.neighbors >= 1), ("init_subsets", self.init_subsets >= 0),
                        ("init_max_disagreement_deg", 0 < self.init_max_disagreement_deg <= 180),
                        ("init_estimator", self.init_estimator in _ESTIMATORS),
                        ("init_min_consistent", 0 <= self.init_min_consistent <= 1),
                        ("lost_min_consistent", 0 <= self.lost_min_consistent <= 1),
                        ("lost_max_residual_px", self.lost_max_residual_px >= 0)):
            if not ok:
                raise ConfigError(f"tracker.{key}: {getattr(self, key)!r} is out of range "
                                  "(ba_downsample >= 1, ba_min_width >= 1, window >= 2, fixed_keyframes >= 1, fill_smoothness >= 0, loop_edges >= 0, loop_min_overlap in (0, 1], global_ba_max_gb >= 0, neighbors >= 1, init_subsets >= 0, "
                                  f"init_max_disagreement_deg in (0, 180], init_estimator in {sorted(_ESTIMATORS)}, init_min_consistent and lost_min_consistent in [0, 1], lost_max_residual_px >= 0)")


@dataclasses.dataclass
class _BAKeyframe:
    frame_id: int
    image: torch.Tensor  # (H, W, 3) float32 CPU
    flow_image: FlowImage
    grey: np.ndarray | None = None  # (h, w) float32 on the BA grid, made by the first depth fill


@register("tracker", "dense_ba", DenseBAConfig)
class DenseBATracker:
    """Monocular dense-BA tracker emitting a :class:`KeyframePacket` on every new keyframe."""

    map_frame_is_world = False
    """Its map frame and units are its own (monocular: up to a similarity)."""
    uses_ground_truth = False

    def __init__(
        self,
        config: DenseBAConfig,
        intrinsics: Intrinsics,
        covariance: CovarianceEstimator | None = None,
        seed: int = 0,
        device: str | torch.device = "cpu",
        known_poses: np.ndarray | None = None,
        **_: object,
    ) -> None:
        """``known_poses``: ``(N, 4, 4)`` camera-to-world of every frame, metres, for the diagnostic
        of the module docstring (frames are looked up by ``Frame.index``); None to track."""
        self.config = config
        self.known_poses = None if known_poses is None else torch.as_tensor(known_poses, dtype=torch.float64, device=device)
        cv2.setRNGSeed(seed)  # the essential-matrix RANSAC draws from OpenCV's generator
        self._rng = np.random.default_rng(seed)  # the start's subsets
        self.intrinsics = intrinsics
        self.covariance = covariance if covariance is not None else MarginalCovariance(MarginalConfig())
        self.device = torch.device(device)
        # The frame counts at most twice the flow's size: more pixels add nothing the flow measures.
        flow_w, flow_h = flow_size(intrinsics.width, intrinsics.height, config.flow.max_width)
        base_w, base_h = min(intrinsics.width, 2 * flow_w), min(intrinsics.height, 2 * flow_h)
        factor = min(config.ba_downsample, max(1, base_w // config.ba_min_width))
        w, h = base_w // factor, base_h // factor
        self.ba_intrinsics = intrinsics.scaled(w, h)
        self.flow = DISFlow(config.flow, w, h)
        # Per-pixel BA terms in float32 (half the memory traffic); poses and the normal equations in float64.
        self.rays = self.ba_intrinsics.rays(device=self.device, dtype=torch.float32).reshape(-1, 3)
        grid_v, grid_u = np.mgrid[0:h, 0:w].astype(np.float32)
        self._grid = np.stack([grid_u, grid_v], axis=-1)  # (h, w, 2)
        # (h w, 3) float64 ray K^-1 (u, v, 1) of each BA pixel, for the two-view start.
        pixels = np.c_[self._grid.reshape(-1, 2).astype(np.float64), np.ones(h * w)]
        self._grid_rays = pixels @ np.linalg.inv(self.ba_intrinsics.K).T
        self.keyframes: list[_BAKeyframe] = []
        self.poses = torch.zeros(0, 4, 4, dtype=torch.float64, device=self.device)
        self.inv_depth = torch.zeros(0, h * w, dtype=torch.float32, device=self.device)
        self.edges: dict[tuple[int, int], tuple[torch.Tensor, torch.Tensor]] = {}
        self.initialized = False
        self._fresh = False  # the newest keyframe has not been through a window BA yet
        self._lost_since: int | None = None  # the first lost frame while tracking is lost
        self._lost_tries = 0  # older keyframes tried since then (see _anchor)
        self._history: dict[int, torch.Tensor] = {}
        self._frames = 0  # frames given to track()
        self._largest_start_flow = 0.0  # before the start: the largest mean flow (BA pixels) from the first frame
        self._rejected_starts = 0  # before the start: keyframe candidates whose two-view start failed
        # With global_ba: keyframes that left the window, their last poses (4, 4) and inverse depths (n,).
        self._retired: list[tuple[_BAKeyframe, torch.Tensor, torch.Tensor]] = []

    # ------------------------------------------------------------------ public API
    def track(self, frame: Frame) -> KeyframePacket | None:
        """Process one frame (image and intrinsics only); the window's packet when it is a keyframe."""
        if frame.intrinsics != self.intrinsics:
            raise ValueError(f"frame {frame.index}: intrinsics {frame.intrinsics} differ from the tracker's {self.intrinsics}")
        if frame.rgb.shape != (self.intrinsics.height, self.intrinsics.width, 3):
            raise ValueError(f"frame {frame.index}: rgb has shape {frame.rgb.shape}, expected "
                             f"{(self.intrinsics.height, self.intrinsics.width, 3)}")
        self._frames += 1
        flow_image = self.flow.prepare(frame.rgb)
        keyframe = _BAKeyframe(frame.index, torch.from_numpy(np.ascontiguousarray(frame.rgb, dtype=np.float32)), flow_image)
        if not self.keyframes:
            self.keyframes.append(keyframe)
            self.poses = self._known_pose(frame.index)[None] if self.known_poses is not None else \
                torch.eye(4, dtype=torch.float64, device=self.device)[None]
            self.inv_depth = torch.ones(1, self.rays.shape[0], dtype=torch.float32, device=self.device)
            return None
        motion = np.linalg.norm(self.flow.forward(self.keyframes[-1].flow_image, flow_image), axis=-1).mean()
        if not self.initialized:
            self._largest_start_flow = max(self._largest_start_flow, float(motion))
        if motion <= self.config.keyframe_flow_px:
            return None
        if not self.initialized:
            packet = self._initialize(keyframe, motion)
            self._rejected_starts += not self.initialized
            return packet
        if not self._add_keyframe(keyframe):
            return None
        return self._adjust(self.config.iterations, frame.index)

    def finish(self) -> KeyframePacket | None:
        """A last, longer BA of the window (with ``global_ba``, of every keyframe, the sequence's
        first ``fixed_keyframes`` held fixed) and its packet (None if tracking never started).  It
        ends the sequence: no frame may follow."""
        if not self.initialized:
            log.warning("tracker: no start in %d frames: the largest mean flow from the first frame was %.2f px of the "
                        "%dx%d BA grid (a keyframe needs keyframe_flow_px %g), and %d two-view starts failed (too little "
                        "parallax, or flow that does not determine the motion); a still camera or too short a clip?",
                        self._frames, self._largest_start_flow, self.ba_intrinsics.width, self.ba_intrinsics.height,
                        self.config.keyframe_flow_px, self._rejected_starts)
            return None
        if self._retired and self._global_ba_fits():
            self.keyframes = [kf for kf, _, _ in self._retired] + self.keyframes
            self.poses = torch.cat([torch.stack([pose for _, pose, _ in self._retired]), self.poses])
            self.inv_depth = torch.cat([torch.stack([rho for _, _, rho in self._retired]), self.inv_depth])
            for kf, _, _ in self._retired:
                del self._history[kf.frame_id]
            self._retired = []
            self._add_loop_edges()
        return self._adjust(self.config.final_iterations, self.keyframes[-1].frame_id)

    def _global_ba_fits(self) -> bool:
        """Whether the end's BA over every keyframe fits ``global_ba_max_gb`` (logged when not): its
        edges are those stored and at most ``loop_edges`` pairs more per keyframe."""
        keyframes = len(self._retired) + len(self.keyframes)
        edges = len(self.edges) + 2 * self.config.loop_edges * max(0, keyframes - self.config.window)
        need = END_BYTES_PER_EDGE_PIXEL * edges * self.rays.shape[0]
        available = available_memory_bytes()
        budget = self.config.global_ba_max_gb * 2**30 or (None if available is None else available / 2)
        if budget is None or need <= budget:
            return True
        log.warning("tracker: no BA over all %d keyframes at the end: its ~%d edges of %d pixels would take ~%.1f GB, "
                    "more than the %.1f GB of tracker.global_ba_max_gb%s; the window's BA ends the sequence",
                    keyframes, edges, self.rays.shape[0], need / 2**30, budget / 2**30,
                    "" if self.config.global_ba_max_gb else " (0: half the memory available now)")
        return False

    def trajectory(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Every keyframe so far: ``(frame_ids (K,), poses (K, 4, 4))`` float32, the window's current
        estimates and the last estimates of keyframes that left it."""
        history = dict(self._history)
        if self.initialized:
            history.update(self._window_poses())
        ids = sorted(history)
        if not ids:
            return torch.zeros(0, dtype=torch.int64), torch.zeros(0, 4, 4)
        return torch.tensor(ids, dtype=torch.int64), torch.stack([history[i] for i in ids]).float()

    # ------------------------------------------------------------------ keyframes and edges
    def _window_poses(self) -> dict[int, torch.Tensor]:
        """Frame id -> current ``(4, 4)`` float64 CPU pose of each window keyframe."""
        return {kf.frame_id: pose for kf, pose in zip(self.keyframes, self.poses.cpu())}

    def _store_pair(self, a: int, b: int, pair: FlowPair) -> None:
        """Edges ``a -> b`` and ``b -> a`` from a flow pair (targets in BA pixels)."""
        for src, dst, flow, conf in ((a, b, pair.flow_ab, pair.conf_ab), (b, a, pair.flow_ba, pair.conf_ba)):
            targets = torch.from_numpy((self._grid + flow).reshape(-1, 2)).to(self.device)
            weights = torch.from_numpy(conf.reshape(-1) / self.config.flow_noise_px**2).to(self.device)
            self.edges[(src, dst)] = (targets, weights)

    def _window_edges(self, keep=lambda src, dst: True) -> Edges:
        """The stored edges between window keyframes (``keep(src, dst)`` on window indices filters)."""
        index = {kf.frame_id: k for k, kf in enumerate(self.keyframes)}
        chosen = [(s, d) for (s, d) in self.edges if s in index and d in index and keep(index[s], index[d])]
        return Edges(
            torch.tensor([index[s] for s, _ in chosen], device=self.device, dtype=torch.int64),
            torch.tensor([index[d] for _, d in chosen], device=self.device, dtype=torch.int64),
            torch.stack([self.edges[e][0] for e in chosen]),
            torch.stack([self.edges[e][1] for e in chosen]),
        )

    def _known_pose(self, frame_index: int) -> torch.Tensor:
        """The given ``(4, 4)`` camera-to-world of a frame (``known_poses`` mode)."""
        if not 0 <= frame_index < len(self.known_poses) or not bool(torch.isfinite(self.known_poses[frame_index]).all()):
            raise ValueError(f"frame {frame_index}: known_poses has no pose for it ({len(self.known_poses)} poses)")
        return self.known_poses[frame_index]

    def _initialize(self, keyframe: _BAKeyframe, motion: float) -> KeyframePacket | None:
        """Two-view start from the essential matrix; None (and keep waiting) while the flow does not
        determine it.  A frame whose flow from the first one is too long (``motion`` above
        ``init_max_flow_px``) or mostly inconsistent (DIS lost track: under ``init_min_consistent``
        of the pixels pass its forward-backward check) becomes the new first frame."""
        first = self.keyframes[0]
        pair = self.flow.pair(first.flow_image, keyframe.flow_image)
        if self.known_poses is None:
            pose = self._relative_pose_from_flow(pair)
        else:
            b_from_a = se3_inverse(self._known_pose(keyframe.frame_id)) @ self._known_pose(first.frame_id)
            pose = b_from_a[:3, :3].cpu().numpy(), b_from_a[:3, 3].cpu().numpy()
        if pose is None:
            if motion > self.config.init_max_flow_px or pair.consistent_share() < self.config.init_min_consistent:
                self.keyframes[0] = keyframe
            return None
        R, t = pose
        depth = self._triangulate(pair.flow_ab, R, t)
        valid = np.isfinite(depth) & (depth > 0)
        if valid.sum() < 0.1 * depth.size:
            return None
        median = float(np.median(depth[valid]))
        unit = median if self.known_poses is None else 1.0  # the map's unit of length
        inv_depth = np.where(valid, unit / np.where(valid, depth, 1.0), unit / median)
        # A depth the flow constrains less than the BA's depth prior does was not measured (DIS in an
        # untextured or mismatched patch): it starts at the median, and the BA leaves it there.
        inv_depth[self._flow_information(pair.conf_ab, inv_depth, R, t / unit) < self.config.ba.depth_prior] = unit / median
        world_to_cam = np.eye(4)
        world_to_cam[:3, :3], world_to_cam[:3, 3] = R, t / unit
        self.keyframes.append(keyframe)
        self.poses = torch.stack([self.poses[0], self.poses[0] @ torch.from_numpy(np.linalg.inv(world_to_cam)).to(self.device)])
        rho = torch.from_numpy(inv_depth.reshape(-1)).to(self.device, torch.float32)
        self.inv_depth = rho.clamp(self.config.ba.min_inverse_depth, self.config.ba.max_inverse_depth).repeat(2, 1)
        self._store_pair(first.frame_id, keyframe.frame_id, pair)
        self.inv_depth[1] = self._propagate_depth(1, 0)
        self.initialized = True
        return self._adjust(self.config.init_iterations, keyframe.frame_id)

    def _relative_pose_from_flow(self, pair: FlowPair) -> tuple[np.ndarray, np.ndarray] | None:
        """``(R, t)`` with ``x_b = R x_a + t`` (``|t| = 1``) from the flow, or None if ill-posed: too
        few confident or inlying vectors, too little parallax, or subsets that disagree on ``t``."""
        conf = pair.conf_ab.reshape(-1)
        pts_a = self._grid.reshape(-1, 2)
        pts_b = pts_a + pair.flow_ab.reshape(-1, 2)
        good = (conf > 0) & (conf >= np.quantile(conf, 1.0 - self.config.init_top_fraction))
        pts_a, pts_b = pts_a[good].astype(np.float64), pts_b[good].astype(np.float64)
        pose = self._essential_pose(pts_a, pts_b)
        if pose is None:
            return None
        R, t, inliers = pose
        K_inv = np.linalg.inv(self.ba_intrinsics.K)
        f_a = np.c_[pts_a[inliers], np.ones(inliers.sum())] @ K_inv.T @ R.T
        f_b = np.c_[pts_b[inliers], np.ones(inliers.sum())] @ K_inv.T
        cos = (f_a * f_b).sum(1) / (np.linalg.norm(f_a, axis=1) * np.linalg.norm(f_b, axis=1))
        if np.degrees(np.median(np.arccos(np.clip(cos, -1.0, 1.0)))) < self.config.init_min_parallax_deg:
            return None
        subsets = np.array_split(self._rng.permutation(len(pts_a)), self.config.init_subsets) if self.config.init_subsets else []
        for subset in subsets:
            part = self._essential_pose(pts_a[subset], pts_b[subset])
            if part is None or np.degrees(np.arccos(np.clip(part[1] @ t, -1.0, 1.0))) > self.config.init_max_disagreement_deg:
                return None
        return R, t

    def _essential_pose(self, pts_a: np.ndarray, pts_b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """``(R, t, inliers)`` from the essential matrix of BA-pixel correspondences ``pts_a, pts_b
        (N, 2)`` (``init_estimator``, then the decomposition with the most points in front of both cameras);
        None with fewer than 50 correspondences or inliers."""
        if len(pts_a) < 50:
            return None
        K = self.ba_intrinsics.K
        E, mask = cv2.findEssentialMat(pts_a, pts_b, K, method=_ESTIMATORS[self.config.init_estimator], prob=0.999, threshold=0.5)
        if E is None or E.shape[0] < 3:
            return None
        _, R, t, mask = cv2.recoverPose(E[:3], pts_a, pts_b, K, mask=mask)
        inliers = mask.reshape(-1) > 0
        return None if inliers.sum() < 50 else (R, t.reshape(3), inliers)

    def _triangulate(self, flow_ab: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Depth in ``a`` of every BA pixel from ``d_b f_b = d_a R f_a + t`` (least squares), ``(h, w)``;
        NaN where it is behind either camera."""
        K_inv = np.linalg.inv(self.ba_intrinsics.K)
        pts_a = self._grid.reshape(-1, 2).astype(np.float64)
        f_a = self._grid_rays @ R.T
        f_b = np.c_[pts_a + flow_ab.reshape(-1, 2), np.ones(len(pts_a))] @ K_inv.T
        # [-R f_a, f_b] (d_a, d_b)^T = t, solved by 2x2 normal equations.
        a11, a12, a22 = (f_a * f_a).sum(1), -(f_a * f_b).sum(1), (f_b * f_b).sum(1)
        b1, b2 = -(f_a @ t), f_b @ t
        det = a11 * a22 - a12 * a12
        with np.errstate(divide="ignore", invalid="ignore"):
            d_a = (a22 * b1 - a12 * b2) / det
            d_b = (a11 * b2 - a12 * b1) / det
        d_a[(d_a <= 0) | (d_b <= 0) | (det < 1e-12)] = np.nan
        return d_a.reshape(self._grid.shape[:2])

    def _flow_information(self, conf_ab: np.ndarray, inv_depth: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Information ``w |d pi_b / d rho_a|^2`` the flow ``a -> b`` of confidence ``conf_ab (h, w)`` gives
        on each inverse depth ``inv_depth (h, w)`` of ``a`` (``x_b = R x_a + t``), the BA's weighting."""
        intr = self.ba_intrinsics
        q = self._grid_rays @ R.T + inv_depth.reshape(-1, 1) * t  # rho * (point in b)
        z = np.where(np.abs(q[:, 2]) > 1e-9, q[:, 2], 1e-9)
        du = intr.fx * (t[0] * z - q[:, 0] * t[2]) / z**2
        dv = intr.fy * (t[1] * z - q[:, 1] * t[2]) / z**2
        return (conf_ab.reshape(-1) / self.config.flow_noise_px**2 * (du**2 + dv**2)).reshape(conf_ab.shape)

    def _propagate_depth(self, target: int, source: int) -> torch.Tensor:
        """Inverse depth ``(n,)`` of window keyframe ``target``: each pixel follows the flow
        ``target -> source``, reads the source's inverse depth there, and is moved into ``target``."""
        targets, weights = self.edges[(self.keyframes[target].frame_id, self.keyframes[source].frame_id)]
        intr = self.ba_intrinsics
        grid = torch.stack([(targets[:, 0] + 0.5) / intr.width * 2 - 1, (targets[:, 1] + 0.5) / intr.height * 2 - 1], -1)
        src_rho = torch.nn.functional.grid_sample(
            self.inv_depth[source].view(1, 1, intr.height, intr.width), grid.view(1, 1, -1, 2),
            mode="bilinear", padding_mode="border", align_corners=False,
        ).view(-1)
        rays = intr.unproject(targets[:, 0], targets[:, 1])
        relative = (se3_inverse(self.poses[target]) @ self.poses[source]).float()
        z = rays @ relative[2, :3] + relative[2, 3] * src_rho  # rho_src * depth in target
        valid = (z > 1e-3 * src_rho) & (weights > 0)
        rho = torch.where(valid, src_rho / z.clamp_min(1e-12), torch.zeros_like(z))
        fill = rho[valid].median() if bool(valid.any()) else self.inv_depth[source].median()
        return torch.where(valid, rho, fill).clamp(self.config.ba.min_inverse_depth, self.config.ba.max_inverse_depth)

    def _projection(self, source: int, targets: list[int]):
        """Keyframe ``source``'s pixels projected into each of ``targets`` by the current poses
        and ``source``'s inverse depths (:class:`~nerfslam.tracking.ba_problem.Projection`)."""
        ii = torch.full((len(targets),), source, device=self.device, dtype=torch.int64)
        jj = torch.tensor(targets, device=self.device, dtype=torch.int64)
        edges = Edges(ii, jj, torch.empty(0), torch.empty(0))  # project_edges reads the indices only
        return project_edges(self.poses, self.inv_depth, self.rays, edges, self.ba_intrinsics)

    def _predicted_flow(self, source: int, target: int) -> np.ndarray:
        """``(h, w, 2)`` BA-pixel flow from keyframe ``source`` to ``target`` that their current
        poses and ``source``'s inverse depths predict (zero where the point is behind ``target``)."""
        proj = self._projection(source, [target])
        grid = torch.from_numpy(self._grid.reshape(-1, 2)).to(proj.uv)
        flow = torch.where(proj.valid[0, :, None], proj.uv[0].T - grid, 0.0)
        return flow.reshape(self.ba_intrinsics.height, self.ba_intrinsics.width, 2).cpu().numpy()

    def _add_loop_edges(self) -> None:
        """Seeded flow edges from each keyframe to the (at most ``loop_edges``) keyframes at least
        ``window`` before it that see the largest share of its pixels, if at least
        ``loop_min_overlap`` (every keyframe in ``self.keyframes``).  Each keyframe's pixels are
        projected into every earlier one: quadratic in the keyframes (0.6 s at 120)."""
        if self.config.loop_edges == 0:
            return
        h, w = self.ba_intrinsics.height, self.ba_intrinsics.width
        for new in range(self.config.window, len(self.keyframes)):
            earlier = list(range(new - self.config.window + 1))
            proj = self._projection(new, earlier)
            u, v = proj.uv.unbind(1)
            overlap = (proj.valid & (u > -0.5) & (u < w - 0.5) & (v > -0.5) & (v < h - 0.5)).float().mean(1)
            shares = overlap.tolist()
            ranked = sorted((k for k in earlier if shares[k] >= self.config.loop_min_overlap), key=lambda k: -shares[k])
            for old in ranked[: self.config.loop_edges]:
                self._store_seeded_pair(old, new)

    def _store_seeded_pair(self, old: int, new: int) -> None:
        """Edges both ways between keyframes ``old`` and ``new`` (indices into ``self.keyframes``)
        from DIS refined from the flow the current estimates predict."""
        a, b = self.keyframes[old], self.keyframes[new]
        pair = self.flow.pair(a.flow_image, b.flow_image, self._predicted_flow(old, new), self._predicted_flow(new, old))
        self._store_pair(a.frame_id, b.frame_id, pair)

    def _add_keyframe(self, keyframe: _BAKeyframe) -> bool:
        """Append a keyframe (flow edges to its anchor, see :meth:`_anchor`, and the anchor's
        ``neighbors - 1`` predecessors; motion-only pose from the anchor's; depth propagated from
        it) and drop the oldest beyond the window; False, with nothing changed, while tracking is
        lost (see ``lost_min_consistent`` and ``lost_max_residual_px``)."""
        found = self._anchor(keyframe)
        if found is None:
            return False
        anchor, pair = found
        previous = self.keyframes[max(0, anchor + 1 - self.config.neighbors) : anchor]
        for other in previous:
            self._store_pair(other.frame_id, keyframe.frame_id, self.flow.pair(other.flow_image, keyframe.flow_image))
        self._store_pair(self.keyframes[anchor].frame_id, keyframe.frame_id, pair)
        self.keyframes.append(keyframe)
        self.poses = torch.cat([self.poses, self.poses[anchor : anchor + 1]])
        self.inv_depth = torch.cat([self.inv_depth, self.inv_depth[anchor : anchor + 1]])
        new = len(self.keyframes) - 1
        if self.known_poses is not None:
            self.poses[new] = self._known_pose(keyframe.frame_id)
        else:
            fixed = torch.ones(new + 1, dtype=torch.bool, device=self.device)
            fixed[new] = False
            into_new = self._window_edges(lambda s, d: d == new)
            result = bundle_adjust(
                self.poses, self.inv_depth, self.rays, into_new, self.ba_intrinsics, Gauge(fixed, None, 0.0),
                self.config.ba, self.config.motion_iterations, poses_only=True,
            )
            limit = self.config.lost_max_residual_px
            residual = median_residual(result.poses, self.inv_depth, self.rays, into_new, self.ba_intrinsics) if limit else 0.0
            if residual > limit:
                self._withdraw(keyframe)
                self._lose(keyframe.frame_id, f"placed against keyframe {self.keyframes[anchor].frame_id}, its "
                           f"flow is explained to {residual:.2f} px at the median (tracker.lost_max_residual_px: {limit:.2f})")
                return False
            self.poses = result.poses
        self._recovered(keyframe.frame_id, anchor)
        self.inv_depth[new] = self._propagate_depth(new, anchor)
        self._fresh = True
        if len(self.keyframes) > self.config.window:
            dropped = self.keyframes.pop(0)
            self._history[dropped.frame_id] = self.poses[0].cpu().clone()
            if self.config.global_ba:  # copies: a row view would keep the whole window's storage
                self._retired.append((dropped, self.poses[0].clone(), self.inv_depth[0].clone()))
            else:
                self.edges = {e: v for e, v in self.edges.items() if dropped.frame_id not in e}
            self.poses, self.inv_depth = self.poses[1:], self.inv_depth[1:]
            new, anchor = new - 1, anchor - 1
        nearest = anchor - self.config.neighbors  # the seeded_neighbors before the neighbors, nearest first
        for old in range(nearest, max(nearest - self.config.seeded_neighbors, -1), -1):
            self._store_seeded_pair(old, new)
        return True

    def _withdraw(self, keyframe: _BAKeyframe) -> None:
        """Undo the appending of ``keyframe``, the newest, and of its edges."""
        self.keyframes.pop()
        self.poses, self.inv_depth = self.poses[:-1], self.inv_depth[:-1]
        self.edges = {e: v for e, v in self.edges.items() if keyframe.frame_id not in e}

    def _anchor(self, keyframe: _BAKeyframe) -> tuple[int, FlowPair] | None:
        """The window keyframe a candidate is placed against, and their flow pair: the newest, when
        that flow passes its forward-backward check on ``lost_min_consistent`` of the pixels; when it
        does not and ``lost_max_residual_px`` is set, one older window keyframe per candidate, in turn
        from the newest down, re-localises (the camera may be back at a part of the map that the
        newest keyframe does not see); None while neither passes."""
        newest = len(self.keyframes) - 1
        pair = self.flow.pair(self.keyframes[newest].flow_image, keyframe.flow_image)
        consistent = pair.consistent_share()
        if consistent >= self.config.lost_min_consistent:
            return newest, pair
        self._lose(keyframe.frame_id, f"the flow from keyframe {self.keyframes[newest].frame_id} passes its "
                   f"forward-backward check on {100 * consistent:.0f} % of the pixels (tracker.lost_min_consistent: "
                   f"{100 * self.config.lost_min_consistent:.0f} %)")
        if newest == 0 or self.config.lost_max_residual_px <= 0:  # an older keyframe's flow can pass by a wrong match
            return None
        older = newest - 1 - self._lost_tries % newest
        self._lost_tries += 1
        pair = self.flow.pair(self.keyframes[older].flow_image, keyframe.flow_image)
        return (older, pair) if pair.consistent_share() >= self.config.lost_min_consistent else None

    def _lose(self, frame_id: int, why: str) -> None:
        """Tracking is lost from frame ``frame_id`` on, if it was not already (logged once, with ``why``)."""
        if self._lost_since is None:
            self._lost_since, self._lost_tries = frame_id, 0
            log.warning("tracking lost at frame %d: %s; later frames are matched against the newest keyframe%s "
                        "until one passes", frame_id, why, " and, one per frame in turn, the older ones of the window"
                        if self.config.lost_max_residual_px > 0 else "")

    def _recovered(self, frame_id: int, anchor: int) -> None:
        """Log a recovery, if tracking was lost, of frame ``frame_id`` against window keyframe ``anchor``."""
        if self._lost_since is not None:
            log.warning("tracking recovered at frame %d against keyframe %d (lost since frame %d; those frames "
                        "add no keyframe)", frame_id, self.keyframes[anchor].frame_id, self._lost_since)
            self._lost_since = None

    # ------------------------------------------------------------------ BA and packets
    def _adjust(self, iterations: int, frame_index: int) -> KeyframePacket:
        """BA of the whole window (the oldest poses fixed, see ``fixed_keyframes``; with one fixed,
        the scale pinned) and the packet it yields."""
        fixed = torch.zeros(len(self.keyframes), dtype=torch.bool, device=self.device)
        fixed[: max(1, min(self.config.fixed_keyframes, len(self.keyframes) - 2))] = True
        if self.known_poses is not None:
            fixed[:] = True
        # The scale is held by keyframes that earlier BAs refined, not by the one just added.
        established = torch.ones_like(fixed)
        if self._fresh:
            established[-1] = False
        self._fresh = False
        result = bundle_adjust(
            self.poses, self.inv_depth, self.rays, self._window_edges(), self.ba_intrinsics,
            Gauge.first_fixed(self.poses, fixed, established), self.config.ba, iterations,
        )
        self.poses, self.inv_depth = result.poses, result.inv_depth
        marginals = self.covariance(result.system.scaled(result.system.variance_factor), result.inv_depth)
        pose_cov = torch.zeros(len(self.keyframes), 6, 6, dtype=torch.float64, device=self.device)
        pose_cov[~fixed] = marginals.pose_covariances.to(pose_cov)
        h, w = self.ba_intrinsics.height, self.ba_intrinsics.width
        # A depth pinned at a clamp bound was not measured (nothing but the prior held it): invalid,
        # as is one without a finite, positive variance.
        bounds = self.config.ba
        depth_variances = marginals.depth_variances.view(-1, h, w).float()
        measured = ((result.inv_depth > bounds.min_inverse_depth * 1.001) & (result.inv_depth < bounds.max_inverse_depth * 0.999)
                    ).view(-1, h, w) & torch.isfinite(depth_variances) & (depth_variances > 0)
        depth = (1.0 / result.inv_depth).view(-1, h, w).float()
        if self.config.fill_smoothness > 0:
            depth, depth_variances = self._filled(depth, torch.where(measured, depth_variances, torch.inf))
            measured = torch.isfinite(depth_variances)
        depth, variance = upsample_depth(depth, depth_variances, self.intrinsics.height, self.intrinsics.width, valid=measured)
        return KeyframePacket(
            frame_ids=torch.tensor([kf.frame_id for kf in self.keyframes], dtype=torch.int64),
            poses=self.poses.float().cpu(),
            pose_covariances=pose_cov.float().cpu(),
            images=torch.stack([kf.image for kf in self.keyframes]),
            depths=depth.float().cpu(),
            depth_variances=variance.float().cpu(),
            intrinsics=self.intrinsics,
            frame_index=int(frame_index),
        )

    def _filled(self, depth: torch.Tensor, variance: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The window's z-depths and their variances ``(K, h, w)`` (inf where unmeasured) after the
        edge-aware fill of :mod:`nerfslam.tracking.depth_fill`, which works on inverse depths:
        ``var(1/z) = var(z) / z^4`` to first order, both ways (where a filled value mixes depths
        across an edge, the far side's depth variance comes out low)."""
        h, w = depth.shape[1:]
        filled = []
        for kf, z, var in zip(self.keyframes, depth.double().cpu().numpy(), variance.double().cpu().numpy()):
            if kf.grey is None:  # once per keyframe, not at every packet it is in
                kf.grey = cv2.resize(cv2.cvtColor(kf.image.numpy(), cv2.COLOR_RGB2GRAY), (w, h), interpolation=cv2.INTER_AREA)
            rho, var_rho = fill_inverse_depth(1.0 / z, var / z**4, kf.grey, self.config.fill_smoothness)
            filled.append((1.0 / rho, var_rho / rho**4))
        z, var = (torch.from_numpy(np.stack(parts)).to(depth) for parts in zip(*filled))
        return z, var
