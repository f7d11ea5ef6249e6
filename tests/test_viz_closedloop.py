"""Closed-loop animation frames: size, the view turning with the ego, flags drawn when they fire."""

from __future__ import annotations

import numpy as np
import pytest
from _sim_scenes import LANE_OFFSET_M, car_boxes, ego_poses_at_speed, make_scene

from cordriver.scene import AgentCategory
from cordriver.sim import SceneWorld, SimConfig, expert_rollout, make_planner, simulate_scene
from cordriver.viz_closedloop import EGO_COLOR, FLAG_COLOR, render_rollout, rollout_flags


def _rgb(hex_color: str) -> np.ndarray:
    return np.array([int(hex_color[i : i + 2], 16) for i in (1, 3, 5)])


def _mask(frame: np.ndarray, hex_color: str, tol: int = 12) -> np.ndarray:
    return (np.abs(frame.astype(int) - _rgb(hex_color)) <= tol).all(-1)


@pytest.fixture(scope="module")
def crash():
    n = 60
    parked = car_boxes(np.full(n, 40.0), -LANE_OFFSET_M)
    world = SceneWorld(make_scene(ego_poses_at_speed(np.full(n, 8.0)), [parked], [AgentCategory.VEHICLE]))
    return world, simulate_scene(world, make_planner("constant-velocity"), SimConfig())


def test_frames_are_at_least_800_px_and_flag_the_collision(crash):
    world, rollout = crash
    flags = rollout_flags(rollout, world)
    assert flags["collision"].any() and flags["at_fault"].any()
    assert not flags["off_road"].any() and not flags["wrong_direction"].any()
    frames = render_rollout(rollout, world, stride=1)
    assert frames[0].shape[0] >= 800 and frames[0].shape[1] >= 800
    hit = int(np.argmax(flags["collision"]))
    assert _mask(frames[hit], FLAG_COLOR).sum() > 500  # the badge
    assert _mask(frames[0], FLAG_COLOR).sum() == 0


def test_wrong_direction_flag():
    ego = ego_poses_at_speed(np.full(30, 5.0), y=LANE_OFFSET_M)  # in the oncoming lane
    world = SceneWorld(make_scene(ego))
    assert rollout_flags(expert_rollout(world), world)["wrong_direction"][1:].all()


@pytest.mark.parametrize("yaw", [0.0, np.pi / 2, 2.5])
def test_the_view_turns_with_the_ego(yaw):
    """Whatever the ego's heading, its footprint is drawn upright (longer than wide) at the centre."""
    n = 10
    local = ego_poses_at_speed(np.full(n, 5.0))
    c, s = np.cos(yaw), np.sin(yaw)
    poses = np.stack(
        [c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1], np.full(n, yaw)], -1
    )
    world = SceneWorld(make_scene(poses))
    frame = render_rollout(expert_rollout(world), world, stride=n)[0]
    rows, cols = np.nonzero(_mask(frame, EGO_COLOR, tol=40) & ~_mask(frame, "#ffffff", tol=5))
    # the footprint: the green pixels near the centre (the driven path is a thin line)
    near = (np.abs(rows - frame.shape[0] / 2) < 60) & (np.abs(cols - frame.shape[1] / 2) < 60)
    height = np.ptp(rows[near])
    width = np.ptp(cols[near])
    assert height > 1.8 * width
