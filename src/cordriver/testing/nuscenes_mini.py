"""A tiny but complete nuScenes-format dataroot, written by code, that the real devkit loads.

:func:`write_nuscenes_mini` writes ``<root>/v1.0-mini/*.json`` (all 13 tables), a map mask PNG
per log, one map expansion ``maps/expansion/singapore-onenorth.json`` (version 1.3: road
segments, lanes, a lane connector, road and lane dividers, two pedestrian crossings, arcline
paths) and, optionally, CAN bus files. Two short scenes:

* ``scene-0061`` (split ``mini_train``): 10 keyframes straight along the middle lane, with a
  lead car, a parked truck, a pedestrian on a crossing (keyframes 2..7), a bicycle with a gap
  in its annotations (missing at keyframe 2), and a cone annotated once. CAN bus present.
* ``scene-0103`` (split ``mini_val``): 12 keyframes turning left at the intersection along
  the lane connector, with an oncoming car and a parked car. No CAN bus.

Ego poses carry a small pitch and the LIDAR_TOP calibrations are real-looking, not exactly
``-pi/2``, so frame conversions are exercised for real. :class:`MiniTruth` returns what was
written, so tests can check a reader against the construction.
"""

from __future__ import annotations

import hashlib
import json
import math
import pickle
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

LOCATION = "singapore-onenorth"
VERSION = "v1.0-mini"
MAP_ORIGIN = (400.0, 1000.0)  # the local layout below is shifted by this in the map frame

# Two LIDAR_TOP calibrations of nuScenes-like values (one per log).
LIDAR_CALIBRATIONS = (
    (
        [0.943713, 0.0, 1.84023],
        [0.7077955119163518, -0.006492242056004365, 0.010646214713995808, -0.7063073142877817],
    ),
    (
        [0.985793, 0.0, 1.84019],
        [0.706749235646644, -0.015300993788500868, 0.01739745181256607, -0.7070846669051719],
    ),
)


def token(*parts: object) -> str:
    """A deterministic 32-hex token, like nuScenes tokens."""
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def quaternion(yaw: float, pitch: float = 0.0, roll: float = 0.0) -> list[float]:
    """``[w, x, y, z]`` of the intrinsic z-y-x rotation (yaw, then pitch, then roll)."""
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    return [
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ]


@dataclass
class MiniScene:
    """What was written for one scene (map frame, metres, radians)."""

    name: str
    token: str
    sample_tokens: list[str]
    lidar_tokens: list[str]
    timestamps_us: list[int]
    ego_xy_yaw: np.ndarray  # (K, 3)
    lidar_translation: list[float]
    lidar_rotation: list[float]
    # instance token -> {keyframe: (x, y, yaw, length, width, num_lidar_pts, num_radar_pts)}
    agents: dict[str, dict[int, tuple]] = field(default_factory=dict)
    agent_category: dict[str, str] = field(default_factory=dict)
    has_can_bus: bool = False


@dataclass
class MiniTruth:
    """The dataroot written by :func:`write_nuscenes_mini` and what it contains."""

    dataroot: Path
    version: str
    scenes: dict[str, MiniScene]
    location: str = LOCATION

    @property
    def scene_names(self) -> list[str]:
        return list(self.scenes)


# --------------------------------------------------------------------------------------------
# Map expansion
# --------------------------------------------------------------------------------------------


class _MapBuilder:
    def __init__(self) -> None:
        self.nodes: list[dict] = []
        self.lines: list[dict] = []
        self.polygons: list[dict] = []
        self.layers: dict[str, list] = {
            k: []
            for k in (
                "drivable_area",
                "road_segment",
                "road_block",
                "lane",
                "ped_crossing",
                "walkway",
                "stop_line",
                "carpark_area",
                "road_divider",
                "lane_divider",
                "traffic_light",
                "lane_connector",
            )
        }
        self.arcline: dict[str, list[dict]] = {}
        self.connectivity: dict[str, dict] = {}

    def node(self, x: float, y: float) -> str:
        t = token("node", len(self.nodes))
        self.nodes.append({"token": t, "x": x + MAP_ORIGIN[0], "y": y + MAP_ORIGIN[1]})
        return t

    def line(self, pts) -> str:
        t = token("line", len(self.lines))
        self.lines.append({"token": t, "node_tokens": [self.node(*p) for p in pts]})
        return t

    def polygon(self, pts, holes=()) -> str:
        t = token("polygon", len(self.polygons))
        self.polygons.append(
            {
                "token": t,
                "exterior_node_tokens": [self.node(*p) for p in pts],
                "holes": [{"node_tokens": [self.node(*p) for p in h]} for h in holes],
            }
        )
        return t


