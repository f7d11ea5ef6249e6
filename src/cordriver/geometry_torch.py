"""Batched, differentiable torch twins of :mod:`cordriver.geometry` for the training loop.

Same names, layouts and conventions as the numpy module (poses ``[x, y, yaw]``, boxes
``[cx, cy, yaw, length, width]``, counter-clockwise angles, ``local_from_global_*`` /
``global_from_local_*`` named by their frames, poses broadcasting against the leading
dimensions of the geometry), so that a loss, the corridor refinement or the simulator can
switch between them. Every function

* takes any number of leading batch dimensions and broadcasts them, numpy style;
* keeps the dtype and device of its tensor inputs (Python floats and the
  :class:`~cordriver.vehicle.VehicleParams` numbers join in that dtype);
* has no host synchronisation (no ``.item()``, data-dependent shapes or Python branches on
  values) and no in-place operation on tensors autograd needs, so it can sit inside a
  loss and under ``torch.compile``.

Gradients are those of the formulas; the only non-smooth points are the angle wrap at
``+-pi`` (gradient 1 on both sides, the jump itself has none) and, in
:func:`rect_penetration_depth`, where ``|x|``, the ``min`` of the two side distances or the
clamp at 0 switch branch.

Example:
    >>> import torch
    >>> from cordriver.geometry_torch import rect_penetration_depth
    >>> rects = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0]], requires_grad=True)  # (B=1, 5)
    >>> points = torch.tensor([[[0.5, 0.2], [3.0, 0.0]]])  # (B=1, P=2, 2)
    >>> rect_penetration_depth(points, rects)  # doctest: +ELLIPSIS
    tensor([[0.8000, 0.0000]], grad_fn=...)
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from cordriver.errors import InputError

if TYPE_CHECKING:
    from cordriver.vehicle import VehicleParams

KINDS = ("points", "vectors", "poses", "boxes")


def _check_last(name: str, x: Tensor, size: int, what: str) -> None:
    if x.ndim < 1 or x.shape[-1] != size:
        raise InputError(f"{name}: expected {what} of shape (..., {size}), got {tuple(x.shape)}")


def wrap_angle(angle: Tensor) -> Tensor:
    """Wrap angles to (-pi, pi], elementwise, same shape."""
    wrapped = torch.remainder(angle + math.pi, 2 * math.pi) - math.pi
    return torch.where(wrapped == -math.pi, torch.full_like(wrapped, math.pi), wrapped)


def rotation_matrix(yaw: Tensor) -> Tensor:
    """Counter-clockwise rotation matrices ``(..., 2, 2)`` of angles ``(...)``."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


# --------------------------------------------------------------------------------------------
# Frame transforms
# --------------------------------------------------------------------------------------------


def local_from_global_vectors(vectors: Tensor, yaw: Tensor) -> Tensor:
    """Rotate vectors ``(..., 2)`` into a frame of heading ``yaw`` (broadcastable ``(...)``)."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    vx, vy = vectors[..., 0], vectors[..., 1]
    return torch.stack([c * vx + s * vy, -s * vx + c * vy], -1)


def global_from_local_vectors(vectors: Tensor, yaw: Tensor) -> Tensor:
    """Inverse of :func:`local_from_global_vectors`: the rotation by ``+yaw``, ``(..., 2)``."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    vx, vy = vectors[..., 0], vectors[..., 1]
    return torch.stack([c * vx - s * vy, s * vx + c * vy], -1)


def local_from_global_points(points: Tensor, pose: Tensor) -> Tensor:
    """Express points ``(..., 2)`` in the frame of ``pose`` ``(..., 3)`` (broadcast), ``(..., 2)``."""
    return local_from_global_vectors(points - pose[..., :2], pose[..., 2])


def global_from_local_points(points: Tensor, pose: Tensor) -> Tensor:
    """Inverse of :func:`local_from_global_points`."""
    return global_from_local_vectors(points, pose[..., 2]) + pose[..., :2]


