"""The dense tracker's two-view start on motions that mislead an essential matrix: it waits for a
translation the flow determines, and the trajectory it then tracks is not mirrored (translation
against rotation) or garbage; and what it does when the view stalls or cuts away mid-sequence."""

import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from nerfslam.config.registry import build, lookup
from nerfslam.eval.metrics import ate_rmse, trajectory_length
from synthetic_ba import BUILT_FOR, camera, planes_frames

TUM_CLIP = Path(__file__).resolve().parents[3] / "shared" / "data" / "tum_fr3_teddy"


def track(intrinsics, frames, **config):
    tracker = build("tracker", lookup("tracker", "dense_ba").config_cls(**config), intrinsics=intrinsics, seed=0)
    first_packet = None
    for frame in frames:
        packet = tracker.track(frame.observation() if hasattr(frame, "observation") else frame)
        first_packet = first_packet or packet
    tracker.finish()
    return tracker, first_packet


MIRRORED_DEG = 15.0
"""A trajectory mirrored against its rotation is ~180 deg off after aligning the positions; one that
is tracked is a few degrees off."""


def mirror_and_ate(tracker, gt_c2w: np.ndarray) -> tuple[float, float, float]:
    """After aligning the keyframe positions (Sim(3)): the largest orientation error (deg), the ATE
    and the ground-truth path length (m)."""
    ids, poses = tracker.trajectory()
    gt = gt_c2w[ids.numpy()]
    rmse, sim3 = ate_rmse(poses[:, :3, 3].double(), torch.as_tensor(gt[:, :3, 3]))
    rotation = sim3.rotation.numpy()
    errors = [Rotation.from_matrix(g[:3, :3].T @ rotation @ p[:3, :3].double().numpy()).magnitude() for g, p in zip(gt, poses)]
    return float(np.degrees(max(errors))), rmse, float(trajectory_length(torch.as_tensor(gt[:, :3, 3])))


def test_a_start_in_pure_rotation_waits_for_translation():
    """Ten frames turning in place (no translation to determine), then a sideways slide: the start
    uses a frame of the slide, and the trajectory follows the camera."""
    poses = [camera([0.0, 0.015 * k, 0.0], [0.0, 0.0, 0.0]) for k in range(10)]
    poses += [camera([0.0, 0.135 + 0.004 * k, 0.0], [0.03 * k, 0.002 * k**1.5, 0.01 * k]) for k in range(1, 25)]
    intrinsics, frames = planes_frames(poses, 320, 240)  # an 80 x 60 BA grid: 40 x 30 is too coarse to start
    tracker, first = track(intrinsics, frames)
    assert first is not None and int(first.frame_ids[-1]) >= 10
    worst_deg, ate, length = mirror_and_ate(tracker, np.stack(poses))
    assert worst_deg < MIRRORED_DEG and ate < 0.03 * length


def test_forward_then_backward_motion_is_not_mirrored():
    poses = [camera([0.0, 0.05 * np.sin(k / 6), 0.0], [0.1 * np.sin(k / 8), 0.0, 0.04 * k]) for k in range(20)]
    poses += [camera([0.0, 0.05 * np.sin((40 - k) / 6), 0.0], [0.1 * np.sin((40 - k) / 8), 0.0, 0.04 * (40 - k)])
              for k in range(21, 40)]
    intrinsics, frames = planes_frames(poses)
    tracker, first = track(intrinsics, frames)
    worst_deg, ate, length = mirror_and_ate(tracker, np.stack(poses))
    assert worst_deg < MIRRORED_DEG and ate < 0.03 * length


@pytest.mark.parametrize("turn", [1.0, -1.0])
def test_a_sideways_pan_is_not_mirrored(turn):
    """Turning about the vertical while sliding sideways, either way round: the rotation and the
    translation make similar flow (the bas-relief ambiguity), which a start can split the wrong way."""
    poses = [camera([0.0, -0.25 + turn * 0.02 * k, 0.0], [-0.3 + 0.025 * k, 0.02 * np.sin(k / 4), 0.0]) for k in range(30)]
    intrinsics, frames = planes_frames(poses, 320, 240)  # on a 40 x 30 BA grid one way never starts
    tracker, first = track(intrinsics, frames)
    assert first is not None
    worst_deg, ate, length = mirror_and_ate(tracker, np.stack(poses))
    assert worst_deg < MIRRORED_DEG and ate < 0.03 * length