def _rect(x0: float, y0: float, x1: float, y1: float) -> list[tuple[float, float]]:
    return [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]


def _straight_arcline(x0: float, y0: float, yaw: float, length: float) -> dict:
    return {
        "start_pose": [x0 + MAP_ORIGIN[0], y0 + MAP_ORIGIN[1], yaw],
        "end_pose": [
            x0 + MAP_ORIGIN[0] + length * math.cos(yaw),
            y0 + MAP_ORIGIN[1] + length * math.sin(yaw),
            yaw,
        ],
        "shape": "LSL",
        "radius": 999.0,
        "segment_length": [0.0, length, 0.0],
    }


TURN_RADIUS_M = 9.0
TURN_CENTER = (116.0, -2.0 + TURN_RADIUS_M)  # left turn from the middle eastbound lane into the side road


def map_expansion() -> dict:
    """The map expansion JSON (a T junction: an east-west road and a road going north at x = 116..128)."""
    mb = _MapBuilder()
    da = token("drivable_area", 0)
    outline = [(0, -8), (240, -8), (240, 4), (128, 4), (128, 80), (116, 80), (116, 4), (0, 4)]
    mb.layers["drivable_area"].append({"token": da, "polygon_tokens": [mb.polygon(outline)]})
    segments = {
        "west": (_rect(0, -8, 116, 4), False),
        "junction": (_rect(116, -8, 128, 4), True),
        "east": (_rect(128, -8, 240, 4), False),
        "north": (_rect(116, 4, 128, 80), False),
    }
    seg_tok = {}
    for name, (pts, inter) in segments.items():
        seg_tok[name] = token("road_segment", name)
        mb.layers["road_segment"].append(
            {
                "token": seg_tok[name],
                "polygon_token": mb.polygon(pts),
                "is_intersection": inter,
                "drivable_area_token": da,
            }
        )

    def lane(name: str, pts, arclines, layer: str = "lane") -> str:
        t = token(layer, name)
        rec = {"token": t, "polygon_token": mb.polygon(pts)}
        if layer == "lane":
            rec.update(
                lane_type="CAR",
                from_edge_line_token=mb.line([pts[0], pts[3]]),
                to_edge_line_token=mb.line([pts[1], pts[2]]),
                left_lane_divider_segments=[],
                right_lane_divider_segments=[],
            )
        mb.layers[layer].append(rec)
        if arclines:
            mb.arcline[t] = arclines
        mb.connectivity[t] = {"incoming": [], "outgoing": []}
        return t

    lane("w_outer_east", _rect(0, -8, 116, -4), [_straight_arcline(0, -6, 0.0, 116)])
    w_mid = lane("w_mid_east", _rect(0, -4, 116, 0), [_straight_arcline(0, -2, 0.0, 116)])
    lane("w_west", _rect(0, 0, 116, 4), [_straight_arcline(116, 2, math.pi, 116)])
    lane("e_outer_east", _rect(128, -8, 240, -4), [_straight_arcline(128, -6, 0.0, 112)])
    lane("e_mid_east", _rect(128, -4, 240, 0), [_straight_arcline(128, -2, 0.0, 112)])
    lane("e_west", _rect(128, 0, 240, 4), [])  # no arcline path: no centre line (as for a few real lanes)
    north = lane("n_north", _rect(122, 4, 128, 80), [_straight_arcline(125, 7, math.pi / 2, 73)])
    lane("n_south", _rect(116, 4, 122, 80), [_straight_arcline(119, 80, -math.pi / 2, 76)])
    # Lane connector: quarter annulus around the turn centre, radii 6..12.
    cx, cy = TURN_CENTER
    arc = np.linspace(-math.pi / 2, 0.0, 10)
    outer = [(cx + 12 * math.cos(a), cy + 12 * math.sin(a)) for a in arc]
    inner = [(cx + 6 * math.cos(a), cy + 6 * math.sin(a)) for a in arc[::-1]]
    conn = lane(
        "turn_left",
        outer + inner,
        [
            {
                "start_pose": [116.0 + MAP_ORIGIN[0], -2.0 + MAP_ORIGIN[1], 0.0],
                "end_pose": [cx + TURN_RADIUS_M + MAP_ORIGIN[0], cy + MAP_ORIGIN[1], math.pi / 2],
                "shape": "LSL",
                "radius": TURN_RADIUS_M,
                "segment_length": [TURN_RADIUS_M * math.pi / 2, 0.0, 0.0],
            }
        ],
        layer="lane_connector",
    )
    mb.connectivity[w_mid]["outgoing"].append(conn)
    mb.connectivity[conn] = {"incoming": [w_mid], "outgoing": [north]}
    mb.connectivity[north]["incoming"].append(conn)

    for name, pts, seg in (
        ("w", [(0, 0), (116, 0)], "west"),
        ("e", [(128, 0), (240, 0)], "east"),
        ("n", [(122, 4), (122, 80)], "north"),
    ):
        mb.layers["road_divider"].append(
            {
                "token": token("road_divider", name),
                "line_token": mb.line(pts),
                "road_segment_token": seg_tok[seg],
            }
        )
    for name, pts in (("w", [(0, -4), (116, -4)]), ("e", [(128, -4), (240, -4)])):
        ltok = mb.line(pts)
        node_toks = next(ln["node_tokens"] for ln in mb.lines if ln["token"] == ltok)
        mb.layers["lane_divider"].append(
            {
                "token": token("lane_divider", name),
                "line_token": ltok,
                "lane_divider_segments": [
                    {"node_token": n, "segment_type": "DOUBLE_DASHED_WHITE"} for n in node_toks
                ],
            }
        )
    for name, pts, seg in (("w", _rect(100, -8, 106, 4), "west"), ("n", _rect(116, 10, 128, 15), "north")):
        mb.layers["ped_crossing"].append(
            {
                "token": token("ped_crossing", name),
                "polygon_token": mb.polygon(pts),
                "road_segment_token": seg_tok[seg],
            }
        )

    return {
        "version": "1.3",
        "canvas_edge": [2000.0, 2000.0],
        "polygon": mb.polygons,
        "line": mb.lines,
        "node": mb.nodes,
        **mb.layers,
        "arcline_path_3": mb.arcline,
        "connectivity": mb.connectivity,
    }


