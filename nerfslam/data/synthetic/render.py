"""Ray casting a synthetic scene into RGB and exact z-depth.

One ray per pixel centre gives the depth (exact: the hit triangle's plane intersected in float64) and
the colour; pixels on a geometric edge (a neighbour hits another primitive or another face of the
same one) are supersampled on an ``s x s`` grid and averaged, which is where aliasing shows.  Within
a face, textures are filtered by trilinear mip-mapping at the footprint of the sample.  Shading is
Lambertian under one point light plus ambient: view-independent, as a radiance field assumes.
"""

from __future__ import annotations

import logging

import numpy as np

from nerfslam.data.synthetic.scenes import Mapping, Scene
from nerfslam.geometry.camera import Intrinsics

log = logging.getLogger(__name__)

AMBIENT = 0.45
DIFFUSE = 0.75
LIGHT_FALLOFF = 5.0
"""Metres at which the point light's contribution has halved."""
MIN_COS = 0.2
"""Grazing angles are treated as this cosine when choosing a mip level (no anisotropic filtering)."""


def make_intersector(mesh):
    """trimesh's embree ray intersector when embreex is installed, its pure-numpy one otherwise."""
    try:
        from trimesh.ray.ray_pyembree import RayMeshIntersector
    except ImportError:
        from trimesh.ray.ray_triangle import RayMeshIntersector

        log.warning("embreex is not installed: ray casting falls back to trimesh's slow numpy intersector")
    return RayMeshIntersector(mesh)


