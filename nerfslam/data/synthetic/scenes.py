"""Procedural indoor scenes: a room with furniture-like boxes, cylinders and spheres, textured.

Each named scene (:data:`SCENES`) is a style: room size, what furniture, which textures.  A scene is
drawn from its style with ``numpy.random.default_rng([crc32(name), seed])``, so the same name and
seed always give the same room.  Furniture keeps clear of the camera path, which is drawn first.

Every triangle of the scene mesh knows its primitive, its texture and how texture coordinates are
read from a hit point in the primitive's frame (:class:`Mapping`), which is what the renderer needs.
"""

from __future__ import annotations

import dataclasses
import enum
import zlib

import numpy as np
import trimesh

from nerfslam.data.synthetic.textures import NATURAL_IMAGES, TextureAtlas, natural_image, paint
from nerfslam.data.synthetic.trajectory import handheld_trajectory

CLEARANCE = 0.45
"""Metres kept free between the camera path and any furniture."""
FPS = 30.0
"""Frame rate of the generated sequences."""


class Mapping(enum.IntEnum):
    """How a triangle's texture coordinates follow from a hit point ``p`` in its primitive's frame."""

    PLANE_X = 0  # faces along +-x: (y, -z)
    PLANE_Y = 1  # faces along +-y: (x, -z)
    PLANE_Z = 2  # faces along +-z: (x, y)
    CYLINDER = 3  # round side: (arc length, -z)
    SPHERE = 4  # (arc length round z, arc length from the pole)


@dataclasses.dataclass(frozen=True)
class SceneStyle:
    """What a named scene looks like; counts are upper bounds (furniture that does not fit the room
    without blocking the camera path is left out)."""

    room: tuple[tuple[float, float], tuple[float, float], tuple[float, float]]
    """Ranges of the room's width (x), depth (y) and height, metres."""
    walls: tuple[str, ...]
    """Wall textures to draw from (``paint`` = weakly textured)."""
    floor: tuple[str, ...]
    """Floor textures to draw from."""
    cabinets: int = 3
    crates: int = 3
    tables: int = 1
    pillars: int = 2
    balls: int = 2
    pictures: int = 3
    plain_objects: float = 0.2
    """Probability that a piece of furniture is painted (weakly textured) rather than textured."""
    paint_colour: tuple[float, float, float] = (0.85, 0.83, 0.78)


SCENES: dict[str, SceneStyle] = {
    "diorama": SceneStyle(((4.5, 5.5), (4.5, 5.5), (2.7, 3.0)), ("brick", "paint"), ("gravel",),
                          cabinets=3, crates=4, tables=1, pillars=2, balls=3, pictures=4),
    "office": SceneStyle(((5.0, 6.0), (4.0, 5.0), (2.6, 2.9)), ("paint",), ("coins", "gravel"),
                         cabinets=4, crates=2, tables=2, pillars=1, balls=1, pictures=3, paint_colour=(0.8, 0.84, 0.86)),
    "lounge": SceneStyle(((5.0, 6.0), (5.0, 6.0), (2.8, 3.2)), ("brick", "paint"), ("grass",),
                         cabinets=2, crates=2, tables=1, pillars=3, balls=4, pictures=3),
    "studio": SceneStyle(((4.0, 4.8), (4.0, 4.8), (2.6, 2.8)), ("paint",), ("gravel", "moon"),
                         cabinets=2, crates=3, tables=1, pillars=2, balls=2, pictures=5, plain_objects=0.35),
    "library": SceneStyle(((5.0, 6.0), (4.5, 5.5), (2.8, 3.1)), ("page", "paint"), ("coins",),
                          cabinets=6, crates=1, tables=1, pillars=1, balls=1, pictures=2),
    "kitchen": SceneStyle(((4.0, 5.0), (4.0, 5.0), (2.6, 2.8)), ("checkerboard", "paint"), ("brick",),
                          cabinets=5, crates=2, tables=1, pillars=1, balls=3, pictures=1, paint_colour=(0.9, 0.9, 0.86)),
    "gallery": SceneStyle(((5.5, 6.0), (5.0, 6.0), (3.0, 3.3)), ("paint",), ("gravel",),
                          cabinets=0, crates=2, tables=0, pillars=4, balls=2, pictures=9, plain_objects=0.5,
                          paint_colour=(0.93, 0.93, 0.93)),
    "attic": SceneStyle(((4.0, 5.0), (4.5, 5.5), (2.5, 2.6)), ("clock", "brick"), ("gravel",),
                        cabinets=2, crates=6, tables=0, pillars=2, balls=2, pictures=1),
    "workshop": SceneStyle(((5.0, 6.0), (5.0, 6.0), (2.8, 3.0)), ("brick",), ("coins", "gravel"),
                           cabinets=3, crates=5, tables=2, pillars=3, balls=1, pictures=2),
    "bedroom": SceneStyle(((4.0, 4.8), (4.5, 5.2), (2.6, 2.8)), ("paint", "text"), ("grass",),
                          cabinets=3, crates=1, tables=1, pillars=1, balls=3, pictures=3, plain_objects=0.3,
                          paint_colour=(0.86, 0.8, 0.84)),
}
"""The named scenes; ``diorama`` is the default."""