def _with_pose_columns(x: Tensor, xy: Tensor, yaw: Tensor) -> Tensor:
    """``[xy, yaw, x[..., 3:]]`` over the broadcast leading shape (extra columns carried)."""
    lead = torch.broadcast_shapes(x.shape[:-1], xy.shape[:-1])
    parts = [xy.expand(lead + (2,)), yaw.expand(lead).unsqueeze(-1)]
    if x.shape[-1] > 3:
        parts.append(x[..., 3:].expand(lead + (x.shape[-1] - 3,)))
    return torch.cat(parts, -1)


def local_from_global_poses(poses: Tensor, pose: Tensor) -> Tensor:
    """Express poses ``(..., 3)`` or boxes ``(..., 5)`` in the frame of ``pose``; yaw wrapped."""
    xy = local_from_global_points(poses[..., :2], pose)
    return _with_pose_columns(poses, xy, wrap_angle(poses[..., 2] - pose[..., 2]))


def global_from_local_poses(poses: Tensor, pose: Tensor) -> Tensor:
    """Inverse of :func:`local_from_global_poses` (the same as ``compose_poses(pose, poses)``)."""
    return compose_poses(pose, poses)


def compose_poses(a: Tensor, b: Tensor) -> Tensor:
    """Pose (or box) ``b`` given in frame ``a`` (``(..., 3)``), expressed in ``a``'s parent frame."""
    xy = global_from_local_points(b[..., :2], a)
    return _with_pose_columns(b, xy, wrap_angle(a[..., 2] + b[..., 2]))


def invert_pose(a: Tensor) -> Tensor:
    """The inverse rigid transform of poses ``(..., 3)``."""
    xy = -local_from_global_vectors(a[..., :2], a[..., 2])
    return torch.cat([xy, wrap_angle(-a[..., 2]).unsqueeze(-1)], -1)


def rebase_poses(x: Tensor, from_pose: Tensor, to_pose: Tensor) -> Tensor:
    """Poses or boxes in the frame of global pose ``from_pose``, in the frame of ``to_pose``."""
    return compose_poses(compose_poses(invert_pose(to_pose), from_pose), x)


def ego_from_global(x: Tensor, ego_pose: Tensor, kind: str = "points") -> Tensor:
    """Express global geometry in the ego frame of ``ego_pose`` (``(..., 3)``, broadcast).

    Args:
        x: points ``(..., 2)``, vectors ``(..., 2)`` (rotated only), poses ``(..., 3)`` or
            boxes ``(..., 5)``, as ``kind`` says.
        ego_pose: ``(..., 3)`` global pose of the ego frame's origin.
        kind: one of :data:`KINDS`.

    Raises:
        InputError: unknown ``kind``.
    """
    if kind == "points":
        return local_from_global_points(x, ego_pose)
    if kind == "vectors":
        return local_from_global_vectors(x, ego_pose[..., 2])
    if kind in ("poses", "boxes"):
        return local_from_global_poses(x, ego_pose)
    raise InputError(f"ego_from_global: kind must be one of {KINDS}, got {kind!r}")


def global_from_ego(x: Tensor, ego_pose: Tensor, kind: str = "points") -> Tensor:
    """Inverse of :func:`ego_from_global`."""
    if kind == "points":
        return global_from_local_points(x, ego_pose)
    if kind == "vectors":
        return global_from_local_vectors(x, ego_pose[..., 2])
    if kind in ("poses", "boxes"):
        return global_from_local_poses(x, ego_pose)
    raise InputError(f"global_from_ego: kind must be one of {KINDS}, got {kind!r}")


# --------------------------------------------------------------------------------------------
# Boxes, footprints, penetration depth
# --------------------------------------------------------------------------------------------


