"""Hand-built scenes for the closed-loop tests: a straight two-way road along +x.

Curbs at ``y = +-ROAD_HALF_WIDTH_M``; the ego's lane centreline at ``y = -LANE_OFFSET_M``
runs along +x, the oncoming one at ``y = +LANE_OFFSET_M`` along -x; the divider at ``y = 0``.
"""

from __future__ import annotations

import numpy as np

from cordriver.scene import AgentCategory, AgentTracks, EgoTrack, MapLayers, Polylines, Scene
from cordriver.vehicle import NUSCENES_EGO

DT_S = 0.1
ROAD_HALF_WIDTH_M = 5.0
LANE_OFFSET_M = 1.75
ROAD_X_M = (-100.0, 400.0)


def road_map() -> MapLayers:
    x0, x1 = ROAD_X_M
    xs = np.linspace(x0, x1, 251)
    line = lambda y: np.stack([xs, np.full_like(xs, y)], -1)  # noqa: E731
    return MapLayers(
        road_boundary=Polylines.from_list(
            [line(ROAD_HALF_WIDTH_M), line(-ROAD_HALF_WIDTH_M)], ["curb_l", "curb_r"]
        ),
        lane_divider=Polylines.from_list([line(0.0)], ["divider"]),
        lane_centerline=Polylines.from_list(
            [line(-LANE_OFFSET_M), line(LANE_OFFSET_M)[::-1]], ["ego_lane", "oncoming"]
        ),
    )


def ego_poses_at_speed(speeds: np.ndarray, y: float = -LANE_OFFSET_M, x0: float = 0.0) -> np.ndarray:
    """Poses ``(T, 3)`` along +x at ``y`` with the given speed profile ``(T,)`` (trapezoidal integration)."""
    speeds = np.asarray(speeds, np.float64)
    x = x0 + np.concatenate([[0.0], np.cumsum(0.5 * (speeds[1:] + speeds[:-1]) * DT_S)])
    return np.stack([x, np.full_like(x, y), np.zeros_like(x)], -1)


def make_scene(
    ego_poses: np.ndarray,
    agent_boxes: list[np.ndarray] = (),
    agent_categories: list[int] = (),
    agent_velocity: list[np.ndarray] | None = None,
    scene_id: str = "road",
) -> Scene:
    """A scene on :func:`road_map` with the given ego poses ``(T, 3)`` and agent boxes ``(T, 5)`` each.

    Agent velocities default to the finite differences of their boxes.
    """
    ego_poses = np.asarray(ego_poses, np.float64)
    t = len(ego_poses)
    boxes = np.asarray(agent_boxes, np.float64).reshape(-1, t, 5)
    a = len(boxes)
    if agent_velocity is None:
        vel = np.gradient(boxes[..., :2], DT_S, axis=1) if a else np.zeros((0, t, 2))
    else:
        vel = np.asarray(agent_velocity, np.float64).reshape(a, t, 2)
    ego_vel = np.gradient(ego_poses[:, :2], DT_S, axis=0)
    cats = np.asarray(agent_categories, np.int64).reshape(a)
    names = {int(c): c.name.lower() for c in AgentCategory}
    return Scene(
        scene_id=scene_id,
        source="test",
        dt_s=DT_S,
        timestamps_s=DT_S * np.arange(t),
        ego=EgoTrack(ego_poses, ego_vel, np.ones(t, bool)),
        agents=AgentTracks(
            tuple(f"agent{i}" for i in range(a)),
            cats,
            tuple(names[int(c)] for c in cats),
            boxes,
            vel,
            np.ones((a, t), bool),
        ),
        map=road_map(),
        keyframes=np.arange(0, t, 5, dtype=np.int64),
        vehicle=NUSCENES_EGO,
    )


def car_boxes(
    x: np.ndarray, y: float, yaw: float = 0.0, length: float = 4.5, width: float = 1.9
) -> np.ndarray:
    """Boxes ``(T, 5)`` of a car whose centre moves along ``x (T,)`` at ``y``."""
    x = np.asarray(x, np.float64)
    return np.stack(
        [x, np.full_like(x, y), np.full_like(x, yaw), np.full_like(x, length), np.full_like(x, width)], -1
    )
