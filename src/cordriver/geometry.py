"""Planar geometry on poses, oriented boxes and polylines (numpy, float64).

Conventions (shared with :mod:`cordriver.geometry_torch`, the batched differentiable twin):

* A **pose** is ``[x, y, yaw]``: a frame's origin and the heading of its x axis in a parent
  frame, metres and radians. Angles are counter-clockwise; results are wrapped to
  ``(-pi, pi]`` by :func:`wrap_angle` unless a function says otherwise.
* A **box** (rectangle) is ``[cx, cy, yaw, length, width]`` with ``length`` along ``yaw``; the
  first three entries are the pose of the box's own frame, so every pose transform also
  takes boxes (the size columns are carried through).
* Transforms are named by their frames: ``local_from_global_*(x, pose)`` expresses global
  geometry in the frame whose global pose is ``pose``; ``global_from_local_*`` is the
  inverse. :func:`ego_from_global` / :func:`global_from_ego` dispatch on a ``kind``.
  Poses broadcast against the leading dimensions of the geometry, numpy style: for points
  ``(B, P, 2)`` in the frames of poses ``(B, 3)``, pass ``poses[:, None]``.
* ``compose_poses(a, b)`` is pose ``b`` given in frame ``a``, expressed in ``a``'s parent;
  :func:`invert_pose` is the inverse rigid transform; :func:`rebase_poses` moves poses or
  boxes from the frame of one global pose into the frame of another.
* The ego **footprint** is a ``length_m`` x ``width_m`` rectangle whose centre lies
  ``center_offset_m`` ahead of the reference point (:class:`cordriver.vehicle.VehicleParams`):
  :func:`footprint_boxes` places it at poses, :func:`footprint_corners` gives the corners
  of any rectangle ``[x_rear, x_front] x [y_right, y_left]`` attached to poses.
* :func:`rect_penetration_depth` is the paper's ``D(p, c)`` (Sec. III-C): how deep a point
  lies inside a rectangle, 0 outside.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from cordriver.errors import InputError

if TYPE_CHECKING:
    from cordriver.vehicle import VehicleParams

KINDS = ("points", "vectors", "poses", "boxes")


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


# --------------------------------------------------------------------------------------------
# Frame transforms
# --------------------------------------------------------------------------------------------


def local_from_global_vectors(vectors: np.ndarray, yaw: np.ndarray | float) -> np.ndarray:
    """Rotate global vectors ``(..., 2)`` (velocities, offsets) into a frame of heading ``yaw``.

    Args:
        vectors: ``(..., 2)``.
        yaw: heading of the frame, radians, broadcastable to ``vectors.shape[:-1]``.

    Returns:
        ``(..., 2)`` float64: the rotation by ``-yaw``.
    """
    v = np.asarray(vectors, dtype=np.float64)
    yaw = np.asarray(yaw, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], -1)


def global_from_local_vectors(vectors: np.ndarray, yaw: np.ndarray | float) -> np.ndarray:
    """Inverse of :func:`local_from_global_vectors`: the rotation by ``+yaw``, ``(..., 2)``."""
    v = np.asarray(vectors, dtype=np.float64)
    yaw = np.asarray(yaw, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)


def local_from_global_points(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Express global points ``(..., 2)`` in the frame of ``pose = [x, y, yaw]`` (``(..., 3)``).

    ``pose`` broadcasts against ``points.shape[:-1]``.
    """
    pose = np.asarray(pose, dtype=np.float64)
    return local_from_global_vectors(np.asarray(points, dtype=np.float64) - pose[..., :2], pose[..., 2])


