"""A smooth, hand-held-like camera path inside a room.

The camera circles the middle of the room on an ellipse at a varying pace while looking at a
target that runs ahead of it along a wider ellipse near the walls, so that it pans all the way
round, tilts up and down and rolls a little; small sinusoidal tremors in position and rotation
stand for the hand.  Poses are camera-to-world, OpenCV axes, world z up, floor at z = 0.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def look_at(position: np.ndarray, target: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """Camera-to-world poses ``(N, 4, 4)`` (OpenCV axes) at ``position (N, 3)`` looking at
    ``target (N, 3)`` with world z up, rolled by ``roll (N,)`` radians about the optical axis."""
    forward = target - position
    forward /= np.linalg.norm(forward, axis=1, keepdims=True)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right, axis=1, keepdims=True)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward], axis=2)  # columns: camera x, y, z in world
    R = R @ Rotation.from_rotvec(roll[:, None] * np.array([0.0, 0.0, 1.0])).as_matrix()
    poses = np.tile(np.eye(4), (len(position), 1, 1))
    poses[:, :3, :3] = R
    poses[:, :3, 3] = position
    return poses


def _tremor(t: np.ndarray, rng: np.random.Generator, amplitude: float, dims: int = 3) -> np.ndarray:
    """``(N, dims)`` sums of three sinusoids of 0.7-2.5 Hz per dimension, peak ``amplitude`` each."""
    freq = rng.uniform(0.7, 2.5, size=(3, dims))
    phase = rng.uniform(0, 2 * np.pi, size=(3, dims))
    return amplitude / 3 * np.sin(2 * np.pi * freq[None] * t[:, None, None] + phase[None]).sum(axis=1)


def handheld_trajectory(room: np.ndarray, frames: int, fps: float, rng: np.random.Generator) -> np.ndarray:
    """``frames`` camera-to-world poses ``(N, 4, 4)`` in a room of size ``room (3,)`` = (width along x,
    depth along y, height) centred on x = y = 0.  At 30 fps a lap takes 11-15 s, so a 200-frame
    sequence pans through about half the room at roughly 2 cm and 1 degree per frame."""
    t = np.arange(frames) / fps
    period = rng.uniform(11.0, 15.0)
    turn = rng.choice([-1.0, 1.0])
    phase = rng.uniform(0, 2 * np.pi)
    # Pace varies (hand-held), but never reverses: d(theta)/dt stays positive.
    theta = turn * (2 * np.pi * t / period + 0.25 * np.sin(2 * np.pi * t / 9.0 + rng.uniform(0, 2 * np.pi))) + phase
    height = rng.uniform(1.25, 1.55)
    position = np.stack([
        0.2 * room[0] * np.cos(theta),
        0.2 * room[1] * np.sin(theta),
        height + 0.08 * np.sin(2 * np.pi * t / 6.5 + rng.uniform(0, 2 * np.pi)),
    ], axis=1)
    ahead = theta + turn * rng.uniform(0.7, 1.1)
    target = np.stack([
        0.42 * room[0] * np.cos(ahead),
        0.42 * room[1] * np.sin(ahead),
        0.95 + 0.35 * np.sin(2 * np.pi * t / 5.3 + rng.uniform(0, 2 * np.pi)),
    ], axis=1)
    roll = np.deg2rad(4.0) * np.sin(2 * np.pi * t / 7.0 + rng.uniform(0, 2 * np.pi))
    poses = look_at(position + _tremor(t, rng, 0.004), target, roll)
    shake = Rotation.from_rotvec(_tremor(t, rng, np.deg2rad(0.3))).as_matrix()
    poses[:, :3, :3] = poses[:, :3, :3] @ shake
    return poses
