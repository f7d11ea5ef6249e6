"""Small ScenarioNet-format scenes built by code for the corridor tests (no real data needed).

A straight two-lane road along x: curbs at y = -3.5 and y = 7.0, lane dividers at
y = -1.75, 1.75 and 5.25. The ego starts in the lane at y = 0 and changes to the lane at
y = 3.5 between ``lane_change_s`` and ``lane_change_s + 3`` (crossing the divider at 1.75,
never touching the other two). Traffic: a car ahead in each lane, a pedestrian on the
sidewalk, a cone by the curb.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np

CURB_Y = (-3.5, 7.0)
DIVIDER_Y = (-1.75, 1.75, 5.25)
CROSSED_DIVIDER = 1  # index into DIVIDER_Y


def _track(
    pos: np.ndarray, heading: np.ndarray, kind: str, category: str, length: float, width: float, valid=None
) -> dict:
    n = len(pos)
    vel = np.gradient(pos[:, :2], 0.1, axis=0) if n > 1 else np.zeros((n, 2))
    return {
        "type": kind,
        "metadata": {"type": category},
        "state": {
            "position": np.c_[pos[:, :2], np.zeros(n)],
            "heading": heading,
            "velocity": vel,
            "valid": np.ones(n) if valid is None else np.asarray(valid, float),
            "length": np.full((n, 1), length),
            "width": np.full((n, 1), width),
            "height": np.full((n, 1), 1.5),
        },
    }


def scenario_dict(
    seed: int = 0, num_steps: int = 201, speed_mps: float = 6.0, lane_change_s: float = 8.0
) -> dict:
    """A ScenarioNet scenario dict (what ``pickle.load`` of a real file gives)."""
    rng = np.random.default_rng(seed)
    t = np.arange(num_steps) * 0.1
    x = speed_mps * t
    s = np.clip((t - lane_change_s) / 3.0, 0.0, 1.0)
    y = 3.5 * (3 * s**2 - 2 * s**3)  # smooth lane change
    heading = np.arctan2(np.gradient(y), np.gradient(x))
    tracks = {"ego": _track(np.c_[x, y], heading, "VEHICLE", "vehicle.car", 4.084, 1.85)}
    zeros = np.zeros(num_steps)
    gap = rng.uniform(9.0, 14.0)
    tracks["car_a"] = _track(np.c_[x + gap, zeros], zeros, "VEHICLE", "vehicle.car", 4.5, 1.9)
    tracks["car_b"] = _track(np.c_[x + gap + 35.0, zeros + 3.5], zeros, "VEHICLE", "vehicle.car", 4.8, 2.0)
    ped_x = rng.uniform(5.0, 15.0) + 1.2 * t
    tracks["ped"] = _track(np.c_[ped_x, zeros - 5.0], zeros, "PEDESTRIAN", "human.pedestrian.adult", 0.6, 0.6)
    tracks["cone"] = _track(
        np.c_[zeros + rng.uniform(40.0, 90.0), zeros - 3.0],
        zeros,
        "TRAFFIC_CONE",
        "movable_object.trafficcone",
        0.4,
        0.4,
    )
    xs = np.arange(-60.0, 260.0, 10.0)
    features = {}
    for i, cy in enumerate(CURB_Y):
        features[f"boundary_{i}"] = {
            "type": "ROAD_LINE_SOLID_SINGLE_WHITE",
            "polyline": np.c_[xs, np.full(len(xs), cy)],
        }
    for i, dy in enumerate(DIVIDER_Y):
        features[f"divider_{i}"] = {
            "type": "ROAD_LINE_BROKEN_SINGLE_WHITE",
            "polyline": np.c_[xs, np.full(len(xs), dy)],
        }
    return {
        "id": f"corridor-test-{seed:03d}",
        "length": num_steps,
        "metadata": {"sdc_id": "ego", "sample_rate": 0.1, "ts": t, "dataset": "nuscenes", "map": "test-road"},
        "tracks": tracks,
        "map_features": features,
    }


def write_scenarios(folder: Path, num: int, **kw) -> list[Path]:
    """Write ``num`` scenarios (seeds 0..num-1) as ScenarioNet pickles; returns their paths."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for seed in range(num):
        path = folder / f"corridor-test-{seed:03d}.pkl"
        with open(path, "wb") as fh:
            pickle.dump(scenario_dict(seed, **kw), fh)
        paths.append(path)
    return paths


def make_scene(seed: int = 0, **kw):
    """The scenario of ``seed`` read through the ScenarioNet reader, as a :class:`Scene`."""
    import tempfile

    from cordriver.sources.scenarionet import read_scenario

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "scene.pkl"
        with open(path, "wb") as fh:
            pickle.dump(scenario_dict(seed, **kw), fh)
        return read_scenario(path)
