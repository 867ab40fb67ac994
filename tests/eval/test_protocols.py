"""The evaluator's monocular path, against a case built by hand: a textured wall mapped in a frame
that is the world moved by a known Sim(3) (scale 0.5), so that every protocol must bring poses into
the map and depths back to metres to find the map exact."""

import math

import numpy as np
import pytest
import torch

from nerfslam.config.schema import EvalConfig
from nerfslam.eval.protocols import Evaluator
from nerfslam.geometry.align import Sim3
from nerfslam.geometry.camera import Intrinsics
from nerfslam.geometry.lie import se3_exp, so3_exp
from nerfslam.interfaces import Frame, Render

K = Intrinsics(20.0, 20.0, 11.5, 8.5, 24, 18)
WALL_Z = 3.0
"""The wall is the world plane z = 3, facing cameras that look along +z."""
WORLD_TO_MAP = Sim3(0.5, so3_exp(torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64)),
                    torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64))


def colour(points: np.ndarray) -> np.ndarray:
    """The wall's texture at world points ``(..., 3)``: ``(..., 3)`` in [0, 1]."""
    x, y = points[..., 0], points[..., 1]
    return np.stack([0.5 + 0.4 * np.sin(3 * x), 0.5 + 0.4 * np.cos(2 * y), 0.5 + 0.2 * np.sin(x + y)], -1)