# --------------------------------------------------------------------------------------------
# Scenes
# --------------------------------------------------------------------------------------------


def _ego_straight(num: int) -> np.ndarray:
    x = 20.0 + 6.0 * 0.5 * np.arange(num)
    return np.stack([x, np.full(num, -2.0), np.full(num, 0.02 * np.sin(np.arange(num)))], -1)


def _ego_turn(num: int) -> np.ndarray:
    """Along the middle lane to x = 116, the quarter circle of radius 9, then north; 6 m/s."""
    s = 6.0 * 0.5 * np.arange(num)
    start = 95.0
    straight = 116.0 - start
    arc_len = TURN_RADIUS_M * math.pi / 2
    out = []
    for d in s:
        if d <= straight:
            out.append((start + d, -2.0, 0.0))
        elif d <= straight + arc_len:
            a = (d - straight) / TURN_RADIUS_M
            out.append(
                (
                    TURN_CENTER[0] + TURN_RADIUS_M * math.sin(a),
                    TURN_CENTER[1] - TURN_RADIUS_M * math.cos(a),
                    a,
                )
            )
        else:
            out.append((TURN_CENTER[0] + TURN_RADIUS_M, TURN_CENTER[1] + d - straight - arc_len, math.pi / 2))
    return np.asarray(out)


