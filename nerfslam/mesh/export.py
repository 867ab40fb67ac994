"""A run's map as a coloured triangle mesh in the world frame (``nerfslam-exp export RUN_DIR``).

The mapper's mesh (:meth:`Mapper.mesh`: marching cubes of the NeRF's density, the fusion mappers'
TSDF surface) is in the tracker's map frame.  Where the sequence has ground-truth poses it is moved
by the run's Sim(3) (the alignment of the keyframe poses to ground truth that the evaluation uses,
:meth:`nerfslam.eval.protocols.Evaluator.alignment`) into the world frame, in metres; otherwise it
stays in the map frame and map units.  Faces no keyframe saw are dropped
(:mod:`nerfslam.mesh.visibility`).  The PLY (binary, RGBA vertex colours) gets a sidecar JSON of the
same name saying which frame and units it is in, the Sim(3), and how it was made.
"""

from __future__ import annotations

import dataclasses
import io
import json
import logging
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
import trimesh

from nerfslam.atomic import atomic_write
from nerfslam.geometry.align import Sim3
from nerfslam.geometry.camera import Intrinsics
from nerfslam.mesh.visibility import DEPTH_TOLERANCE, cull_unseen

if TYPE_CHECKING:
    from nerfslam.eval.protocols import Evaluator
    from nerfslam.interfaces import Mapper

log = logging.getLogger(__name__)

MESH_FILE = "mesh_world.ply"
"""What a run writes with ``log.save_mesh: true``, and ``export`` writes by default."""
DEFAULT_RESOLUTION = 256
"""Marching-cubes points along the longest side of the NeRF's box."""


@dataclasses.dataclass
class WorldMesh:
    """A map's mesh, culled to what its keyframes saw.

    Attributes:
        mesh: vertex-coloured triangles.
        to_world: the Sim(3) applied to the map's mesh, or None (it is in the map frame).
        keyframe_c2w: ``(K, 4, 4)`` float64 keyframe poses in the mesh's frame.
        faces_before_culling: faces of the mapper's mesh before culling.
    """

    mesh: trimesh.Trimesh
    to_world: Sim3 | None
    keyframe_c2w: np.ndarray
    faces_before_culling: int

    @property
    def frame(self) -> str:
        return "map" if self.to_world is None else "world"

    @property
    def units(self) -> str:
        return "map units" if self.to_world is None else "m"

    def description(self) -> dict:
        """What the sidecar JSON records."""
        return {
            "frame": self.frame, "units": self.units,
            "map_to_world_sim3": None if self.to_world is None else self.to_world.matrix().tolist(),
            "vertices": len(self.mesh.vertices), "faces": len(self.mesh.faces),
            "faces_before_culling": self.faces_before_culling, "keyframes": len(self.keyframe_c2w),
            "culling": f"faces whose three vertices a keyframe saw (frustum, and no more than "
                       f"{DEPTH_TOLERANCE:.0%} of the depth behind the mesh's first hit)",
        }


def world_mesh(map_mesh: trimesh.Trimesh, keyframe_c2w: np.ndarray | torch.Tensor, intrinsics: Intrinsics,
               to_world: Sim3 | None) -> WorldMesh:
    """``map_mesh`` (map frame) moved by ``to_world`` (None: left in the map frame) and culled
    against the keyframes ``keyframe_c2w (K, 4, 4)`` (map frame) seen with ``intrinsics``."""
    poses = torch.as_tensor(np.asarray(keyframe_c2w, dtype=np.float64))
    mesh = map_mesh.copy()
    if to_world is not None:
        poses = to_world.apply_poses(poses)
        if len(mesh.vertices):
            mesh.vertices = to_world.apply_points(torch.as_tensor(np.asarray(mesh.vertices, dtype=np.float64))).numpy()
    poses = poses.numpy()
    return WorldMesh(cull_unseen(mesh, poses, intrinsics), to_world, poses, len(map_mesh.faces))


def write_mesh(world: WorldMesh, path: Path, provenance: dict | None = None) -> Path:
    """Write ``world.mesh`` as a binary PLY at ``path`` and its description (plus ``provenance``) as
    ``path`` with suffix ``.json``, both atomically; returns ``path``."""
    path = Path(path)
    buffer = io.BytesIO()
    world.mesh.export(buffer, file_type="ply")
    atomic_write(path, buffer.getvalue())
    atomic_write(path.with_suffix(".json"), json.dumps({**world.description(), **(provenance or {})}, indent=2))
    return path


