"""Corridor refinement (CorDriver+, paper Sec. III-E): the predicted corridor shrunk to the perception.

At each step ``t`` of each sample, a new maximum empty rectangle (the exact MER of
:mod:`cordriver.corridor.mer`) is solved with

* the **obstacles**: the predicted agent boxes at step ``t`` (the most likely mode of the
  motion head), sampled along their outlines every ``RefineConfig.point_step_m`` (corners
  kept), and the curb points;
* the **seed**: the predicted rectangle's centre ``(cx, cy)`` (the refined rectangle must
  contain it strictly inside);
* the **bounds**: the predicted rectangle itself (its length and width, its yaw).

Rectangles are oriented, so every problem is posed in its predicted rectangle's own frame
(origin at the centre, x along its yaw), where the bounds are ``[-l/2, l/2] x [-w/2, w/2]``
and the seed is the origin; the result is turned back into the sample's ego frame with the
same yaw. All ``B x N`` problems go to one call of the batched kernel.

Statuses (:class:`RefineStatus`):

* ``REFINED``: obstacle points were inside the predicted rectangle; the refined one is the
  largest rectangle inside it, around the seed, with none strictly inside;
* ``UNCHANGED``: no obstacle point inside the predicted rectangle: it is returned as is;
* ``SEED_BLOCKED`` (the documented fallback): the seed lies inside (or on the outline of) a
  predicted agent box, or exactly on an obstacle point, so no rectangle around it can be
  empty and still mean "drivable". The **predicted rectangle is kept unchanged** (refining
  would return the inside of the agent, or nothing); count these with
  :meth:`RefinedCorridor.counts`;
* ``INVALID``: the step is masked out (``step_valid`` False), or the predicted rectangle
  has a non-positive or non-finite size: returned unchanged.

Example:
    >>> import numpy as np
    >>> corridor = np.array([[[10.0, 0.0, 0.0, 20.0, 6.0]]])  # (B=1, N=1, 5)
    >>> curbs = np.array([[[10.0, 2.0]]])  # a curb point 2 m left of the centre
    >>> out = refine_corridors(corridor, curbs, np.ones((1, 1), bool))
    >>> out.corridor[0, 0].round(2).tolist(), RefineStatus(out.status[0, 0]).name
    ([10.0, -0.5, 0.0, 20.0, 5.0], 'REFINED')
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from cordriver.corridor.annotate import corridor_from_local
from cordriver.corridor.mer import MerStatus, max_empty_rectangles
from cordriver.errors import InputError
from cordriver.geometry import box_corners


class RefineStatus(enum.IntEnum):
    """How a refined rectangle was obtained (stored as int8)."""

    REFINED = 0
    UNCHANGED = 1
    SEED_BLOCKED = 2
    INVALID = 3


@dataclass(frozen=True)
class RefineConfig:
    """What counts as an obstacle in the refinement.

    Attributes:
        point_step_m: spacing of the points sampled along each agent box outline, metres
            (the annotation's ``delta_obs_m``, 0.5 m).
        use_agents: predicted agent boxes are obstacles (paper: yes).
        use_curbs: curb points are obstacles (paper: yes).
    """

    point_step_m: float = 0.5
    use_agents: bool = True
    use_curbs: bool = True

    def __post_init__(self) -> None:
        if not (np.isfinite(self.point_step_m) and self.point_step_m > 0):
            raise InputError(f"RefineConfig.point_step_m must be positive, got {self.point_step_m!r}")


REFINE_PAPER = RefineConfig()


@dataclass(frozen=True)
class RefinedCorridor:
    """Refined corridors of ``B`` samples x ``N`` steps.

    Attributes:
        corridor: ``(B, N, 5)`` float64 ``[cx, cy, yaw, length, width]``, sample's ego frame, metres.
        status: ``(B, N)`` int8 :class:`RefineStatus`.
        num_points: ``(B, N)`` int64 obstacle points inside the predicted rectangle.
    """

    corridor: np.ndarray
    status: np.ndarray
    num_points: np.ndarray

    @property
    def num_samples(self) -> int:
        return int(self.corridor.shape[0])

    def counts(self) -> dict[str, int]:
        """Steps per status name."""
        return {s.name.lower(): int((self.status == s).sum()) for s in RefineStatus}


def _to_rect_frame(points: np.ndarray, corridor: np.ndarray) -> np.ndarray:
    """``(B, N, P, 2)`` ego-frame points -> each step's rectangle frame."""
    c, s = np.cos(corridor[..., 2])[..., None], np.sin(corridor[..., 2])[..., None]
    d = points - corridor[:, :, None, :2]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def _agent_points(agent_boxes: np.ndarray, agent_valid: np.ndarray, step_m: float):
    """Outline points of every box: ``(B, N, K * P, 2)`` and their ``(B, N, K * P)`` mask."""
    b, k, n, _ = agent_boxes.shape
    boxes = np.transpose(agent_boxes, (0, 2, 1, 3)).reshape(-1, 5)  # (B * N * K, 5), (b, t, k) order
    valid = np.transpose(agent_valid, (0, 2, 1)).reshape(-1)
    if b * k * n == 0:
        return np.zeros((b, n, 0, 2)), np.zeros((b, n, 0), bool)
    # the same number of outline points for every box: outline of the largest box in steps of step_m
    size = np.where(valid[:, None], np.abs(boxes[:, 3:5]), 0.0)
    lmax, wmax = max(float(size[:, 0].max()), 1e-3), max(float(size[:, 1].max()), 1e-3)
    per_edge = np.array([lmax, wmax, lmax, wmax])
    num = np.maximum(np.ceil(per_edge / step_m).astype(np.int64), 1)
    frac = np.concatenate([np.arange(m) / m for m in num])  # (P,)
    edge = np.repeat(np.arange(4), num)
    corners = box_corners(boxes)  # (M, 4, 2): front-left, rear-left, rear-right, front-right
    start = corners[:, edge]
    end = np.roll(corners, -1, axis=1)[:, edge]
    pts = start + (end - start) * frac[None, :, None]  # (M, P, 2)
    p = pts.shape[1]
    mask = np.repeat(valid[:, None], p, 1)
    return pts.reshape(b, n, k * p, 2), mask.reshape(b, n, k * p)


def _seed_in_boxes(corridor: np.ndarray, agent_boxes: np.ndarray, agent_valid: np.ndarray) -> np.ndarray:
    """``(B, N)``: the rectangle's centre lies inside or on a valid agent box at that step."""
    seed = corridor[:, None, :, :2]  # (B, 1, N, 2)
    d = seed - agent_boxes[..., :2]  # (B, K, N, 2)
    c, s = np.cos(agent_boxes[..., 2]), np.sin(agent_boxes[..., 2])
    lx = c * d[..., 0] + s * d[..., 1]
    ly = -s * d[..., 0] + c * d[..., 1]
    inside = (np.abs(lx) <= np.abs(agent_boxes[..., 3]) / 2) & (np.abs(ly) <= np.abs(agent_boxes[..., 4]) / 2)
    return (inside & agent_valid).any(1)


def refinement_points(
    corridor: np.ndarray,
    curb_points: np.ndarray | None = None,
    curb_valid: np.ndarray | None = None,
    agent_boxes: np.ndarray | None = None,
    agent_valid: np.ndarray | None = None,
    *,
    config: RefineConfig = REFINE_PAPER,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The obstacle points of every step, as :func:`refine_corridors` sees them.

    Args: as :func:`refine_corridors`.

    Returns:
        ``(points, mask, seed_blocked)``: ``(B, N, P, 2)`` float64 points in the sample's ego
        frame (curb points, then the agent outlines of that step), ``(B, N, P)`` bool valid
        points, ``(B, N)`` bool the seed (the rectangle's centre) inside or on a valid agent box.

    Raises:
        InputError: inconsistent shapes.
    """
    corr = np.asarray(corridor, np.float64)
    if corr.ndim != 3 or corr.shape[-1] != 5:
        raise InputError(f"refine_corridors: corridor must be (B, N, 5), got {corr.shape}")
    b, n, _ = corr.shape
    clouds, masks = [], []
    if config.use_curbs and curb_points is not None:
        cp = np.asarray(curb_points, np.float64)
        cv = np.ones(cp.shape[:2], bool) if curb_valid is None else np.asarray(curb_valid, bool)
        if cp.ndim != 3 or cp.shape[0] != b or cp.shape[2] != 2 or cv.shape != cp.shape[:2]:
            raise InputError(
                f"refine_corridors: curb_points must be ({b}, C, 2) with curb_valid (B, C), got "
                f"{cp.shape} and {cv.shape}"
            )
        clouds.append(np.broadcast_to(cp[:, None], (b, n, *cp.shape[1:])))
        masks.append(np.broadcast_to((cv & np.isfinite(cp).all(-1))[:, None], (b, n, cp.shape[1])))
    seed_blocked = np.zeros((b, n), bool)
    if config.use_agents and agent_boxes is not None:
        ab = np.asarray(agent_boxes, np.float64)
        if ab.ndim != 4 or ab.shape[0] != b or ab.shape[2] != n or ab.shape[3] != 5:
            raise InputError(f"refine_corridors: agent_boxes must be ({b}, K, {n}, 5), got {ab.shape}")
        av = np.ones(ab.shape[:3], bool) if agent_valid is None else np.asarray(agent_valid, bool)
        if av.shape == ab.shape[:2]:
            av = np.broadcast_to(av[..., None], ab.shape[:3])
        if av.shape != ab.shape[:3]:
            raise InputError(f"refine_corridors: agent_valid must be {ab.shape[:3]}, got {av.shape}")
        av = av & np.isfinite(ab).all(-1)
        ab = np.where(av[..., None], ab, 0.0)
        pts, pm = _agent_points(ab, av, config.point_step_m)
        clouds.append(pts)
        masks.append(pm)
        seed_blocked = _seed_in_boxes(corr, ab, av)
    if clouds:
        cloud = np.concatenate(clouds, 2)
        mask = np.concatenate(masks, 2)
    else:
        cloud, mask = np.zeros((b, n, 0, 2)), np.zeros((b, n, 0), bool)
    return cloud, mask, seed_blocked


def refine_corridors(
    corridor: np.ndarray,
    curb_points: np.ndarray | None = None,
    curb_valid: np.ndarray | None = None,
    agent_boxes: np.ndarray | None = None,
    agent_valid: np.ndarray | None = None,
    *,
    step_valid: np.ndarray | None = None,
    config: RefineConfig = REFINE_PAPER,
) -> RefinedCorridor:
    """Refine predicted corridors against predicted obstacles (see the module docstring).

    Args:
        corridor: ``(B, N, 5)`` predicted ``[cx, cy, yaw, length, width]``, sample's ego frame.
        curb_points: ``(B, C, 2)`` curb points, same frame; ``curb_valid`` ``(B, C)`` bool.
        agent_boxes: ``(B, K, N, 5)`` predicted boxes ``[x, y, yaw, length, width]`` at each
            step (the most likely mode); ``agent_valid`` ``(B, K, N)`` (or ``(B, K)``) bool.
        step_valid: ``(B, N)`` bool, steps to refine (default all).
        config: :class:`RefineConfig`.

    Returns:
        :class:`RefinedCorridor`.

    Raises:
        InputError: inconsistent shapes.
    """
    corr = np.asarray(corridor, np.float64)
    if corr.ndim != 3 or corr.shape[-1] != 5:
        raise InputError(f"refine_corridors: corridor must be (B, N, 5), got {corr.shape}")
    b, n, _ = corr.shape
    cloud, mask, seed_blocked = refinement_points(
        corr, curb_points, curb_valid, agent_boxes, agent_valid, config=config
    )
    valid = np.ones((b, n), bool) if step_valid is None else np.asarray(step_valid, bool)
    if valid.shape != (b, n):
        raise InputError(f"refine_corridors: step_valid must be ({b}, {n}), got {valid.shape}")
    size_ok = np.isfinite(corr).all(-1) & (corr[..., 3] > 0) & (corr[..., 4] > 0)
    valid = valid & size_ok
    safe = np.where(valid[..., None], corr, np.array([0.0, 0.0, 0.0, 1.0, 1.0]))
    local = _to_rect_frame(cloud, safe)  # (B, N, P, 2)
    hl, hw = safe[..., 3:4] / 2, safe[..., 4:5] / 2
    inside = mask & (np.abs(local[..., 0]) < hl) & (np.abs(local[..., 1]) < hw) & valid[..., None]
    num_points = inside.sum(-1)
    offsets = np.zeros(b * n + 1, np.int64)
    np.cumsum(num_points.reshape(-1), out=offsets[1:])
    flat = local[inside]  # row-major: (b, t) order, the layout of offsets
    bounds = np.stack([-hl[..., 0], hl[..., 0], -hw[..., 0], hw[..., 0]], -1).reshape(-1, 4)
    res = max_empty_rectangles(flat, offsets=offsets, bounds=bounds, reference=(0.0, 0.0))
    rects = res.rects.reshape(b, n, 4)
    mer_status = res.status.reshape(b, n)
    refined = corridor_from_local(rects, safe[..., :3])  # each rectangle back from its predicted frame
    status = np.full((b, n), RefineStatus.REFINED, np.int8)
    status[num_points == 0] = RefineStatus.UNCHANGED
    blocked = (mer_status == MerStatus.BLOCKED) | seed_blocked
    status[blocked & valid] = RefineStatus.SEED_BLOCKED
    status[~valid] = RefineStatus.INVALID
    keep = status != RefineStatus.REFINED
    out = np.where(keep[..., None], corr, refined)
    return RefinedCorridor(corridor=out, status=status, num_points=num_points.astype(np.int64))


__all__ = [
    "REFINE_PAPER",
    "RefineConfig",
    "RefineStatus",
    "RefinedCorridor",
    "refine_corridors",
    "refinement_points",
]