def _scene_specs() -> list[dict]:
    """Per scene: ego path, agents {name: (category, {keyframe: (x, y, yaw, l, w, lidar, radar)})}."""
    n_a, n_b = 10, 12
    ego_a = _ego_straight(n_a)
    agents_a = {
        "lead_car": (
            "vehicle.car",
            {k: (35.0 + 2.5 * k, -2.0, 0.0, 4.6, 1.9, 120 - 5 * k, 3) for k in range(n_a)},
        ),
        "parked_truck": ("vehicle.truck", {k: (60.0, -6.2, 0.01, 8.0, 2.5, 300 + k, 5) for k in range(n_a)}),
        "pedestrian": (
            "human.pedestrian.adult",
            {
                k: (103.0, -8.0 + 0.6 * (k - 2), math.pi / 2, 0.7, 0.7, 0 if k == 5 else 12, 0)
                for k in range(2, 8)
            },
        ),
        "bicycle": (
            "vehicle.bicycle",
            {k: (25.0 + 2.0 * k, 2.5, math.pi, 1.8, 0.6, 20, 1) for k in (0, 1, 3, 4, 5)},
        ),
        "cone": ("movable_object.trafficcone", {4: (45.0, -4.3, 0.0, 0.4, 0.4, 8, 0)}),
    }
    ego_b = _ego_turn(n_b)
    agents_b = {
        "oncoming_car": (
            "vehicle.car",
            {k: (150.0 - 3.0 * k, 2.0, math.pi, 4.4, 1.8, 80, 2) for k in range(n_b)},
        ),
        "parked_car": ("vehicle.car", {k: (119.0, 40.0, -math.pi / 2, 4.2, 1.8, 50, 0) for k in range(n_b)}),
    }
    return [
        {
            "name": "scene-0061",
            "log": 0,
            "ego": ego_a,
            "agents": agents_a,
            "t0": 1532402927647951,
            "can_bus": True,
        },
        {
            "name": "scene-0103",
            "log": 1,
            "ego": ego_b,
            "agents": agents_b,
            "t0": 1533151603547590,
            "can_bus": False,
        },
    ]


def _png(path: Path, size: int = 8) -> None:
    """A small grayscale PNG (the devkit only checks that the map mask file exists)."""
    raw = b"".join(b"\x00" + bytes([255 if (i + j) % 2 else 0 for i in range(size)]) for j in range(size))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data))
            + kind
            + data
            + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
        )

    ihdr = struct.pack(">IIBBBBB", size, size, 8, 0, 0, 0, 0)
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b"")
    )


def _dump(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=0))


