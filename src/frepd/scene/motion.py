"""Keyframed motion of handles and moving colliders: where a key list puts them at a time."""

from __future__ import annotations

import numpy as np

from frepd.scene.objects import rotation_matrix


def motion_at(keys, t: float) -> tuple[np.ndarray, np.ndarray]:
    """(translation m, rotation degrees xyz) of a key list at time ``t`` (s): linear between
    keys, starting from rest at t = 0 unless the first key is at 0, held after the last."""
    times = [k.t for k in keys]
    moves = [np.asarray(k.translate, float) for k in keys]
    turns = [np.asarray(k.rotate_deg, float) for k in keys]
    if not keys or times[0] > 0:
        times, moves, turns = [0.0, *times], [np.zeros(3), *moves], [np.zeros(3), *turns]
    move = np.stack([np.interp(t, times, [m[a] for m in moves]) for a in range(3)])
    turn = np.stack([np.interp(t, times, [r[a] for r in turns]) for a in range(3)])
    return move, turn


def collider_pose(collider, t: float) -> tuple[np.ndarray, np.ndarray]:
    """(rotation 3×3, centre (3,) m) of a sphere, box or capsule collider at time ``t`` (s): its
    orientation and centre at t = 0 moved by its keys."""
    move, turn = motion_at(collider.keys, t)
    return rotation_matrix(turn) @ rotation_matrix(collider.rotate_deg), np.asarray(collider.center) + move


def collider_motion(collider, t_start: float, t_end: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rotation 3×3, centre (3,) m, velocity (3,) m/s) of a moving collider over a step from
    ``t_start`` to ``t_end`` (s): its pose at the end and its mean velocity over the step."""
    rotation, center = collider_pose(collider, t_end)
    shift = motion_at(collider.keys, t_end)[0] - motion_at(collider.keys, t_start)[0]
    return rotation, center, shift / max(t_end - t_start, 1e-300)
