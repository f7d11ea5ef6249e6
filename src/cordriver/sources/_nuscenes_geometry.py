"""Quaternions, the LiDAR BEV frame and arcline paths of the nuScenes map expansion (numpy only).

nuScenes stores rotations as unit quaternions ``[w, x, y, z]``. A BEV pose ``[x, y, yaw]`` of
a 3-D pose keeps the translation's ``x, y`` and the heading of the rotated x axis (the same
reduction VAD and the devkit's ``quaternion_yaw`` use), so roll and pitch are dropped.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from cordriver.geometry import wrap_angle


def quaternion_matrix(q: Sequence[float]) -> np.ndarray:
    """Rotation matrix ``(3, 3)`` of a quaternion ``[w, x, y, z]`` (normalised first)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quaternion_yaw(q: Sequence[float]) -> float:
    """Heading of the rotated x axis projected on the ground plane, radians (devkit ``quaternion_yaw``)."""
    m = quaternion_matrix(q)
    return float(math.atan2(m[1, 0], m[0, 0]))


def yaw_quaternion(yaw: float) -> list[float]:
    """The quaternion ``[w, x, y, z]`` of a rotation by ``yaw`` about z."""
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def bev_pose(translation: Sequence[float], rotation: Sequence[float]) -> np.ndarray:
    """``[x, y, yaw]`` of a nuScenes pose record (``translation`` metres, ``rotation`` ``[w, x, y, z]``)."""
    return np.array([float(translation[0]), float(translation[1]), quaternion_yaw(rotation)])


def lidar_pose_in_ego(
    lidar2ego_translation: Sequence[float], lidar2ego_rotation: Sequence[float]
) -> np.ndarray:
    """The LIDAR_TOP BEV frame in the ego BEV frame, ``[x, y, yaw]``, from its calibrated_sensor record.

    For the nuScenes Renault Zoe this is close to ``[0.94, 0.0, -pi/2]``: the LiDAR sits about
    0.94 m ahead of the rear axle and its x axis points to the right of the car. The exact
    values differ per log, so they are always read from the record.
    """
    return bev_pose(lidar2ego_translation, lidar2ego_rotation)


# --------------------------------------------------------------------------------------------
# Arcline paths (map expansion ``arcline_path_3``)
# --------------------------------------------------------------------------------------------

# Curvature sign of the three segments of each Dubins-style shape (left +1, straight 0, right -1).
_SHAPE_SIGNS: dict[str, tuple[int, int, int]] = {
    "LSL": (1, 0, 1),
    "LSR": (1, 0, -1),
    "RSL": (-1, 0, 1),
    "RSR": (-1, 0, -1),
    "LRL": (1, -1, 1),
    "RLR": (-1, 1, -1),
}


def arcline_poses(path: dict, step_m: float) -> np.ndarray:
    """Poses ``(M, 3)`` every ``<= step_m`` metres along one arcline path, both ends included.

    An arcline path is ``start_pose [x, y, yaw]``, a ``shape`` such as ``"LSR"`` (left arc,
    straight, right arc), a ``radius`` and the three ``segment_length``s. Each segment is
    integrated in closed form (circle arc or straight line), so the points lie exactly on
    the path; the devkit's ``discretize`` samples the same curve.
    """
    signs = _SHAPE_SIGNS.get(str(path.get("shape", "")).upper())
    if signs is None:
        raise ValueError(f"unknown arcline shape {path.get('shape')!r}")
    radius = float(path["radius"])
    lengths = [float(v) for v in path["segment_length"]]
    total = sum(lengths)
    num = max(int(math.ceil(total / step_m)) + 1, 2)
    s_all = np.linspace(0.0, total, num)
    x0, y0, yaw0 = (float(v) for v in path["start_pose"])
    out = np.empty((num, 3))
    seg_start = 0.0
    pose = (x0, y0, yaw0)
    for k, (sign, length) in enumerate(zip(signs, lengths, strict=True)):
        last = k == len(lengths) - 1
        in_seg = (s_all >= seg_start) & (
            (s_all <= seg_start + length) if last else (s_all < seg_start + length)
        )
        ds = s_all[in_seg] - seg_start
        out[in_seg] = _advance(pose, ds, sign / radius if radius > 0 else 0.0)
        pose = tuple(_advance(pose, np.array([length]), sign / radius if radius > 0 else 0.0)[0])
        seg_start += length
    out[:, 2] = wrap_angle(out[:, 2])
    return out


def _advance(pose: tuple[float, float, float], ds: np.ndarray, curvature: float) -> np.ndarray:
    x, y, yaw = pose
    if abs(curvature) < 1e-9:
        return np.stack([x + ds * math.cos(yaw), y + ds * math.sin(yaw), np.full_like(ds, yaw)], -1)
    r = 1.0 / curvature
    new_yaw = yaw + curvature * ds
    return np.stack(
        [x + r * (np.sin(new_yaw) - math.sin(yaw)), y - r * (np.cos(new_yaw) - math.cos(yaw)), new_yaw], -1
    )


def discretize_arclines(paths: list[dict], step_m: float) -> np.ndarray:
    """Points ``(M, 2)`` along consecutive arcline paths (one lane), duplicate joints removed."""
    pieces = [arcline_poses(p, step_m)[:, :2] for p in paths]
    if not pieces:
        return np.zeros((0, 2))
    pts = np.concatenate(pieces, 0)
    keep = np.ones(len(pts), bool)
    keep[1:] = np.hypot(*np.diff(pts, axis=0).T) > 1e-6
    return pts[keep]