def saved_map_mesh(run_dir: Path, resolution: int = DEFAULT_RESOLUTION) -> trimesh.Trimesh:
    """The map of a finished run as a mesh in its map frame: marching cubes of the saved NeRF
    (``nerf_mapper.ckpt``) at ``resolution``, or the fusion mappers' ``mesh.ply`` (whose voxel grid
    fixed its resolution)."""
    from nerfslam.mapping.nerf.mapper import NeRFMapper

    run_dir = Path(run_dir)
    if (run_dir / "nerf_mapper.ckpt").is_file():
        return NeRFMapper.load(run_dir).mesh(resolution)
    if (run_dir / "mesh.ply").is_file():
        return trimesh.load(run_dir / "mesh.ply", force="mesh", process=False)
    raise FileNotFoundError(f"{run_dir}: neither nerf_mapper.ckpt nor mesh.ply; the run must be made with "
                            "log.save_mapper: true")


def saved_keyframes(run_dir: Path, timestamps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The keyframes of ``run_dir/trajectory.txt``: ``(frame_ids (K,), c2w (K, 4, 4))`` in the map
    frame, frame ids found by matching the stamps to the sequence's ``timestamps (N,)``."""
    from nerfslam.data.formats.tum import read_tum_trajectory

    path = Path(run_dir) / "trajectory.txt"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not found; the run has not finished")
    stamps, poses = read_tum_trajectory(path)
    ids = np.abs(timestamps[None, :] - stamps[:, None]).argmin(axis=1) if len(stamps) else np.empty(0, int)
    off = np.abs(timestamps[ids] - stamps) > 1e-5  # the file holds 6 decimals
    if off.any():
        raise ValueError(f"{path}: keyframe stamp {stamps[off][0]:.6f} s is no frame of the run's sequence")
    return ids, poses


def finish_run_mesh(mapper: Mapper, evaluator: Evaluator, resolution: int, path: Path | None,
                    score: bool) -> dict:
    """At the end of a run: the mapper's mesh in the world frame (see the module docstring), written
    to ``path`` unless None, and scored against the ground-truth mesh when ``score`` and the dataset
    has one.  Returns the metrics to add: ``{"mesh": {accuracy_cm, completion_cm, completion_ratio}}``,
    or ``{"mesh_error": reason}`` when meshing or scoring failed (the run goes on without them)."""
    from nerfslam.eval.mesh_metrics import score_mesh

    try:
        frame_ids, poses = mapper.keyframe_poses()
        to_world, _ = evaluator.alignment(frame_ids, poses)
        world = world_mesh(mapper.mesh(resolution), poses, evaluator.sequence.intrinsics, to_world)
        if path is not None:
            write_mesh(world, path, {"resolution": resolution})
        scores = score_mesh(world.mesh, evaluator.sequence.ground_truth, frame_ids.numpy()) if score else None
    except Exception as error:  # noqa: BLE001 - a mesh that cannot be made must not cost the run
        log.exception("mesh export or scoring failed")
        return {"mesh_error": f"{type(error).__name__}: {error}"}
    if scores is not None:
        log.info("mesh: accuracy %.2f cm, completion %.2f cm, completion ratio %.1f %%", scores["accuracy_cm"],
                 scores["completion_cm"], scores["completion_ratio"])
    return {} if scores is None else {"mesh": scores}


def export_run(run_dir: Path, resolution: int = DEFAULT_RESOLUTION, out: Path | None = None) -> Path:
    """Export a finished run's map (see the module docstring) to ``out`` (default
    ``run_dir/mesh_world.ply``); returns the PLY's path."""
    from nerfslam.config.schema import EvalConfig
    from nerfslam.eval.protocols import Evaluator
    from nerfslam.viz.run_files import open_sequence

    run_dir = Path(run_dir)
    map_mesh = saved_map_mesh(run_dir, resolution)
    sequence = open_sequence(run_dir)
    frame_ids, poses = saved_keyframes(run_dir, np.asarray(sequence.timestamps))
    to_world, alignment = None, {}
    if np.isfinite(sequence.ground_truth.poses[frame_ids]).all(axis=(1, 2)).any():
        to_world, alignment = Evaluator(sequence, EvalConfig(protocols=[])).alignment(
            torch.as_tensor(frame_ids), torch.as_tensor(poses))
    world = world_mesh(map_mesh, poses, sequence.intrinsics, to_world)
    provenance = {"run": str(run_dir), "resolution": resolution, **{k: v for k, v in alignment.items()
                                                                     if k in ("alignment_error", "sim3_scale")}}
    return write_mesh(world, Path(out) if out is not None else run_dir / MESH_FILE, provenance)