def view_of_wall(c2w_world: np.ndarray, intrinsics: Intrinsics = K) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth seen from world pose ``c2w (4, 4)``: rgb ``(H, W, 3)`` and z-depth (metres)."""
    rays = intrinsics.rays(dtype=torch.float64).numpy() @ c2w_world[:3, :3].T  # unit camera z
    t = (WALL_Z - c2w_world[2, 3]) / rays[..., 2]
    hits = c2w_world[:3, 3] + t[..., None] * rays
    return colour(hits).astype(np.float32), t.astype(np.float32)


def world_poses(count: int, seed: int) -> np.ndarray:
    """Cameras 1-2 m in front of the wall, looking at it, moved about and turned a little."""
    gen = torch.Generator().manual_seed(seed)
    poses = []
    for _ in range(count):
        twist = torch.cat([0.1 * torch.randn(3, generator=gen, dtype=torch.float64),
                           torch.randn(3, generator=gen, dtype=torch.float64) * torch.tensor([0.4, 0.3, 0.2],
                                                                                             dtype=torch.float64)])
        poses.append(se3_exp(twist).numpy())
    return np.stack(poses)


class WallSequence:
    """The frames of ``poses`` with their ground truth (what the evaluator reads)."""

    def __init__(self, poses: np.ndarray, novel: "WallSequence | None" = None):
        self.name, self.intrinsics = "wall", K
        self.ground_truth = type("GT", (), {"poses": poses, "novel_views": novel})()

    def __len__(self) -> int:
        return len(self.ground_truth.poses)

    def __getitem__(self, i: int) -> Frame:
        rgb, depth = view_of_wall(self.ground_truth.poses[i])
        return Frame(i, i / 30.0, rgb, depth, self.ground_truth.poses[i], K)


class MapOfWall:
    """An exact map of the wall, in the map frame: renders the wall moved by WORLD_TO_MAP (map units)."""

    def __init__(self, keyframe_ids: list[int], world: np.ndarray):
        self.ids = torch.tensor(keyframe_ids)
        self.poses = WORLD_TO_MAP.apply_poses(torch.from_numpy(world[keyframe_ids])).float()

    def keyframe_poses(self):
        return self.ids, self.poses

    def render(self, c2w_map: torch.Tensor, intrinsics: Intrinsics) -> Render:
        to_world = WORLD_TO_MAP.inverse()
        c2w_world = to_world.apply_poses(c2w_map.double()[None])[0].numpy()
        rgb, depth_m = view_of_wall(c2w_world)
        return Render(rgb=torch.from_numpy(rgb), depth=torch.from_numpy(depth_m) * WORLD_TO_MAP.scale)


def test_monocular_map_is_scored_exact_on_every_protocol():
    world = world_poses(20, seed=0)
    novel = WallSequence(world_poses(3, seed=1))
    sequence = WallSequence(world, novel)
    keyframes = [0, 4, 8, 12, 16]
    evaluator = Evaluator(sequence, EvalConfig(protocols=["train_views", "held_out", "novel_views"], held_out_stride=1))
    result = evaluator.evaluate(MapOfWall(keyframes, world))
    assert result["sim3_scale"] == pytest.approx(1 / WORLD_TO_MAP.scale, rel=1e-6)
    assert result["ate_rmse_cm"] == pytest.approx(0.0, abs=1e-4) and "alignment_error" not in result
    for protocol, frames in (("train_views", keyframes), ("held_out", [i for i in range(20) if i not in keyframes]),
                             ("novel_views", [0, 1, 2])):
        scores = result[protocol]
        assert scores["frames"] == frames
        assert scores["depth_l1_cm"] == pytest.approx(0.0, abs=1e-3), protocol  # map units * scale = metres
        assert scores["depth_coverage"] == 1.0 and scores["psnr"] > 60, protocol


def test_a_mirrored_map_is_still_scored_and_says_why_it_was_not_aligned():
    world = world_poses(20, seed=0)
    mapper = MapOfWall([0, 4, 8, 12, 16], world)
    mirrored = mapper.poses.clone()
    mirrored[:, :3, 3] = 2 * mirrored[:, :3, 3].mean(0) - mirrored[:, :3, 3]  # centres through their mean
    mapper.poses = mirrored
    result = Evaluator(WallSequence(world), EvalConfig(protocols=["train_views", "held_out"])).evaluate(mapper)
    assert "mirrored" in result["alignment_error"] and "camera centres' Sim(3)" in result["alignment_error"]
    assert math.isfinite(result["held_out"]["psnr"]) and result["ate_rmse_cm"] > 0


class CountingMap(MapOfWall):
    """MapOfWall that counts its renders."""

    renders = 0

    def render(self, c2w_map: torch.Tensor, intrinsics: Intrinsics) -> Render:
        self.renders += 1
        return super().render(c2w_map, intrinsics)


def test_views_of_an_unchanged_map_are_rendered_once():
    """The scheduled evaluation at a run's last step and the final one (same map state) share their
    views: the final one renders only the views the scheduled one did not, and scores as if it had
    rendered all; another state renders everything again, a moved pose its views, no state everything."""
    world = world_poses(20, seed=0)
    sequence = WallSequence(world, WallSequence(world_poses(6, seed=1)))
    config = EvalConfig(protocols=["train_views", "held_out", "novel_views"], held_out_stride=1, max_views=4, schedule_views=2,
                        schedule_pixel_stride=1)  # only full renders are shared (and MapOfWall renders full size)
    mapper = CountingMap([0, 3, 6, 9, 12, 15, 18], world)

    def renders_of(evaluator, **kwargs):
        before = mapper.renders
        metrics = evaluator.evaluate(mapper, **kwargs)
        return mapper.renders - before, metrics

    count, alone = renders_of(Evaluator(sequence, config))
    assert count == 12  # 4 views per protocol
    evaluator = Evaluator(sequence, config)
    assert renders_of(evaluator, final=False, map_state=(7, 1))[0] == 6
    count, final = renders_of(evaluator, final=True, map_state=(7, 1))
    assert count == 6 and final == alone  # the first and last view of each protocol were rendered already
    assert renders_of(evaluator, final=True, map_state=(8, 1))[0] == 12
    mapper.poses = mapper.poses.clone()
    mapper.poses[0, 0, 3] += 0.1  # keyframe 0 moved, and the alignment with it: every aligned view's pose
    assert renders_of(evaluator, final=True, map_state=(8, 1))[0] == 1 + 4 + 4  # its train view, held-out, novel
    assert renders_of(evaluator, final=True)[0] == 12 and renders_of(evaluator, final=True)[0] == 12


class BlurryMapOfWall(MapOfWall):
    """A map of the wall that renders what ``intrinsics`` asks for, with colour and depth errors that
    vary across the image (so that which pixels are scored changes the scores)."""

    pixels = 0

    def render(self, c2w_map: torch.Tensor, intrinsics: Intrinsics) -> Render:
        self.pixels += intrinsics.width * intrinsics.height
        c2w_world = WORLD_TO_MAP.inverse().apply_poses(c2w_map.double()[None])[0].numpy()
        rgb, depth_m = view_of_wall(c2w_world, intrinsics)
        # Errors that change from one pixel to the next (the rays are 0.05 apart in x and y).
        ray = intrinsics.unproject(*np.meshgrid(np.arange(intrinsics.width), np.arange(intrinsics.height)))
        rgb = np.clip(rgb + 0.2 * np.sin(40 * ray[..., :1] + 3), 0, 1).astype(np.float32)
        depth = depth_m * (1 + 0.1 * np.cos(50 * ray[..., 1] + 1) ** 2)
        return Render(rgb=torch.from_numpy(rgb), depth=torch.from_numpy(depth) * WORLD_TO_MAP.scale)


@pytest.mark.parametrize("stride", [2, 3])
def test_scheduled_evaluations_score_every_stride_th_pixel_of_the_full_render(stride):
    from nerfslam.eval.metrics import depth_errors, psnr

    world = world_poses(20, seed=0)
    sequence = WallSequence(world)
    config = EvalConfig(protocols=["train_views", "held_out"], held_out_stride=1, max_views=3, schedule_views=3,
                        schedule_pixel_stride=stride)
    mapper = BlurryMapOfWall([0, 5, 10, 15], world)
    evaluator = Evaluator(sequence, config)
    final = evaluator.evaluate(mapper, final=True, map_state=(1, 1))
    full_pixels = mapper.pixels
    scheduled = evaluator.evaluate(mapper, final=False, map_state=(1, 1))  # the final's renders are not reused
    first = stride // 2
    sub = K.subsampled(stride)
    assert mapper.pixels - full_pixels == 6 * sub.width * sub.height
    assert (sub.width, sub.height) == (len(range(first, 24, stride)), len(range(first, 18, stride)))
    for protocol in ("train_views", "held_out"):
        assert scheduled[protocol]["frames"] == final[protocol]["frames"]
        for k, index in enumerate(final[protocol]["frames"]):
            c2w = (mapper.poses[mapper.ids.tolist().index(index)] if protocol == "train_views"
                   else evaluator.ground_truth_pose_in_map(index, evaluator.alignment(*mapper.keyframe_poses())[0].inverse()))
            full = mapper.render(c2w.float(), K)
            truth_rgb, truth_depth = view_of_wall(world[index])
            cut = (slice(first, None, stride), slice(first, None, stride))
            pred_rgb = full.rgb[cut].clamp(0, 1)
            target_rgb = torch.from_numpy(truth_rgb)[cut]
            per_frame = scheduled[protocol]["per_frame"]
            assert per_frame["psnr"][k] == pytest.approx(psnr(pred_rgb, target_rgb), rel=1e-5)
            assert per_frame["ssim"][k] is None  # 12x9 or 8x6: smaller than SSIM's window
            expected = depth_errors(full.depth[cut] * final["sim3_scale"], torch.from_numpy(truth_depth)[cut])
            assert per_frame["depth_l1_cm"][k] == pytest.approx(expected["depth_l1_cm"], rel=1e-4)


def test_a_clip_without_ground_truth_poses_is_scored_on_its_colour_alone():
    """No keyframe has a ground-truth pose: the map's scale is unknown, so depth is not scored (in map
    units it would read as metres), held-out views cannot be placed, and PSNR of the train views
    stands."""
    world = world_poses(20, seed=0)
    mapper = MapOfWall([0, 4, 8, 12, 16], world)

    class UnposedWall(WallSequence):
        def __getitem__(self, i: int) -> Frame:
            rgb, depth = view_of_wall(world[i])
            return Frame(i, i / 30.0, rgb, depth, None, K)

    sequence = UnposedWall(np.full_like(world, np.nan))
    result = Evaluator(sequence, EvalConfig(protocols=["train_views", "held_out"])).evaluate(mapper)
    assert result["sim3_scale"] is None and "no keyframe has a ground-truth pose" in result["alignment_error"]
    assert "held_out" not in result
    assert result["train_views"]["depth_l1_cm"] is None and result["train_views"]["depth_coverage"] is None
    assert result["train_views"]["psnr"] > 60