def test_a_frozen_camera_in_the_middle_adds_no_keyframe_and_keeps_the_track():
    """Ten copies of one frame in the middle (a stalled camera or a repeated image)."""
    poses = [camera([0.0, 0.01 * k, 0.0], [-0.5 + 0.04 * k, 0.1 * np.sin(k / 5), 0.01 * k]) for k in range(26)]
    intrinsics, frames = planes_frames(poses)
    frames = frames[:13] + [dataclasses.replace(frames[12], index=13 + i) for i in range(10)] + \
        [dataclasses.replace(f, index=f.index + 10) for f in frames[13:]]
    gt = np.stack([f.c2w for f in frames])
    tracker, _ = track(intrinsics, frames)
    ids, _ = tracker.trajectory()
    assert not any(13 <= i < 23 for i in ids.tolist())
    worst_deg, ate, length = mirror_and_ate(tracker, gt)
    assert worst_deg < MIRRORED_DEG and ate < 0.03 * length


def cut_sequence():
    """13 frames sliding along a path, 6 of a view far from it (a cut, a jump), the other 13."""
    poses = [camera([0.0, 0.01 * k, 0.0], [-0.5 + 0.04 * k, 0.1 * np.sin(k / 5), 0.01 * k]) for k in range(26)]
    intrinsics, frames = planes_frames(poses)
    _, cut = planes_frames([camera([0.0, 0.72 + 0.01 * i, 0.0], [0.28 + 0.04 * i, 0.0, 0.12]) for i in range(6)])
    frames = frames[:13] + [dataclasses.replace(f, index=13 + i) for i, f in enumerate(cut)] + \
        [dataclasses.replace(f, index=f.index + 6) for f in frames[13:]]
    return intrinsics, frames


def test_a_cut_in_the_middle_loses_tracking_adds_no_keyframe_and_tracking_recovers(caplog):
    """Six frames of a view far from the path in the middle (a cut, a jump): the flow from the
    newest keyframe to one of them is a keyframe's worth of motion but fails its forward-backward
    check, so tracking is lost, they add no keyframe, and tracking picks up again when the view
    returns.  With the checks off, that frame becomes a keyframe and the trajectory is garbage.

    Run with the RANSAC start and half-resolution flow the scene was built for (at the defaults a
    cut frame passes this check: the next test)."""
    intrinsics, frames = cut_sequence()
    gt = np.stack([f.c2w for f in frames])
    with caplog.at_level("WARNING", logger="nerfslam.tracking.dense_ba"):
        tracker, _ = track(intrinsics, frames, **BUILT_FOR)
    ids = tracker.trajectory()[0].tolist()
    assert not any(13 <= i < 19 for i in ids) and max(ids) >= 25
    assert "tracking lost at frame 1" in caplog.text and "tracking recovered at frame" in caplog.text
    worst_deg, ate, length = mirror_and_ate(tracker, gt)
    assert worst_deg < MIRRORED_DEG and ate < 0.03 * length
    unchecked, _ = track(intrinsics, frames, lost_min_consistent=0.0, **BUILT_FOR)
    worst_deg, ate, length = mirror_and_ate(unchecked, gt)
    assert any(13 <= i < 19 for i in unchecked.trajectory()[0].tolist())
    assert worst_deg > MIRRORED_DEG or ate > 0.03 * length


def test_a_jump_whose_flow_passes_the_check_but_no_motion_explains_is_not_placed(caplog):
    """The cut with the residual check on (``lost_max_residual_px: 0.5``): the last cut frame's flow
    from keyframe 9 passes the forward-backward check, but placed by motion-only BA the window's
    depths explain it to 1.4 px at the median (true keyframes: 0.03-0.15 px), so it is not added,
    and the track is that of the sequence without the cut.  Without the check (the default) it
    becomes a keyframe and the trajectory is garbage (mirrored).  On the 40x30 BA grid the scene was
    built on (its 160x120 frames now get an 80x60 one, where a cut frame is placed against keyframe 8)."""
    intrinsics, frames = cut_sequence()
    gt = np.stack([f.c2w for f in frames])
    with caplog.at_level("WARNING", logger="nerfslam.tracking.dense_ba"):
        tracker, _ = track(intrinsics, frames, lost_max_residual_px=0.5, ba_min_width=40)  # the grid it was built on
    ids = tracker.trajectory()[0].tolist()
    assert not any(13 <= i < 19 for i in ids) and max(ids) >= 25
    assert re.search(r"tracking lost at frame 1\d: placed against keyframe \d+, its flow is explained to", caplog.text)
    assert "tracking recovered at frame" in caplog.text
    worst_deg, ate, length = mirror_and_ate(tracker, gt)
    assert worst_deg < MIRRORED_DEG and ate < 0.03 * length
    unchecked, _ = track(intrinsics, frames, ba_min_width=40)
    worst_deg, ate, length = mirror_and_ate(unchecked, gt)
    assert any(13 <= i < 19 for i in unchecked.trajectory()[0].tolist())
    assert worst_deg > MIRRORED_DEG or ate > 0.03 * length