def write_nuscenes_mini(
    root: str | Path, *, version: str = VERSION, with_map: bool = True, with_can_bus: bool = True
) -> MiniTruth:
    """Write the tiny dataroot under ``root`` and return what it contains.

    Args:
        root: the dataroot to create (parents included).
        version: the version folder name (the scenes belong to v1.0-mini's splits).
        with_map: write the map expansion (False tests the missing-map error).
        with_can_bus: write ``<root>/can_bus/scene-0061_{pose,steeranglefeedback}.json``.
    """
    root = Path(root)
    table_dir = root / version
    table_dir.mkdir(parents=True, exist_ok=True)
    (root / "maps").mkdir(exist_ok=True)

    categories = [
        "vehicle.car",
        "vehicle.truck",
        "human.pedestrian.adult",
        "vehicle.bicycle",
        "movable_object.trafficcone",
    ]
    category = [
        {"token": token("category", c), "name": c, "description": c, "index": i}
        for i, c in enumerate(categories)
    ]
    attribute = [
        {"token": token("attribute", a), "name": a, "description": a}
        for a in ("vehicle.moving", "vehicle.parked", "pedestrian.moving")
    ]
    visibility = [
        {"token": str(i), "level": lvl, "description": lvl}
        for i, lvl in enumerate(["v0-40", "v40-60", "v60-80", "v80-100"], 1)
    ]
    sensors = {"LIDAR_TOP": "lidar", "CAM_FRONT": "camera", "RADAR_FRONT": "radar"}
    sensor = [{"token": token("sensor", ch), "channel": ch, "modality": mod} for ch, mod in sensors.items()]

    calibrated_sensor, log, map_table, scene_table = [], [], [], []
    sample, sample_data, ego_pose, instance, sample_annotation = [], [], [], [], []
    truth: dict[str, MiniScene] = {}

    for log_idx, (lt, lr) in enumerate(LIDAR_CALIBRATIONS):
        calibrated_sensor.append(
            {
                "token": token("cs", log_idx, "LIDAR_TOP"),
                "sensor_token": token("sensor", "LIDAR_TOP"),
                "translation": lt,
                "rotation": lr,
                "camera_intrinsic": [],
            }
        )
        calibrated_sensor.append(
            {
                "token": token("cs", log_idx, "CAM_FRONT"),
                "sensor_token": token("sensor", "CAM_FRONT"),
                "translation": [1.7, 0.0, 1.5],
                "rotation": [0.5, -0.5, 0.5, -0.5],
                "camera_intrinsic": [[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]],
            }
        )
        log.append(
            {
                "token": token("log", log_idx),
                "logfile": f"n015-tiny-{log_idx}",
                "vehicle": "n015",
                "date_captured": "2018-07-24",
                "location": LOCATION,
            }
        )
    for log_idx in range(len(LIDAR_CALIBRATIONS)):
        mtok = token("map", log_idx)
        map_table.append(
            {
                "token": mtok,
                "log_tokens": [token("log", log_idx)],
                "category": "semantic_prior",
                "filename": f"maps/{mtok}.png",
            }
        )
        _png(root / "maps" / f"{mtok}.png")

    cat_tok = {c: token("category", c) for c in categories}
    for spec in _scene_specs():
        name, log_idx, ego = spec["name"], spec["log"], spec["ego"]
        num = len(ego)
        stok = token("scene", name)
        rng = np.random.default_rng(len(name) + log_idx)
        ts = [spec["t0"]]
        for _ in range(num - 1):
            ts.append(ts[-1] + 500_000 + int(rng.integers(-20_000, 20_000)))
        s_toks = [token("sample", name, k) for k in range(num)]
        lidar_toks = [token("sd", name, "LIDAR_TOP", k) for k in range(num)]
        for k in range(num):
            sample.append(
                {
                    "token": s_toks[k],
                    "timestamp": ts[k],
                    "prev": s_toks[k - 1] if k else "",
                    "next": s_toks[k + 1] if k + 1 < num else "",
                    "scene_token": stok,
                }
            )
        # LIDAR_TOP: a key frame per sample and one sweep between consecutive ones; CAM_FRONT key frames.
        lidar_chain: list[dict] = []
        for k in range(num):
            x, y, yaw = ego[k]
            ep = token("ego_pose", name, k)
            ego_pose.append(
                {
                    "token": ep,
                    "timestamp": ts[k],
                    "rotation": quaternion(yaw, pitch=0.01, roll=-0.005),
                    "translation": [x + MAP_ORIGIN[0], y + MAP_ORIGIN[1], 0.0],
                }
            )
            lidar_chain.append(
                {
                    "token": lidar_toks[k],
                    "sample_token": s_toks[k],
                    "ego_pose_token": ep,
                    "calibrated_sensor_token": token("cs", log_idx, "LIDAR_TOP"),
                    "timestamp": ts[k],
                    "fileformat": "pcd",
                    "is_key_frame": True,
                    "height": 0,
                    "width": 0,
                    "filename": f"samples/LIDAR_TOP/{name}_{k}.pcd.bin",
                }
            )
            if k + 1 < num:
                tm = (ts[k] + ts[k + 1]) // 2
                xm, ym, yawm = (ego[k] + ego[k + 1]) / 2
                epm = token("ego_pose", name, k, "sweep")
                ego_pose.append(
                    {
                        "token": epm,
                        "timestamp": tm,
                        "rotation": quaternion(yawm),
                        "translation": [xm + MAP_ORIGIN[0], ym + MAP_ORIGIN[1], 0.0],
                    }
                )
                lidar_chain.append(
                    {
                        "token": token("sd", name, "LIDAR_TOP", k, "sweep"),
                        "sample_token": s_toks[k + 1],
                        "ego_pose_token": epm,
                        "calibrated_sensor_token": token("cs", log_idx, "LIDAR_TOP"),
                        "timestamp": tm,
                        "fileformat": "pcd",
                        "is_key_frame": False,
                        "height": 0,
                        "width": 0,
                        "filename": f"sweeps/LIDAR_TOP/{name}_{k}.pcd.bin",
                    }
                )
            cam = token("sd", name, "CAM_FRONT", k)
            sample_data.append(
                {
                    "token": cam,
                    "sample_token": s_toks[k],
                    "ego_pose_token": ep,
                    "calibrated_sensor_token": token("cs", log_idx, "CAM_FRONT"),
                    "timestamp": ts[k],
                    "fileformat": "jpg",
                    "is_key_frame": True,
                    "height": 900,
                    "width": 1600,
                    "filename": f"samples/CAM_FRONT/{name}_{k}.jpg",
                    "prev": token("sd", name, "CAM_FRONT", k - 1) if k else "",
                    "next": token("sd", name, "CAM_FRONT", k + 1) if k + 1 < num else "",
                }
            )
        for i, rec in enumerate(lidar_chain):
            rec["prev"] = lidar_chain[i - 1]["token"] if i else ""
            rec["next"] = lidar_chain[i + 1]["token"] if i + 1 < len(lidar_chain) else ""
        sample_data.extend(lidar_chain)

        ms = MiniScene(
            name,
            stok,
            s_toks,
            lidar_toks,
            ts,
            np.array([[x + MAP_ORIGIN[0], y + MAP_ORIGIN[1], yaw] for x, y, yaw in ego]),
            *LIDAR_CALIBRATIONS[log_idx],
            has_can_bus=with_can_bus and spec["can_bus"],
        )
        for aname, (cat, frames) in spec["agents"].items():
            itok = token("instance", name, aname)
            keys = sorted(frames)
            atoks = [token("ann", name, aname, k) for k in keys]
            instance.append(
                {
                    "token": itok,
                    "category_token": cat_tok[cat],
                    "nbr_annotations": len(keys),
                    "first_annotation_token": atoks[0],
                    "last_annotation_token": atoks[-1],
                }
            )
            ms.agent_category[itok] = cat
            ms.agents[itok] = {}
            for j, k in enumerate(keys):
                x, y, yaw, length, width, nl, nr = frames[k]
                sample_annotation.append(
                    {
                        "token": atoks[j],
                        "sample_token": s_toks[k],
                        "instance_token": itok,
                        "visibility_token": "4",
                        "attribute_tokens": [token("attribute", "vehicle.moving")]
                        if cat.startswith("vehicle")
                        else [],
                        "translation": [x + MAP_ORIGIN[0], y + MAP_ORIGIN[1], 0.8],
                        "size": [width, length, 1.6],
                        "rotation": quaternion(yaw),
                        "prev": atoks[j - 1] if j else "",
                        "next": atoks[j + 1] if j + 1 < len(keys) else "",
                        "num_lidar_pts": nl,
                        "num_radar_pts": nr,
                    }
                )
                ms.agents[itok][k] = (x + MAP_ORIGIN[0], y + MAP_ORIGIN[1], yaw, length, width, nl, nr)
        scene_table.append(
            {
                "token": stok,
                "log_token": token("log", log_idx),
                "nbr_samples": num,
                "first_sample_token": s_toks[0],
                "last_sample_token": s_toks[-1],
                "name": name,
                "description": "tiny test scene",
            }
        )
        truth[name] = ms
        if ms.has_can_bus:
            _write_can_bus(root / "can_bus", name, ts[0], ts[-1], ego)

    tables = {
        "category": category,
        "attribute": attribute,
        "visibility": visibility,
        "instance": instance,
        "sensor": sensor,
        "calibrated_sensor": calibrated_sensor,
        "ego_pose": ego_pose,
        "log": log,
        "scene": scene_table,
        "sample": sample,
        "sample_data": sample_data,
        "sample_annotation": sample_annotation,
        "map": map_table,
    }
    for name, recs in tables.items():
        _dump(table_dir / f"{name}.json", recs)
    if with_map:
        (root / "maps" / "expansion").mkdir(exist_ok=True)
        _dump(root / "maps" / "expansion" / f"{LOCATION}.json", map_expansion())
    return MiniTruth(root, version, truth)