_OBJECT_TEXTURES = ("astronaut", "chelsea", "coffee", "rocket", "cat", "hubble_deep_field", "immunohistochemistry",
                    "colorwheel", "retina", "stereo_motorcycle", "camera", "moon", "clock", "cell", "microaneurysms",
                    "brick", "grass", "text")
_PICTURES = ("astronaut", "chelsea", "coffee", "rocket", "cat", "hubble_deep_field", "immunohistochemistry",
             "stereo_motorcycle", "camera", "colorwheel", "retina")


@dataclasses.dataclass
class Scene:
    """A scene ready to ray cast: ``F`` triangles, ``P`` primitives, one atlas of textures.

    Attributes:
        name, seed: what it was drawn from.
        room: ``(3,)`` width, depth, height (the room spans x, y in [-w/2, w/2] x [-d/2, d/2], z in [0, h]).
        mesh: the whole scene (room faces inward).
        face_primitive, face_mapping, face_texture: ``(F,)`` int64.
        face_density: ``(F,)`` texels per metre of the face's texture at level 0.
        rotation: ``(P, 3, 3)`` world-from-primitive rotations.
        centre: ``(P, 3)`` primitive centres (world).
        half: ``(P, 3)`` half extents (box), (r, r, h/2) (cylinder), (r, r, r) (sphere).
        atlas: the textures.
        light: ``(3,)`` position of the point light.
        trajectory: ``(N, 4, 4)`` camera-to-world poses, OpenCV axes.
    """

    name: str
    seed: int
    room: np.ndarray
    mesh: trimesh.Trimesh
    face_primitive: np.ndarray
    face_mapping: np.ndarray
    face_texture: np.ndarray
    face_density: np.ndarray
    rotation: np.ndarray
    centre: np.ndarray
    half: np.ndarray
    atlas: TextureAtlas
    light: np.ndarray
    trajectory: np.ndarray


