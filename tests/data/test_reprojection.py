"""Depth of frame i warped through the ground-truth poses into frame j agrees with frame j's depth,
for every format (the same generated scene written in each) and on the real TUM clip."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from nerfslam.config.registry import build
from nerfslam.data.formats.replica import ReplicaConfig
from nerfslam.data.formats.transforms import TransformsConfig, write_transforms
from nerfslam.data.formats.tum import TUMConfig, write_tum

PAIRS = [(0, 1), (0, 3), (2, 7)]
TUM_CLIP = Path(__file__).resolve().parents[3] / "shared" / "data" / "tum_fr3_teddy"


def _median_residuals(reprojection_residuals, sequence, pairs=PAIRS) -> list[float]:
    gt = sequence.ground_truth
    out = []
    for i, j in pairs:
        residuals = reprojection_residuals(gt.depth(i), gt.depth(j), sequence.intrinsics, gt.poses[i], gt.poses[j])
        assert residuals.size > 0.3 * sequence.intrinsics.width * sequence.intrinsics.height
        out.append(float(np.median(residuals)))
    return out


def _replica(path, **kw):
    return build("dataset", ReplicaConfig(name="replica", path=str(path), **kw))


def test_replica_reprojection(residuals, tiny_scene):
    assert max(_median_residuals(residuals, _replica(tiny_scene))) < 0.01


@pytest.mark.parametrize("width", [48, 96])
def test_replica_reprojection_resized(residuals, tiny_scene, width):
    """Resizing (down by 3/4, up by 3/2) scales the intrinsics consistently with the resampled depth."""
    sequence = _replica(tiny_scene, width=width)
    assert (sequence.intrinsics.width, sequence.intrinsics.height) == (width, width * 3 // 4)
    assert max(_median_residuals(residuals, sequence)) < 0.01


def test_wrong_pose_breaks_reprojection(residuals, tiny_scene):
    """The check can fail: a pose 5 cm off along the view gives several times the bound."""
    sequence = _replica(tiny_scene)
    gt = sequence.ground_truth
    moved = gt.poses[0].copy()
    moved[:3, 3] += 0.05 * moved[:3, 2]
    errors = residuals(gt.depth(0), gt.depth(3), sequence.intrinsics, moved, gt.poses[3])
    assert np.median(errors) > 0.03


def test_tum_reprojection(residuals, tiny_scene, tmp_path):
    source = _replica(tiny_scene)
    write_tum(tmp_path / "tum", source)
    K = source.intrinsics
    sequence = build("dataset", TUMConfig(name="tum", path=str(tmp_path / "tum"), fx=K.fx, fy=K.fy, cx=K.cx,
                                          cy=K.cy, image_width=K.width, image_height=K.height))
    assert max(_median_residuals(residuals, sequence)) < 0.01


def test_transforms_reprojection(residuals, tiny_scene, tmp_path):
    source = _replica(tiny_scene)
    write_transforms(tmp_path / "nerf", source, source.intrinsics)
    sequence = build("dataset", TransformsConfig(name="transforms", path=str(tmp_path / "nerf")))
    assert max(_median_residuals(residuals, sequence)) < 0.01


@pytest.mark.skipif(not TUM_CLIP.is_dir(), reason="the TUM fr3/teddy clip is not in ../shared/data")
def test_tum_real_clip_reprojection(residuals):
    """Real Kinect depth against motion-capture poses.  The depth is another sensor than the mocap,
    noisy (about 1-2 % of depth), 20 ms apart from the RGB timestamps the poses are interpolated at
    and imperfectly registered, so the bound is 2 cm rather than 1 cm (measured: 5-7 mm medians at
    about 2.5 m); invalid depth (0) is masked.  A wrong pose (another frame's, 11 cm measured) must
    exceed it three times over."""
    sequence = build("dataset", TUMConfig(name="tum", path=str(TUM_CLIP), stop=40, width=320))
    medians = _median_residuals(residuals, sequence, pairs=[(0, 2), (10, 14), (30, 35)])
    assert max(medians) < 0.02, medians
    gt = sequence.ground_truth
    wrong = residuals(gt.depth(10), gt.depth(14), sequence.intrinsics, gt.poses[10], gt.poses[30])
    assert np.median(wrong) > 3 * 0.02