def _write_can_bus(can_dir: Path, name: str, t0: int, t1: int, ego: np.ndarray) -> None:
    can_dir.mkdir(parents=True, exist_ok=True)
    utimes = np.arange(t0 - 100_000, t1 + 100_000, 20_000)  # 50 Hz, starting a little before the scene
    pose = [
        {
            "utime": int(u),
            "pos": [float(i) * 0.12, 0.0, 0.0],
            "orientation": [1.0, 0.0, 0.0, 0.0],
            "vel": [6.0, 0.0, 0.0],
            "accel": [0.0, 0.0, 9.81],
            "rotation_rate": [0.0, 0.0, 0.0],
        }
        for i, u in enumerate(utimes)
    ]
    steer = [{"utime": int(u), "value": 0.01 * i} for i, u in enumerate(utimes[::2])]
    _dump(can_dir / f"{name}_pose.json", pose)
    _dump(can_dir / f"{name}_steeranglefeedback.json", steer)


# --------------------------------------------------------------------------------------------
# VAD-style info file
# --------------------------------------------------------------------------------------------


def write_vad_infos(truth: MiniTruth, path: str | Path, extra_tokens: tuple[str, ...] = ()) -> Path:
    """A VAD-style info pickle (``{"infos": [...], "metadata": {"version": ...}}``) for the tiny dataroot.

    Each record has the keys VAD's converter writes that matter here (``token``, ``scene_token``,
    ``prev``, ``next``, ``frame_idx``, ``timestamp``, ``lidar2ego_*``, ``ego2global_*``,
    ``map_location``, ``fut_valid_flag``, ``gt_boxes``), built from the raw JSON records, not
    from cordriver. ``extra_tokens`` adds records for samples that no annotation will cover.
    """
    table_dir = truth.dataroot / truth.version
    load = lambda n: json.loads((table_dir / f"{n}.json").read_text())  # noqa: E731
    samples = {r["token"]: r for r in load("sample")}
    ego_pose = {r["token"]: r for r in load("ego_pose")}
    calib = {r["token"]: r for r in load("calibrated_sensor")}
    lidar_sd = {}
    for sd in load("sample_data"):
        if sd["is_key_frame"] and sd["filename"].startswith("samples/LIDAR_TOP"):
            lidar_sd[sd["sample_token"]] = sd
    infos = []
    for ms in truth.scenes.values():
        for k, stok in enumerate(ms.sample_tokens):
            s, sd = samples[stok], lidar_sd[stok]
            ep, cs = ego_pose[sd["ego_pose_token"]], calib[sd["calibrated_sensor_token"]]
            infos.append(
                {
                    "token": stok,
                    "scene_token": s["scene_token"],
                    "prev": s["prev"],
                    "next": s["next"],
                    "frame_idx": k,
                    "timestamp": s["timestamp"],
                    "lidar_path": f"./data/nuscenes/{sd['filename']}",
                    "lidar2ego_translation": cs["translation"],
                    "lidar2ego_rotation": cs["rotation"],
                    "ego2global_translation": ep["translation"],
                    "ego2global_rotation": ep["rotation"],
                    "map_location": truth.location,
                    "fut_valid_flag": k + 6 < len(ms.sample_tokens),
                    "gt_boxes": np.zeros((0, 7)),
                    "sweeps": [],
                    "cams": {},
                }
            )
    for i, t in enumerate(extra_tokens):
        infos.append(dict(infos[0], token=t, frame_idx=1000 + i))
    path = Path(path)
    with open(path, "wb") as fh:
        pickle.dump({"infos": infos, "metadata": {"version": truth.version}}, fh)
    return path


__all__ = [
    "LIDAR_CALIBRATIONS",
    "LOCATION",
    "MAP_ORIGIN",
    "MiniScene",
    "MiniTruth",
    "map_expansion",
    "quaternion",
    "token",
    "write_nuscenes_mini",
    "write_vad_infos",
]
