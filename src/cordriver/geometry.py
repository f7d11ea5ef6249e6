"""Planar geometry on oriented boxes, poses and polylines (numpy).

Boxes and rectangles are ``[cx, cy, yaw, length, width]`` with ``length`` along ``yaw``.
Poses are ``[x, y, yaw]``. Angles are counter-clockwise, wrapped to (-pi, pi].
"""

from __future__ import annotations

import numpy as np


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Wrap angles to (-pi, pi]."""
    a = np.asarray(angle, dtype=np.float64)
    wrapped = np.remainder(a + np.pi, 2 * np.pi) - np.pi
    return np.where(wrapped == -np.pi, np.pi, wrapped)


def rotation_matrix(yaw: np.ndarray | float) -> np.ndarray:
    """Counter-clockwise rotation matrices, ``(..., 2, 2)``."""
    yaw = np.asarray(yaw, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def local_from_global_points(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Express global points ``(..., 2)`` in the frame of ``pose = [x, y, yaw]``."""
    pose = np.asarray(pose, dtype=np.float64)
    d = np.asarray(points, dtype=np.float64) - pose[:2]
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def global_from_local_points(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Inverse of :func:`local_from_global_points`."""
    pose = np.asarray(pose, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return np.stack([c * p[..., 0] - s * p[..., 1] + pose[0], s * p[..., 0] + c * p[..., 1] + pose[1]], -1)


def local_from_global_poses(poses: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Express global poses ``(..., 3)`` (or boxes ``(..., 5)``) in the frame of ``pose``."""
    poses = np.asarray(poses, dtype=np.float64)
    out = poses.copy()
    out[..., :2] = local_from_global_points(poses[..., :2], pose)
    out[..., 2] = wrap_angle(poses[..., 2] - pose[2])
    return out


def global_from_local_poses(poses: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Inverse of :func:`local_from_global_poses`."""
    poses = np.asarray(poses, dtype=np.float64)
    out = poses.copy()
    out[..., :2] = global_from_local_points(poses[..., :2], pose)
    out[..., 2] = wrap_angle(poses[..., 2] + pose[2])
    return out


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """Corners of boxes ``(..., 5)`` as ``(..., 4, 2)``: front-left, rear-left, rear-right, front-right."""
    boxes = np.asarray(boxes, dtype=np.float64)
    half_l, half_w = boxes[..., 3] / 2, boxes[..., 4] / 2
    local = np.stack(
        [
            np.stack([half_l, half_w], -1),
            np.stack([-half_l, half_w], -1),
            np.stack([-half_l, -half_w], -1),
            np.stack([half_l, -half_w], -1),
        ],
        -2,
    )
    rot = rotation_matrix(boxes[..., 2])
    return np.einsum("...ij,...kj->...ki", rot, local) + boxes[..., None, :2]


def sample_polyline(points: np.ndarray, step_m: float, closed: bool = False) -> np.ndarray:
    """Points every ``step_m`` metres along a polyline ``(K, 2)``, both ends included.

    Each segment is split into ``ceil(length / step_m)`` equal parts, so consecutive samples
    are never more than ``step_m`` apart and every vertex is kept.
    """
    pts = np.asarray(points, dtype=np.float64)
    if closed and len(pts) > 1 and not np.array_equal(pts[0], pts[-1]):
        pts = np.concatenate([pts, pts[:1]], 0)
    if len(pts) < 2:
        return pts.copy()
    seg = pts[1:] - pts[:-1]
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    num = np.maximum(np.ceil(seg_len / step_m).astype(np.int64), 1)
    frac = np.concatenate([np.arange(n) / n for n in num])
    idx = np.repeat(np.arange(len(seg)), num)
    out = pts[idx] + seg[idx] * frac[:, None]
    return np.concatenate([out, pts[-1:]], 0)


def polyline_length(points: np.ndarray) -> float:
    """Length of a polyline ``(K, 2)`` in metres."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 2:
        return 0.0
    return float(np.hypot(*np.diff(pts, axis=0).T).sum())
