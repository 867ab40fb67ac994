"""Rendering a vertex-coloured mesh by ray casting: colour and z-depth per pixel."""

from __future__ import annotations

import numpy as np
import torch
import trimesh

from nerfslam.geometry.camera import Intrinsics
from nerfslam.interfaces import Render

try:  # Embree (a dependency on x86-64): builds and casts in a fraction of trimesh's own time
    from embreex import rtcore_scene
    from embreex.mesh_construction import TriangleMesh as EmbreeTriangles
except ImportError:  # pragma: no cover - depends on the install
    rtcore_scene = None


class MeshRenderer:
    """Casts one ray per pixel against ``mesh`` and shades the first hit.

    Colours are the barycentric interpolation of the hit triangle's vertex colours; depth is the
    z-depth of the hit, NaN where a ray hits nothing.  ``backend``: ``embree`` (embreex, called
    directly), ``trimesh`` (trimesh's pure-numpy intersector) or ``auto`` (embree when installed).
    """

    def __init__(self, mesh: trimesh.Trimesh, backend: str = "auto") -> None:
        if backend not in ("auto", "embree", "trimesh"):
            raise ValueError(f"mesh renderer backend must be auto, embree or trimesh, got {backend!r}")
        if backend == "embree" and rtcore_scene is None:
            raise ValueError("mesh renderer backend embree needs the embreex package (pip install embreex)")
        self.mesh = mesh
        self.backend = ("embree" if rtcore_scene is not None else "trimesh") if backend == "auto" else backend
        # Plain arrays: trimesh re-hashes its arrays on every cached-property access.
        self._triangles = np.asarray(mesh.vertices, dtype=np.float64)[np.asarray(mesh.faces)]
        self._colors = None
        if len(self._triangles):
            corners = np.asarray(mesh.faces)
            self._colors = np.asarray(mesh.visual.vertex_colors[:, :3], dtype=np.float64)[corners] / 255.0
            if self.backend == "embree":
                self._scene = rtcore_scene.EmbreeScene()
                EmbreeTriangles(self._scene, self._triangles.astype(np.float32))
            else:
                self._intersector = trimesh.ray.ray_triangle.RayMeshIntersector(mesh)

    def render(self, c2w: torch.Tensor | np.ndarray, intrinsics: Intrinsics) -> Render:
        """Render from camera-to-world ``c2w (4, 4)``: ``rgb (H, W, 3)`` (0 where nothing is hit) and
        ``depth (H, W)`` (NaN where nothing is hit), float32 CPU tensors."""
        h, w = intrinsics.height, intrinsics.width
        rgb = np.zeros((h * w, 3), dtype=np.float32)
        depth = np.full(h * w, np.nan, dtype=np.float32)
        if self._colors is not None:
            pose = np.asarray(c2w.detach().cpu().numpy() if isinstance(c2w, torch.Tensor) else c2w, dtype=np.float64)
            # Camera rays with unit z: the ray parameter of a hit is its z-depth.
            directions = intrinsics.rays(dtype=torch.float64).reshape(-1, 3).numpy() @ pose[:3, :3].T
            ray, triangle, t = self._first_hits(pose[:3, 3], directions)
            depth[ray] = t
            hits = pose[:3, 3] + t[:, None] * directions[ray]
            bary = trimesh.triangles.points_to_barycentric(self._triangles[triangle], hits)
            rgb[ray] = np.einsum("nk,nkc->nc", bary, self._colors[triangle]).clip(0.0, 1.0)
        return Render(rgb=torch.from_numpy(rgb.reshape(h, w, 3)), depth=torch.from_numpy(depth.reshape(h, w)))

    def _first_hits(self, origin: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """First hit of the rays from ``origin (3,)`` along ``directions (N, 3)``: ``(ray index (M,),
        triangle index (M,), ray parameter t (M,))`` of the rays that hit."""
        origins = np.broadcast_to(origin, directions.shape)
        if self.backend == "embree":
            result = self._scene.run(origins.astype(np.float32), directions.astype(np.float32), output=1)
            ray = np.flatnonzero(result["geomID"] != -1)
            return ray, result["primID"][ray].astype(np.int64), result["tfar"][ray].astype(np.float64)
        triangle, ray, locations = self._intersector.intersects_id(origins, directions, multiple_hits=False, return_locations=True)
        t = np.einsum("nc,nc->n", locations - origin, directions[ray]) / np.einsum("nc,nc->n", directions[ray], directions[ray])
        return ray, triangle, t