class _Builder:
    """Collects primitives, their triangles and their materials."""

    def __init__(self) -> None:
        self.meshes: list[trimesh.Trimesh] = []
        self.face_columns: list[tuple[np.ndarray, ...]] = []
        self.rotation, self.centre, self.half = [], [], []
        self.images: list[np.ndarray] = []
        self._image_ids: dict[str, int] = {}

    def texture(self, key: str, image_fn) -> int:
        if key not in self._image_ids:
            self._image_ids[key] = len(self.images)
            self.images.append(image_fn())
        return self._image_ids[key]

    def _add(self, local: trimesh.Trimesh, centre, yaw: float, half, mapping, texture, density) -> None:
        c, s = np.cos(yaw), np.sin(yaw)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        world = local.copy()
        transform = np.eye(4)
        transform[:3, :3], transform[:3, 3] = R, centre
        world.apply_transform(transform)
        p = len(self.rotation)
        self.meshes.append(world)
        self.face_columns.append((np.full(len(local.faces), p), mapping, texture, density))
        self.rotation.append(R)
        self.centre.append(np.asarray(centre, float))
        self.half.append(np.asarray(half, float))

    def box(self, centre, extents, yaw: float, sides: list[tuple[int, float]], inward: bool = False) -> None:
        """``sides``: (texture, density) per side, ordered -x, +x, -y, +y, -z, +z (by face position)."""
        local = trimesh.creation.box(extents=extents)
        if inward:
            local.invert()
        axis = np.abs(local.face_normals).argmax(axis=1)
        positive = local.triangles_center[np.arange(len(axis)), axis] > 0
        side = 2 * axis + positive
        texture = np.array([sides[k][0] for k in side])
        density = np.array([sides[k][1] for k in side])
        self._add(local, centre, yaw, np.asarray(extents) / 2, axis, texture, density)

    def cylinder(self, centre, radius: float, height: float, side: tuple[int, float], caps: tuple[int, float]) -> None:
        local = trimesh.creation.cylinder(radius=radius, height=height, sections=48)
        cap = np.abs(local.face_normals[:, 2]) > 0.99
        mapping = np.where(cap, Mapping.PLANE_Z, Mapping.CYLINDER)
        texture = np.where(cap, caps[0], side[0])
        density = np.where(cap, caps[1], side[1])
        self._add(local, centre, 0.0, (radius, radius, height / 2), mapping, texture, density)

    def sphere(self, centre, radius: float, material: tuple[int, float]) -> None:
        local = trimesh.creation.icosphere(subdivisions=3, radius=radius)
        n = len(local.faces)
        self._add(local, centre, 0.0, (radius,) * 3, np.full(n, Mapping.SPHERE), np.full(n, material[0]),
                  np.full(n, material[1]))


def build_scene(name: str = "diorama", seed: int = 0, frames: int = 200) -> Scene:
    """Draw scene ``name`` (a key of :data:`SCENES`) with ``seed``, and a ``frames``-long camera path."""
    if name not in SCENES:
        raise KeyError(f"unknown synthetic scene {name!r}; scenes: {', '.join(SCENES)}")
    style = SCENES[name]
    rng = np.random.default_rng([zlib.crc32(name.encode()), seed])
    room = np.array([rng.uniform(*r) for r in style.room])
    trajectory = handheld_trajectory(room, frames, FPS, rng)
    builder = _Builder()
    materials = _Materials(builder, style, rng)

    wall = materials.pick(style.walls, tile=1.6)
    walls = [wall if rng.random() < 0.6 else materials.pick(style.walls, tile=1.6) for _ in range(4)]
    floor = materials.pick(style.floor, tile=1.2)
    ceiling = materials.paint((0.93, 0.92, 0.9))
    builder.box((0, 0, room[2] / 2), room, 0.0, [walls[0], walls[1], walls[2], walls[3], floor, ceiling], inward=True)

    _Furnisher(builder, materials, style, rng, room, trajectory[:, :2, 3]).furnish()
    mesh = trimesh.util.concatenate(builder.meshes)
    columns = [np.concatenate(c) for c in zip(*builder.face_columns)]
    return Scene(
        name=name, seed=seed, room=room, mesh=mesh,
        face_primitive=columns[0].astype(np.int64), face_mapping=columns[1].astype(np.int64),
        face_texture=columns[2].astype(np.int64), face_density=columns[3].astype(np.float64),
        rotation=np.stack(builder.rotation), centre=np.stack(builder.centre), half=np.stack(builder.half),
        atlas=TextureAtlas.build(builder.images), light=np.array([0.1 * room[0], -0.1 * room[1], room[2] - 0.3]),
        trajectory=trajectory,
    )


class _Materials:
    """Draws (texture, density) pairs: natural images tiled at a given size, or paint."""

    def __init__(self, builder: _Builder, style: SceneStyle, rng: np.random.Generator) -> None:
        self.builder, self.style, self.rng = builder, style, rng

    def natural(self, name: str, tile: float) -> tuple[int, float]:
        """Image ``name`` repeating every ``tile`` metres (along its width)."""
        texture = self.builder.texture(name, lambda: natural_image(name))
        return texture, natural_image(name).shape[1] / tile

    def paint(self, colour) -> tuple[int, float]:
        key = f"paint-{len(self.builder.images)}"
        texture = self.builder.texture(key, lambda: paint(colour, self.rng))
        return texture, 64 / 2.0  # the 64-texel noise tile spans 2 m

    def pick(self, names: tuple[str, ...], tile: float) -> tuple[int, float]:
        name = names[self.rng.integers(len(names))]
        if name == "paint":
            jitter = self.rng.uniform(-0.05, 0.05, 3)
            return self.paint(np.clip(np.asarray(self.style.paint_colour) + jitter, 0, 1))
        if name not in NATURAL_IMAGES:
            raise KeyError(f"scene style names unknown texture {name!r}")
        return self.natural(name, tile)

    def furniture(self) -> tuple[int, float]:
        if self.rng.random() < self.style.plain_objects:
            return self.paint(self.rng.uniform(0.25, 0.9, 3))
        return self.natural(_OBJECT_TEXTURES[self.rng.integers(len(_OBJECT_TEXTURES))], self.rng.uniform(0.5, 1.2))