def _corners(poses: Tensor, offsets: list[tuple[Tensor | float, Tensor | float]]) -> Tensor:
    """Points ``offsets`` (4 pairs ``(lx, ly)`` in each pose's frame) in the parent, ``(..., 4, 2)``.

    Offsets may be Python floats: they stay kernel arguments, never become a host-to-device copy.
    """
    x, y, yaw = poses[..., 0], poses[..., 1], poses[..., 2]
    c, s = torch.cos(yaw), torch.sin(yaw)
    gx = torch.stack([x + c * lx - s * ly for lx, ly in offsets], -1)
    gy = torch.stack([y + s * lx + c * ly for lx, ly in offsets], -1)
    return torch.stack([gx, gy], -1)


def box_corners(boxes: Tensor) -> Tensor:
    """Corners of boxes ``(..., 5)`` as ``(..., 4, 2)``: front-left, rear-left, rear-right, front-right."""
    _check_last("box_corners", boxes, 5, "boxes")
    hl, hw = boxes[..., 3] / 2, boxes[..., 4] / 2
    return _corners(boxes, [(hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw)])


def footprint_boxes(poses: Tensor, vehicle: VehicleParams) -> Tensor:
    """Footprint boxes ``(..., 5)`` of a vehicle at reference-point poses ``(..., 3)``.

    The box centre lies ``vehicle.center_offset_m`` ahead of the reference point along the
    pose's yaw; length and width are ``vehicle.length_m`` and ``vehicle.width_m``.
    """
    _check_last("footprint_boxes", poses, 3, "poses")
    yaw = poses[..., 2]
    off = vehicle.center_offset_m
    cx = poses[..., 0] + off * torch.cos(yaw)
    cy = poses[..., 1] + off * torch.sin(yaw)
    return torch.stack(
        [cx, cy, yaw, torch.full_like(cx, vehicle.length_m), torch.full_like(cx, vehicle.width_m)], -1
    )


def footprint_corners(poses: Tensor, extent: Tensor | tuple[float, float, float, float]) -> Tensor:
    """Corners ``(..., 4, 2)`` of the rectangle ``[x_rear, x_front] x [y_right, y_left]`` of each pose.

    Args:
        poses: ``(..., 3)``.
        extent: ``(x_rear, x_front, y_right, y_left)`` in the pose's frame (for the ego:
            ``VehicleParams.footprint_extent()``), or a tensor ``(..., 4)`` (broadcast).

    Returns:
        Corners in :func:`box_corners`' order, in the poses' parent frame.
    """
    _check_last("footprint_corners", poses, 3, "poses")
    if isinstance(extent, Tensor):
        rear, front, right, left = extent[..., 0], extent[..., 1], extent[..., 2], extent[..., 3]
    else:
        rear, front, right, left = (float(v) for v in extent)
    return _corners(poses, [(front, left), (rear, left), (rear, right), (front, right)])


def rect_penetration_depth(points: Tensor, rects: Tensor) -> Tensor:
    """How deep points lie inside rectangles (the paper's ``D(p, c)``), 0 outside.

    ``min(l / 2 - |x|, w / 2 - |y|)`` in the rectangle's frame, clamped at 0.

    Args:
        points: ``(..., P, 2)``.
        rects: ``(..., 5)`` ``[cx, cy, yaw, length, width]``, broadcast against ``points``'
            leading dimensions.

    Returns:
        ``(..., P)`` depth, metres, ``>= 0``; differentiable in both inputs (0 gradient outside).
    """
    if points.ndim < 2 or points.shape[-1] != 2:
        raise InputError(
            f"rect_penetration_depth: expected points of shape (..., P, 2), got {tuple(points.shape)}"
        )
    _check_last("rect_penetration_depth", rects, 5, "rects")
    r = rects.unsqueeze(-2)
    local = local_from_global_points(points, r[..., :3])
    depth = torch.minimum(r[..., 3] / 2 - local[..., 0].abs(), r[..., 4] / 2 - local[..., 1].abs())
    return depth.clamp_min(0.0)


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
    "rebase_poses",
    "rect_penetration_depth",
    "rotation_matrix",
    "wrap_angle",
]