def global_from_local_points(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Inverse of :func:`local_from_global_points`: points of frame ``pose`` in its parent."""
    pose = np.asarray(pose, dtype=np.float64)
    return global_from_local_vectors(points, pose[..., 2]) + pose[..., :2]


def _with_pose_columns(x: np.ndarray, xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """``x`` (``(..., C)``, ``C >= 3``) broadcast to ``xy``'s leading shape, first three columns replaced."""
    lead = np.broadcast_shapes(x.shape[:-1], xy.shape[:-1])
    out = np.array(np.broadcast_to(x, lead + x.shape[-1:]), dtype=np.float64)
    out[..., :2] = xy
    out[..., 2] = yaw
    return out


def local_from_global_poses(poses: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Express global poses ``(..., 3)`` (or boxes ``(..., 5)``) in the frame of ``pose``.

    Extra columns (box length and width) are carried through; yaws are wrapped.
    """
    poses = np.asarray(poses, dtype=np.float64)
    pose = np.asarray(pose, dtype=np.float64)
    xy = local_from_global_points(poses[..., :2], pose)
    return _with_pose_columns(poses, xy, wrap_angle(poses[..., 2] - pose[..., 2]))


def global_from_local_poses(poses: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Inverse of :func:`local_from_global_poses` (the same as ``compose_poses(pose, poses)``)."""
    return compose_poses(pose, poses)


def compose_poses(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pose ``b`` (given in frame ``a``) expressed in ``a``'s parent frame.

    Args:
        a: ``(..., 3)`` poses of the frames in their parent.
        b: ``(..., 3)`` poses, or ``(..., 5)`` boxes, in frame ``a`` (broadcast against ``a``).

    Returns:
        ``b``'s layout and the broadcast leading shape; yaw wrapped, extra columns carried.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    xy = global_from_local_points(b[..., :2], a)
    return _with_pose_columns(b, xy, wrap_angle(a[..., 2] + b[..., 2]))


def invert_pose(a: np.ndarray) -> np.ndarray:
    """The inverse rigid transform of poses ``(..., 3)``: the parent frame seen from ``a``.

    ``compose_poses(invert_pose(a), a)`` and ``compose_poses(a, invert_pose(a))`` are the
    identity ``[0, 0, 0]`` (up to rounding).
    """
    a = np.asarray(a, dtype=np.float64)
    xy = -local_from_global_vectors(a[..., :2], a[..., 2])
    return np.concatenate([xy, wrap_angle(-a[..., 2])[..., None]], -1)


def rebase_poses(x: np.ndarray, from_pose: np.ndarray, to_pose: np.ndarray) -> np.ndarray:
    """Poses ``(..., 3)`` or boxes ``(..., 5)`` given in the frame of global pose ``from_pose``,
    expressed in the frame of global pose ``to_pose`` (both ``(3,)`` or broadcastable ``(..., 3)``).

    This is how a corridor annotated in one sample's ego frame is moved into the frame of
    another ego pose of the same sample (another source, or the LiDAR record's ego pose).
    """
    rel = compose_poses(invert_pose(to_pose), from_pose)
    return compose_poses(rel, x)


def ego_from_global(x: np.ndarray, ego_pose: np.ndarray, kind: str = "points") -> np.ndarray:
    """Express global geometry in the ego frame of ``ego_pose = [x, y, yaw]``.

    Args:
        x: points / polyline vertices ``(..., 2)`` (``kind="points"``), free vectors such as
            velocities ``(..., 2)`` (``"vectors"``: rotated only), poses ``(..., 3)`` or
            boxes ``(..., 5)`` (``"poses"`` or ``"boxes"``).
        ego_pose: ``(3,)`` (or broadcastable ``(..., 3)``) global pose of the ego frame's origin.
        kind: one of :data:`KINDS`.

    Raises:
        InputError: unknown ``kind``.
    """
    if kind == "points":
        return local_from_global_points(x, ego_pose)
    if kind == "vectors":
        return local_from_global_vectors(x, np.asarray(ego_pose, dtype=np.float64)[..., 2])
    if kind in ("poses", "boxes"):
        return local_from_global_poses(x, ego_pose)
    raise InputError(f"ego_from_global: kind must be one of {KINDS}, got {kind!r}")


def global_from_ego(x: np.ndarray, ego_pose: np.ndarray, kind: str = "points") -> np.ndarray:
    """Inverse of :func:`ego_from_global`."""
    if kind == "points":
        return global_from_local_points(x, ego_pose)
    if kind == "vectors":
        return global_from_local_vectors(x, np.asarray(ego_pose, dtype=np.float64)[..., 2])
    if kind in ("poses", "boxes"):
        return global_from_local_poses(x, ego_pose)
    raise InputError(f"global_from_ego: kind must be one of {KINDS}, got {kind!r}")


# --------------------------------------------------------------------------------------------
# Boxes, footprints, headings
# --------------------------------------------------------------------------------------------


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


def footprint_boxes(poses: np.ndarray, vehicle: VehicleParams) -> np.ndarray:
    """Footprint boxes of a vehicle at reference-point poses.

    Args:
        poses: ``(..., 3)`` ``[x, y, yaw]`` of the reference point (the ego frame's origin).
        vehicle: gives ``length_m``, ``width_m`` and ``center_offset_m`` (the footprint's
            centre lies that far ahead of the reference point along ``yaw``).

    Returns:
        ``(..., 5)`` float64 ``[cx, cy, yaw, length, width]`` in the poses' frame (yaw as given).
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim < 1 or poses.shape[-1] != 3:
        raise InputError(f"footprint_boxes: expected poses of shape (..., 3), got {poses.shape}")
    off = vehicle.center_offset_m
    yaw = poses[..., 2]
    cx = poses[..., 0] + off * np.cos(yaw)
    cy = poses[..., 1] + off * np.sin(yaw)
    return np.stack([cx, cy, yaw, np.full_like(cx, vehicle.length_m), np.full_like(cx, vehicle.width_m)], -1)


def footprint_corners(
    poses: np.ndarray, extent: tuple[float, float, float, float] | np.ndarray
) -> np.ndarray:
    """Corners of the rectangle ``[x_rear, x_front] x [y_right, y_left]`` of each pose's frame.

    Args:
        poses: ``(..., 3)`` ``[x, y, yaw]``.
        extent: ``(x_rear, x_front, y_right, y_left)`` in the pose's own frame, metres (for the
            ego footprint: ``VehicleParams.footprint_extent()``); or ``(..., 4)`` broadcastable.

    Returns:
        ``(..., 4, 2)`` float64 in the poses' parent frame, in :func:`box_corners`' order:
        front-left, rear-left, rear-right, front-right.
    """
    poses = np.asarray(poses, dtype=np.float64)
    e = np.asarray(extent, dtype=np.float64)
    rear, front, right, left = e[..., 0:1], e[..., 1:2], e[..., 2:3], e[..., 3:4]
    lx = np.concatenate([front, rear, rear, front], -1)
    ly = np.concatenate([left, left, right, right], -1)
    c, s = np.cos(poses[..., 2])[..., None], np.sin(poses[..., 2])[..., None]
    x = poses[..., 0:1] + c * lx - s * ly
    y = poses[..., 1:2] + s * lx + c * ly
    return np.stack([x, y], -1)


def rect_penetration_depth(points: np.ndarray, rects: np.ndarray) -> np.ndarray:
    """How deep points lie inside rectangles: the paper's ``D(p, c)`` (Sec. III-C).

    In the rectangle's frame, ``min(l / 2 - |x|, w / 2 - |y|)`` (the distance to the nearest
    side) for points strictly inside, 0 on the boundary and outside.

    Args:
        points: ``(..., P, 2)``.
        rects: ``(..., 5)`` ``[cx, cy, yaw, length, width]`` (broadcast against ``points``'
            leading dimensions ``...``).

    Returns:
        ``(..., P)`` float64, metres, ``>= 0`` (NaN where an input is NaN).
    """
    points = np.asarray(points, dtype=np.float64)
    rects = np.asarray(rects, dtype=np.float64)
    if points.ndim < 2 or points.shape[-1] != 2 or rects.ndim < 1 or rects.shape[-1] != 5:
        raise InputError(
            f"rect_penetration_depth: expected points (..., P, 2) and rects (..., 5), got {points.shape} and {rects.shape}"
        )
    r = rects[..., None, :]
    local = local_from_global_points(points, r[..., :3])
    depth = np.minimum(r[..., 3] / 2 - np.abs(local[..., 0]), r[..., 4] / 2 - np.abs(local[..., 1]))
    return np.maximum(depth, 0.0)


def motion_heading(
    xy: np.ndarray, yaw: np.ndarray | None, min_motion_m: float, initial: np.ndarray | float = 0.0
) -> np.ndarray:
    """Vehicle heading per step from logged yaw where known, else from the motion.

    Positions are of the reference point in the frame of the pose at step 0, which is not in
    ``xy``: the trajectory starts at the origin. The motion direction at step ``k`` is that
    of ``p[k+1] - p[k-1]`` (one-sided at the last step, ``p[-1] = 0``). Motion shorter than
    ``min_motion_m`` keeps the previous heading; motion more than 90 degrees from the
    previous heading is reversing, and the heading is its opposite.

    Args:
        xy: ``(..., T, 2)`` positions at steps ``1..T``, metres.
        yaw: ``(..., T)`` logged headings, NaN where unknown; or None (all unknown).
        min_motion_m: shortest motion that sets the heading, metres.
        initial: heading before step 1, radians, broadcastable to ``xy.shape[:-2]``.

    Returns:
        ``(..., T)`` float64 radians, **not** wrapped (a reversing step may give up to
        ``2 pi``; wrap with :func:`wrap_angle` where needed).
    """
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim < 2 or xy.shape[-1] != 2:
        raise InputError(f"motion_heading: expected xy of shape (..., T, 2), got {xy.shape}")
    lead, num_steps = xy.shape[:-2], xy.shape[-2]
    if yaw is not None:
        yaw = np.asarray(yaw, dtype=np.float64)
        if yaw.shape != xy.shape[:-1]:
            raise InputError(f"motion_heading: yaw must have shape {xy.shape[:-1]}, got {yaw.shape}")
    p = np.concatenate([np.zeros(lead + (1, 2)), xy], -2)
    nxt = np.concatenate([p[..., 2:, :], p[..., -1:, :]], -2)
    d = nxt - p[..., :-1, :]
    out = np.empty(lead + (num_steps,))
    prev = np.broadcast_to(np.asarray(initial, dtype=np.float64), lead)
    for k in range(num_steps):
        dk = d[..., k, :]
        ang = np.arctan2(dk[..., 1], dk[..., 0])
        moving = np.hypot(dk[..., 0], dk[..., 1]) >= min_motion_m
        reverse = np.cos(ang - prev) < 0
        ang = np.where(reverse, ang + np.pi, ang)
        h = np.where(moving, ang, prev)
        if yaw is not None:
            h = np.where(np.isfinite(yaw[..., k]), yaw[..., k], h)
        out[..., k] = h
        prev = h
    return out


# --------------------------------------------------------------------------------------------
# Polylines
# --------------------------------------------------------------------------------------------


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


__all__ = [
    "KINDS",
    "box_corners",
    "compose_poses",
    "ego_from_global",
    "footprint_boxes",
    "footprint_corners",
    "global_from_ego",
    "global_from_local_points",
    "global_from_local_poses",
    "global_from_local_vectors",
    "invert_pose",
    "local_from_global_points",
    "local_from_global_poses",
    "local_from_global_vectors",
    "motion_heading",
    "polyline_length",
    "rebase_poses",
    "rect_penetration_depth",
    "rotation_matrix",
    "sample_polyline",
    "wrap_angle",
]