class SceneRenderer:
    """Renders ``scene`` through a pinhole camera of ``intrinsics``; ``supersample`` rays per side of
    an edge pixel."""

    def __init__(self, scene: Scene, intrinsics: Intrinsics, supersample: int = 4) -> None:
        if supersample < 1:
            raise ValueError(f"supersample must be at least 1, got {supersample}")
        self.scene, self.intrinsics, self.supersample = scene, intrinsics, supersample
        self.intersector = make_intersector(scene.mesh)
        self.normals = np.asarray(scene.mesh.face_normals, dtype=np.float64)
        self.plane_offsets = np.einsum("fi,fi->f", self.normals, scene.mesh.triangles[:, 0])
        v, u = np.mgrid[0 : intrinsics.height, 0 : intrinsics.width]
        self.pixels = np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64)
        s = supersample
        grid = (np.arange(s) + 0.5) / s - 0.5
        self.offsets = np.stack(np.meshgrid(grid, grid, indexing="xy"), axis=-1).reshape(-1, 2)

    def render(self, c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``rgb (H, W, 3)`` float32 in [0, 1] and ``depth (H, W)`` float32 metres (0 where no surface)
        seen from camera-to-world ``c2w (4, 4)`` (OpenCV axes)."""
        K = self.intrinsics
        origin = c2w[:3, 3]
        dirs = self._directions(self.pixels, c2w)
        face, t = self._cast(origin, dirs)
        colour = self._shade(origin, dirs, face, t, 1)
        key = np.where(face >= 0, self.scene.face_primitive[face] * len(Mapping) + self.scene.face_mapping[face], -1)
        key = key.reshape(K.height, K.width)
        edge = np.zeros_like(key, dtype=bool)
        horizontal, vertical = key[:, 1:] != key[:, :-1], key[1:] != key[:-1]
        edge[:, 1:] |= horizontal
        edge[:, :-1] |= horizontal
        edge[1:] |= vertical
        edge[:-1] |= vertical
        edge_pixels = np.flatnonzero(edge.ravel())
        if edge_pixels.size and self.supersample > 1:
            sub = (self.pixels[edge_pixels, None, :] + self.offsets[None]).reshape(-1, 2)
            sub_dirs = self._directions(sub, c2w)
            sub_face, sub_t = self._cast(origin, sub_dirs)
            sub_colour = self._shade(origin, sub_dirs, sub_face, sub_t, self.supersample)
            colour[edge_pixels] = sub_colour.reshape(edge_pixels.size, -1, 3).mean(axis=1)
        rgb = np.clip(colour, 0.0, 1.0).reshape(K.height, K.width, 3).astype(np.float32)
        return rgb, t.reshape(K.height, K.width).astype(np.float32)

    def _directions(self, pixels: np.ndarray, c2w: np.ndarray) -> np.ndarray:
        """World ray directions ``(N, 3)`` through ``pixels (N, 2)``, scaled so the camera z is 1."""
        rays = self.intrinsics.unproject(pixels[:, 0], pixels[:, 1])
        R = c2w[:3, :3]
        return rays[:, 0:1] * R[:, 0] + rays[:, 1:2] * R[:, 1] + R[:, 2]  # explicit: numpy's (N, 3) @ (3, 3) is slow

    def _cast(self, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First triangle hit ``(N,)`` (-1 = none) and its ray parameter ``(N,)``: with camera-z-unit
        directions, that parameter is the z-depth."""
        face = np.asarray(self.intersector.intersects_first(np.broadcast_to(origin, dirs.shape), dirs), dtype=np.int64)
        hit = face >= 0
        t = np.zeros(len(dirs))
        n = self.normals[face[hit]]
        t[hit] = (self.plane_offsets[face[hit]] - n @ origin) / np.einsum("ni,ni->n", n, dirs[hit])
        return face, t

    def _shade(self, origin: np.ndarray, dirs: np.ndarray, face: np.ndarray, t: np.ndarray, supersample: int) -> np.ndarray:
        """Colours ``(N, 3)`` of the hits (black for misses); ``supersample`` shrinks the footprint."""
        scene = self.scene
        colour = np.zeros((len(face), 3))
        hit = np.flatnonzero(face >= 0)
        f, d = face[hit], dirs[hit]
        point = origin + t[hit, None] * d
        prim = scene.face_primitive[f]
        R = scene.rotation[prim]
        local = np.einsum("nji,nj->ni", R, point - scene.centre[prim])
        half = scene.half[prim]
        mapping = scene.face_mapping[f]
        u, v = np.empty(len(f)), np.empty(len(f))
        normal = self.normals[f].copy()
        for mode, (a, b) in ((Mapping.PLANE_X, (1, 2)), (Mapping.PLANE_Y, (0, 2)), (Mapping.PLANE_Z, (0, 1))):
            m = mapping == mode
            u[m] = local[m, a] + half[m, a]
            v[m] = (local[m, b] + half[m, b]) if mode == Mapping.PLANE_Z else (half[m, b] - local[m, b])
        for mode in (Mapping.CYLINDER, Mapping.SPHERE):
            m = mapping == mode
            radial = local[m].copy()
            if mode == Mapping.CYLINDER:
                radial[:, 2] = 0.0
                v[m] = half[m, 2] - local[m, 2]
            else:
                v[m] = np.arccos(np.clip(local[m, 2] / half[m, 0], -1, 1)) * half[m, 0]
            u[m] = (np.arctan2(local[m, 1], local[m, 0]) + np.pi) * half[m, 0]
            radial /= np.linalg.norm(radial, axis=1, keepdims=True)
            normal[m] = np.einsum("nij,nj->ni", R[m], radial)
        facing = np.einsum("ni,ni->n", normal, d)
        normal[facing > 0] *= -1
        length = np.linalg.norm(d, axis=1)
        cos = np.maximum(np.abs(facing) / length, MIN_COS)
        density = scene.face_density[f]
        K = self.intrinsics
        footprint = t[hit] * length * density / (np.sqrt(K.fx * K.fy) * cos * supersample)
        albedo = scene.atlas.sample(scene.face_texture[f], u * density, v * density, np.log2(np.maximum(footprint, 1e-6)))
        to_light = scene.light - point
        distance = np.linalg.norm(to_light, axis=1)
        lambert = np.maximum(np.einsum("ni,ni->n", normal, to_light) / distance, 0.0)
        light = AMBIENT + DIFFUSE * lambert / (1 + (distance / LIGHT_FALLOFF) ** 2)
        colour[hit] = albedo * light[:, None]
        return colour
