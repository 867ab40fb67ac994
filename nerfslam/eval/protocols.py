"""The evaluation protocols (README, "Evaluation protocols"): which views are rendered, from which poses.

- ``train_views``: keyframes rendered from the mapper's (refined) poses, compared with the input
  image and the ground-truth depth (the paper's protocol; it flatters a method that overfits).
- ``held_out``: frames that were not keyframes, rendered from their ground-truth poses brought into
  the map frame by the Sim(3) that aligns the estimated keyframe poses to ground truth, orientations
  included (:func:`nerfslam.geometry.align.align_poses`; the ATE is still evo's Umeyama on the
  centres alone, whose rotation a near-straight path leaves loose by degrees, which would misplace
  every held-out render by pixels).  They are a frame or two from a keyframe: close to interpolation.
- ``novel_views``: views off the camera path (tens of centimetres aside, tens of degrees turned; the
  synthetic benchmark's ``novel/`` folder), never seen by tracker or mapper, brought into the map
  like held-out views.  Datasets without them leave the protocol out, saying so once.

Monocular scale: one global scale from that alignment converts rendered depth (map units) to
metres; there is no per-image scale fit.  The evaluator reads ground truth only through the
sequence; the mapper sees nothing of it.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Hashable

import cv2
import numpy as np
import torch

from nerfslam.config.schema import EvalConfig
from nerfslam.eval.metrics import SSIM_MIN_SIDE, ate_rmse, depth_errors, psnr, ssim, trajectory_length
from nerfslam.geometry.align import Sim3, align_poses
from nerfslam.geometry.camera import Intrinsics
from nerfslam.interfaces import Mapper, Render

if TYPE_CHECKING:
    from nerfslam.data.sequence import Sequence

log = logging.getLogger(__name__)



def spread(items: list[int], count: int) -> list[int]:
    """At most ``count`` of ``items``, evenly spread, first and last kept (``count <= 0``: all)."""
    if count <= 0 or len(items) <= count:
        return list(items)
    picks = np.linspace(0, len(items) - 1, count).round().astype(int)
    return [items[i] for i in sorted(set(picks.tolist()))]


class Evaluator:
    """Renders a mapper on the configured protocols and compares with the sequence's ground truth.

    Args:
        sequence: the run's sequence (ground truth is read from here only).
        config: which protocols, resolution, stride and view counts.
        device: where metrics are computed.
    """

    def __init__(self, sequence: Sequence, config: EvalConfig, device: torch.device | str = "cpu"):
        self.sequence = sequence
        self.config = config
        self.device = torch.device(device)
        native = sequence.intrinsics
        width, height = config.width or native.width, config.height or native.height
        self.intrinsics: Intrinsics = native if (width, height) == (native.width, native.height) else native.scaled(width, height)
        self._views: dict[tuple[bool, int], tuple[torch.Tensor, torch.Tensor]] = {}  # (novel?, index)
        # Renders of the map state ``_renders_state``, (protocol, index, pixel stride) -> (c2w, render).
        self._renders: dict[tuple[str, int, int], tuple[torch.Tensor, Render]] = {}
        self._renders_state: Hashable | None = None
        self.novel = sequence.ground_truth.novel_views if "novel_views" in config.protocols else None
        if "novel_views" in config.protocols and self.novel is None:
            log.info("eval: %s has no novel views; the novel_views protocol is left out", sequence.name)

    def _ground_truth_view(self, protocol: str, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``rgb (H, W, 3)`` and ``depth (H, W)`` (metres, 0 invalid) at eval size of frame ``index``
        of the sequence, or of novel view ``index`` for the ``novel_views`` protocol."""
        source = self.novel if protocol == "novel_views" else self.sequence
        key = (source is self.novel, index)
        if key not in self._views:
            frame = source[index]
            size = (self.intrinsics.width, self.intrinsics.height)
            rgb, depth = frame.rgb, frame.depth
            if depth is None:
                depth = np.zeros(rgb.shape[:2], np.float32)
            if rgb.shape[1::-1] != size:
                rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
                depth = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST)
            self._views[key] = (torch.from_numpy(rgb).to(self.device), torch.from_numpy(depth).to(self.device))
        return self._views[key]

    def alignment(self, frame_ids: torch.Tensor, poses: torch.Tensor) -> tuple[Sim3, dict]:
        """Sim(3) from the map frame to ground truth (:func:`align_poses` on the keyframe poses), and
        ``{"ate_rmse_cm", "trajectory_length_m", "sim3_scale"}``, the ATE after Umeyama's Sim(3) on
        the camera centres (evo's ``-as``; as given, and said so, when the keyframes are too few or
        collinear for it).

        A trajectory that cannot be aligned with its orientations (mirrored: translation against
        rotation, as a monocular start that picked the wrong decomposition gives) is no reason to
        lose the run: the centres' Umeyama Sim(3) stands in, or the identity when there is none, and
        ``alignment_error`` in the result says what failed and what was used instead.  With no
        keyframe's ground-truth pose (a clip recorded without it) the map's scale is unknown:
        ``sim3_scale`` is None, and depth is not scored.
        """
        gt = torch.from_numpy(self.sequence.ground_truth.poses[frame_ids.numpy()])
        known = torch.isfinite(gt).all(dim=(1, 2)) & torch.isfinite(poses).all(dim=(1, 2))
        est_c, gt_c = poses[known][:, :3, 3].double(), gt[known][:, :3, 3]
        extra: dict = {"trajectory_length_m": trajectory_length(gt_c) if len(gt_c) > 1 else 0.0}
        centres_sim3 = None
        try:
            rmse, centres_sim3 = ate_rmse(est_c, gt_c, align="sim3")
        except ValueError as err:
            log.warning("ATE: Sim(3) alignment not possible (%s); trajectory compared as given", err)
            rmse = ate_rmse(est_c, gt_c, align="none")[0] if len(gt_c) else float("nan")
        try:
            if not len(gt_c):
                raise ValueError("no keyframe has a ground-truth pose")
            sim3 = align_poses(poses[known].double(), gt[known])
        except ValueError as err:
            fallback = "the camera centres' Sim(3)" if centres_sim3 is not None else "the identity"
            sim3 = centres_sim3 if centres_sim3 is not None else Sim3.identity()
            extra["alignment_error"] = f"{err}; evaluated with {fallback} instead"
            log.warning("alignment with orientations failed: %s", extra["alignment_error"])
        extra.update(ate_rmse_cm=rmse * 100.0, sim3_scale=sim3.scale if len(gt_c) else None)
        return sim3, extra

    def ground_truth_pose_in_map(self, index: int, to_map: Sim3, novel: bool = False) -> torch.Tensor:
        """Frame ``index``'s (or novel view ``index``'s) ground-truth camera-to-world ``(4, 4)`` moved
        into the map frame."""
        poses = self.novel.ground_truth.poses if novel else self.sequence.ground_truth.poses
        return to_map.apply_poses(torch.from_numpy(poses[index])[None])[0].float()

    def render_frame(self, mapper: Mapper, index: int) -> tuple[np.ndarray, np.ndarray]:
        """Render frame ``index`` from its ground-truth pose brought into the map: ``rgb (H, W, 3)``
        and z-depth in metres ``(H, W)`` (NaN where nothing was hit), at evaluation resolution."""
        sim3, _ = self.alignment(*mapper.keyframe_poses())
        render = mapper.render(self.ground_truth_pose_in_map(index, sim3.inverse()), self.intrinsics)
        return render.rgb.clamp(0, 1).cpu().numpy(), (render.depth * sim3.scale).cpu().numpy()

    def evaluate(self, mapper: Mapper, final: bool = True, map_state: Hashable | None = None) -> dict:
        """Metrics of ``mapper`` per protocol, plus ATE of its keyframes.

        Returns ``{"train_views": {...}, "held_out": {...}, "novel_views": {...}, "ate_rmse_cm": f,
        "trajectory_length_m": f, "sim3_scale": f}``; each protocol holds ``psnr, ssim, depth_l1_cm, depth_l1_covered_cm,
        depth_coverage, frames`` and ``per_frame`` lists (see :func:`~nerfslam.eval.metrics.depth_errors`).
        ``final=False`` renders ``schedule_views`` views per protocol only, at every
        ``schedule_pixel_stride``-th pixel.

        ``map_state`` is the caller's token for the map's state (the trainer's step and packet count):
        when it equals the previous call's, a view that call rendered from the same pose is not
        rendered again (a run's last scheduled evaluation and its final one share their views);
        ``None`` reuses nothing.
        """
        frame_ids, poses = mapper.keyframe_poses()
        if len(frame_ids) == 0:
            raise RuntimeError("evaluation: the mapper holds no keyframe")
        sim3, result = self.alignment(frame_ids, poses)
        count = self.config.max_views if final else self.config.schedule_views
        to_map = sim3.inverse()
        views: dict[str, list[tuple[int, torch.Tensor]]] = {}
        if "train_views" in self.config.protocols:
            pose_of = dict(zip(frame_ids.tolist(), poses))
            views["train_views"] = [(i, pose_of[i]) for i in spread(sorted(pose_of), count)]
        if "held_out" in self.config.protocols:
            keyframes = set(frame_ids.tolist())
            gt_poses = self.sequence.ground_truth.poses
            candidates = [
                i for i in range(0, len(self.sequence), max(1, self.config.held_out_stride))
                if i not in keyframes and np.isfinite(gt_poses[i]).all()
            ]
            views["held_out"] = [(i, self.ground_truth_pose_in_map(i, to_map)) for i in spread(candidates, count)]
        if self.novel is not None:
            views["novel_views"] = [(v, self.ground_truth_pose_in_map(v, to_map, novel=True))
                                    for v in spread(list(range(len(self.novel))), count)]
        if map_state is None or map_state != self._renders_state:
            self._renders.clear()
        self._renders_state = map_state
        stride = 1 if final else self.config.schedule_pixel_stride
        for protocol, pairs in views.items():
            if pairs:
                result[protocol] = self._score(mapper, protocol, pairs, result["sim3_scale"], stride)
            elif final:
                log.warning("eval: no %s view to render (every candidate is a keyframe or has no ground-truth pose); "
                            "the protocol is missing from this run's results", protocol)
        return result

    def _score(self, mapper: Mapper, protocol: str, pairs: list[tuple[int, torch.Tensor]], scale: float | None,
               stride: int) -> dict:
        """Scores of ``protocol``'s views ``pairs`` (index, map-frame c2w) at every ``stride``-th
        pixel, reusing a kept render of the same view from the same pose at the same stride; depth
        is scored only with a ``scale`` (map units to metres)."""
        intrinsics, first = self.intrinsics.subsampled(stride), stride // 2
        per_frame: dict[str, list[float]] = {"psnr": [], "ssim": [], "depth_l1_cm": [], "depth_l1_covered_cm": [],
                                             "depth_coverage": []}
        for index, c2w in pairs:
            rgb, depth = (image[first::stride, first::stride] for image in self._ground_truth_view(protocol, index))
            c2w = c2w.float()
            kept = self._renders.get((protocol, index, stride))
            render = kept[1] if kept is not None and torch.equal(kept[0], c2w) else mapper.render(c2w, intrinsics)
            self._renders[(protocol, index, stride)] = (c2w, render)
            pred_rgb = render.rgb.to(self.device).float().clamp(0, 1)
            per_frame["psnr"].append(psnr(pred_rgb, rgb))
            # A view subsampled below SSIM's window has none (the final evaluation's full views do).
            per_frame["ssim"].append(ssim(pred_rgb, rgb) if min(rgb.shape[:2]) >= SSIM_MIN_SIDE else None)
            if scale is not None and (depth > 0).any():
                for key, value in depth_errors(render.depth.to(self.device) * scale, depth).items():
                    per_frame[key].append(value)
        # A frame with nothing covered has no covered L1: averaged over the frames that have one.
        summary = {key: float(np.mean(kept)) if (kept := [v for v in values if v is not None]) else None
                   for key, values in per_frame.items()}
        return {**summary, "frames": [i for i, _ in pairs], "per_frame": per_frame}