def test_a_jump_back_along_the_path_relocalises_against_an_older_keyframe(caplog):
    """With the residual check on: the camera slides 26 frames, then jumps back to its ninth pose
    and slides again; the newest keyframe (25) does not explain the returning view, an older
    keyframe of the window does, and tracking recovers against it well before the camera is back at
    keyframe 25's view (frame 40)."""
    poses = [camera([0.0, 0.01 * k, 0.0], [-0.5 + 0.04 * k, 0.1 * np.sin(k / 5), 0.01 * k]) for k in range(26)]
    poses += poses[8:]
    intrinsics, frames = planes_frames(poses)
    with caplog.at_level("WARNING", logger="nerfslam.tracking.dense_ba"):
        tracker, _ = track(intrinsics, frames, lost_max_residual_px=0.5, ba_min_width=40)  # the grid it was built on
    recovered = re.search(r"tracking recovered at frame (\d+) against keyframe (\d+)", caplog.text)
    assert recovered and int(recovered.group(1)) < 40 and int(recovered.group(2)) < 25
    assert max(tracker.trajectory()[0].tolist()) > 40
    worst_deg, ate, length = mirror_and_ate(tracker, np.stack(poses))
    assert worst_deg < MIRRORED_DEG and ate < 0.03 * length


@pytest.mark.skipif(not TUM_CLIP.is_dir(), reason="the TUM fr3/teddy clip is not in ../shared/data")
def test_the_real_clip_played_backwards_is_not_mirrored(tmp_path):
    """The shared TUM teddy clip in reverse order, restamped at 30 Hz, each frame keeping its pose:
    its first frames have too little baseline for their essential matrix, whose translation came
    out reversed and mirrored the whole trajectory (176 deg off after aligning the positions)."""
    lines = [line.split() for line in (TUM_CLIP / "associations.txt").read_text().splitlines()
             if line.strip() and not line.startswith("#")]
    gt = np.loadtxt(TUM_CLIP / "groundtruth.txt", comments="#")
    rgb, depth, poses = [], [], []
    for k, (stamp, rgb_path, _, depth_path) in enumerate(reversed(lines)):
        new = 1000.0 + k / 30.0
        rgb.append(f"{new:.6f} {TUM_CLIP / rgb_path}")
        depth.append(f"{new:.6f} {TUM_CLIP / depth_path}")
        poses.append(f"{new:.6f} " + " ".join(map(str, gt[np.abs(gt[:, 0] - float(stamp)).argmin(), 1:])))
    for name, rows in (("rgb.txt", rgb), ("depth.txt", depth), ("groundtruth.txt", poses)):
        (tmp_path / name).write_text("\n".join(rows) + "\n")
    tum = lookup("dataset", "tum")
    sequence = build("dataset", tum.config_cls(name="tum", path=str(tmp_path), camera="fr3", width=320, height=240))
    tracker, _ = track(sequence.intrinsics, sequence.observations())
    worst_deg, ate, length = mirror_and_ate(tracker, sequence.ground_truth.poses)
    assert worst_deg < MIRRORED_DEG and ate < 0.05 * length


def test_least_median_squares_finds_the_translation_that_precise_flow_at_a_small_baseline_hides_from_ransac():
    """Flow precise to 0.02 BA px over a 5 cm baseline at 1.5-3 m: a wide family of essential
    matrices fits every vector within RANSAC's 0.5 px, and RANSAC returns translations up to tens of
    degrees off; least median of squares (``init_estimator: lmeds``) has no threshold to hide in."""
    from nerfslam.geometry.camera import Intrinsics

    intrinsics = Intrinsics(fx=160.0, fy=160.0, cx=160.0, cy=120.0, width=320, height=240)
    angle = np.radians(1.0)
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    t = np.array([0.05, 0.0, 0.0])
    errors = {}
    for estimator in ("ransac", "lmeds"):
        tracker = build("tracker", lookup("tracker", "dense_ba").config_cls(init_estimator=estimator), intrinsics=intrinsics)
        K = tracker.ba_intrinsics.K
        errors[estimator] = []
        for seed in range(6):
            rng = np.random.default_rng(seed)
            pixels = np.c_[rng.uniform(0, 80, 1500), rng.uniform(0, 60, 1500)]
            points = np.c_[pixels, np.ones(1500)] @ np.linalg.inv(K).T * rng.uniform(1.5, 3.0, 1500)[:, None]
            seen = (points @ R.T + t) @ K.T
            _, t_est, _ = tracker._essential_pose(pixels, seen[:, :2] / seen[:, 2:] + rng.normal(0, 0.02, (1500, 2)))
            errors[estimator].append(np.degrees(np.arccos(np.clip(t_est @ t / np.linalg.norm(t), -1, 1))))
    assert max(errors["lmeds"]) < 5.0
    assert max(errors["ransac"]) > 30.0  # the failure the option exists for