class _Furnisher:
    """Places furniture where it leaves the camera path free."""

    def __init__(self, builder, materials, style, rng, room, path_xy) -> None:
        self.b, self.m, self.style, self.rng, self.room = builder, materials, style, rng, room
        self.path = path_xy
        self.footprints: list[tuple[np.ndarray, float]] = []  # (centre xy, radius) of what stands on the floor
        self.tops: list[tuple[np.ndarray, float, float]] = []  # (centre xy, top height, half size) to stack on

    def furnish(self) -> None:
        s = self.style
        for _ in range(s.pictures):
            self.picture()
        for _ in range(s.cabinets):
            self.cabinet()
        for _ in range(s.tables):
            self.table()
        for _ in range(s.crates):
            self.crate()
        for _ in range(s.pillars):
            self.pillar()
        for _ in range(s.balls):
            self.ball()

    def _wall(self) -> tuple[np.ndarray, np.ndarray, float, float]:
        """A random wall: inward normal (2,), a point on it (2,), its yaw (local +y into the wall), its length."""
        k = self.rng.integers(4)
        normal = np.array([[1, 0], [-1, 0], [0, 1], [0, -1]][k], float)
        half = self.room[:2] / 2
        point = -normal * half
        return normal, point, float(np.arctan2(normal[0], -normal[1])), float(2 * half[1 if k < 2 else 0])

    def _clear(self, xy: np.ndarray, yaw: float, half_xy: np.ndarray, others: bool = True) -> bool:
        """Whether a footprint (rectangle of half sizes ``half_xy`` at ``xy``, ``yaw``) keeps clear of the
        camera path, the walls and (``others``) earlier furniture."""
        c, s = np.cos(yaw), np.sin(yaw)
        local = (self.path - xy) @ np.array([[c, -s], [s, c]])
        gap = np.linalg.norm(np.maximum(np.abs(local) - half_xy, 0), axis=1)
        if gap.min() < CLEARANCE:
            return False
        radius = float(np.linalg.norm(half_xy))
        if others and any(np.linalg.norm(xy - p) < radius + r for p, r in self.footprints):
            return False
        corners = xy + (np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]]) * half_xy) @ np.array([[c, s], [-s, c]])
        return bool((np.abs(corners) <= self.room[:2] / 2 - 0.005).all())

    def _on_floor(self, half_xy: np.ndarray, yaw: float | None = None, tries: int = 60):
        """A free floor spot for a footprint, or None; yaw random when not given."""
        for _ in range(tries):
            angle = self.rng.uniform(0, np.pi) if yaw is None else yaw
            xy = self.rng.uniform(-1, 1, 2) * (self.room[:2] / 2 - 0.2)
            if self._clear(xy, angle, half_xy):
                return xy, angle
        return None

    def _against_wall(self, width: float, depth: float, tries: int = 60):
        for _ in range(tries):
            normal, point, yaw, length = self._wall()
            along = np.array([-normal[1], normal[0]]) * self.rng.uniform(-1, 1) * (length / 2 - width / 2 - 0.05)
            xy = point + normal * (depth / 2 + 0.01) + along
            if self._clear(xy, yaw, np.array([width / 2, depth / 2])):
                return xy, yaw
        return None

    def picture(self) -> None:
        name = _PICTURES[self.rng.integers(len(_PICTURES))]
        image = natural_image(name)
        width = self.rng.uniform(0.5, 1.1)
        height = width * image.shape[0] / image.shape[1]
        normal, point, yaw, length = self._wall()
        along = np.array([-normal[1], normal[0]]) * self.rng.uniform(-1, 1) * (length / 2 - width / 2 - 0.1)
        xy = point + normal * 0.017 + along
        z = self.rng.uniform(1.0 + height / 2, max(1.0 + height / 2, self.room[2] - 0.25 - height / 2))
        frame = self.m.paint(self.rng.uniform(0.1, 0.5, 3))
        front = self.m.natural(name, width)
        # Local -y faces the room (see _wall); that side shows the image once, upright.
        self.b.box((xy[0], xy[1], z), (width, 0.03, height), yaw, [frame, frame, front, frame, frame, frame])

    def cabinet(self) -> None:
        width, depth, height = self.rng.uniform(0.5, 1.3), self.rng.uniform(0.3, 0.6), self.rng.uniform(0.6, 1.9)
        spot = self._against_wall(width, depth)
        if spot is None:
            return
        xy, yaw = spot
        body, front = self.m.furniture(), self.m.furniture()
        self.b.box((xy[0], xy[1], height / 2), (width, depth, height), yaw, [body, body, front, body, body, body])
        self.footprints.append((xy, float(np.hypot(width, depth) / 2)))
        self.tops.append((xy, height, min(width, depth) / 2))

    def table(self) -> None:
        width, depth, height = self.rng.uniform(0.8, 1.4), self.rng.uniform(0.5, 0.8), self.rng.uniform(0.68, 0.78)
        spot = self._on_floor(np.array([width / 2, depth / 2]))
        if spot is None:
            return
        xy, yaw = spot
        top, legs = self.m.furniture(), self.m.paint(self.rng.uniform(0.15, 0.4, 3))
        self.b.box((xy[0], xy[1], height - 0.02), (width, depth, 0.04), yaw, [top] * 6)
        c, s = np.cos(yaw), np.sin(yaw)
        for sx in (-1, 1):
            for sy in (-1, 1):
                offset = np.array([sx * (width / 2 - 0.06), sy * (depth / 2 - 0.06)])
                leg = xy + np.array([[c, -s], [s, c]]) @ offset
                self.b.cylinder((leg[0], leg[1], (height - 0.04) / 2), 0.025, height - 0.04, legs, legs)
        self.footprints.append((xy, float(np.hypot(width, depth) / 2)))
        self.tops.append((xy, height, min(width, depth) / 2))

    def crate(self) -> None:
        size = self.rng.uniform(0.3, 0.7)
        if self.tops and self.rng.random() < 0.3:
            xy, top, room_on_top = self.tops.pop(int(self.rng.integers(len(self.tops))))
            size = min(size, 2 * room_on_top)
            z = top + size / 2
            self.b.box((xy[0], xy[1], z), (size,) * 3, self.rng.uniform(0, np.pi), [self.m.furniture()] * 6)
            return
        spot = self._on_floor(np.array([size / 2, size / 2]))
        if spot is None:
            return
        xy, yaw = spot
        self.b.box((xy[0], xy[1], size / 2), (size,) * 3, yaw, [self.m.furniture()] * 6)
        self.footprints.append((xy, float(size / np.sqrt(2))))
        self.tops.append((xy, size, size / 2))

    def pillar(self) -> None:
        radius, height = self.rng.uniform(0.08, 0.25), self.rng.uniform(0.4, min(2.4, self.room[2] - 0.1))
        spot = self._on_floor(np.array([radius, radius]), yaw=0.0)
        if spot is None:
            return
        xy, _ = spot
        self.b.cylinder((xy[0], xy[1], height / 2), radius, height, self.m.furniture(), self.m.furniture())
        self.footprints.append((xy, radius))

    def ball(self) -> None:
        radius = self.rng.uniform(0.1, 0.3)
        if self.tops and self.rng.random() < 0.5:
            xy, top, room_on_top = self.tops.pop(int(self.rng.integers(len(self.tops))))
            radius = min(radius, room_on_top)
            self.b.sphere((xy[0], xy[1], top + radius), radius, self.m.furniture())
            return
        spot = self._on_floor(np.array([radius, radius]), yaw=0.0)
        if spot is None:
            return
        xy, _ = spot
        self.b.sphere((xy[0], xy[1], radius), radius, self.m.furniture())
        self.footprints.append((xy, radius))
