"""nuScenes dataroot (JSON tables + map expansion) -> :class:`NuScenesScene`, without the devkit.

The tables of a version (``<dataroot>/<version>/*.json``) and the map expansion
(``<dataroot>/maps/expansion/<location>.json``) are read with ``json`` + numpy + shapely, so
this source works with numpy 1.26 and 2.x alike. ``nuscenes-devkit`` (the ``cordriver[nuscenes]``
extra) is only used by the cross-check tests; see ``docs/nuscenes.md`` for why.

What a scene holds:

* keyframes: every ``sample`` of the scene (2 Hz), ``Scene.dt_s = 0.5``, one step per keyframe,
  ``keyframe_tokens`` are the sample tokens;
* ego: the ``ego_pose`` of the sample's LIDAR_TOP key-frame sample_data (the frame VAD uses);
* agents: ``sample_annotation`` records chained by instance (ids are instance tokens),
  velocity as the devkit's ``box_velocity``; lidar / radar point counts in
  :attr:`NuScenesScene.agent_num_lidar_pts` / ``agent_num_radar_pts`` (the lidar counts also in
  ``AgentTracks.num_lidar_points``, so that samples keep them);
* map: curbs (outline of the union of road_segment and lane polygons), road and lane
  dividers, pedestrian crossings, lane and lane-connector centre lines (``arcline_path_3``
  discretised), cut to a patch around the ego path;
* the LIDAR_TOP calibration per keyframe (:attr:`NuScenesScene.lidar_in_ego`) and, when
  present, CAN bus pose and steering messages.

Example:
    >>> from cordriver.sources.nuscenes import iter_scenes
    >>> for scene in iter_scenes("/data/nuscenes", "v1.0-mini", "mini_val"):  # doctest: +SKIP
    ...     print(scene.scene_id, scene.num_keyframes)
"""

from __future__ import annotations

import json
import logging
import os
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path

import numpy as np

from cordriver.errors import DataQualityWarning, InputError, SourceReadError
from cordriver.geometry import compose_poses, invert_pose
from cordriver.scene import AgentCategory, AgentTracks, EgoTrack, Scene
from cordriver.sources._nuscenes_geometry import (
    arcline_poses,
    bev_pose,
    lidar_pose_in_ego,
    quaternion_matrix,
    quaternion_yaw,
)
from cordriver.sources._nuscenes_map import (
    DEFAULT_MAP_CONFIG,
    LOCATIONS,
    MapConfig,
    MapExpansion,
    map_expansion_path,
)
from cordriver.sources._nuscenes_splits import SCENE_SPLITS
from cordriver.vehicle import NUSCENES_EGO

logger = logging.getLogger(__name__)

DOWNLOAD_URL = "https://www.nuscenes.org/download"
KEYFRAME_INTERVAL_S = 0.5  # nuScenes samples (keyframes) are annotated at 2 Hz
VELOCITY_MAX_TIME_DIFF_S = 1.5  # devkit NuScenes.box_velocity default (doubled for centred differences)
LIDAR_CHANNEL = "LIDAR_TOP"

VERSIONS: tuple[str, ...] = ("v1.0-mini", "v1.0-trainval", "v1.0-test")
# Which predefined splits belong to which version (devkit ``create_splits_logs``).
VERSION_SPLITS: dict[str, tuple[str, ...]] = {
    "v1.0-mini": ("mini_train", "mini_val"),
    "v1.0-trainval": ("train", "val", "train_detect", "train_track"),
    "v1.0-test": ("test",),
}
REQUIRED_TABLES: tuple[str, ...] = (
    "category",
    "instance",
    "sensor",
    "calibrated_sensor",
    "ego_pose",
    "log",
    "scene",
    "sample",
    "sample_data",
    "sample_annotation",
)


def category_of(name: str) -> AgentCategory:
    """Unified category of a nuScenes category name (``vehicle.car``, ``human.pedestrian.adult``, ...)."""
    if name in ("vehicle.bicycle", "vehicle.motorcycle"):
        return AgentCategory.CYCLIST
    if name.startswith("vehicle."):
        return AgentCategory.VEHICLE
    if name.startswith("human.pedestrian"):
        return AgentCategory.PEDESTRIAN
    if name.startswith("movable_object.") or name.startswith("static_object."):
        return AgentCategory.STATIC
    return AgentCategory.OTHER


# --------------------------------------------------------------------------------------------
# Data types
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CanBus:
    """CAN bus messages of one scene (nuScenes CAN bus expansion), times relative to the scene start.

    Attributes:
        pose_time_s: ``(M,)`` seconds, ``pose`` messages (50 Hz).
        position: ``(M, 3)`` metres, the CAN bus odometry frame (not the map frame).
        orientation: ``(M, 4)`` quaternions ``[w, x, y, z]``.
        velocity: ``(M, 3)`` m/s in the vehicle frame (``[0]`` longitudinal).
        accel: ``(M, 3)`` m/s^2 in the vehicle frame.
        rotation_rate: ``(M, 3)`` rad/s.
        steer_time_s: ``(S,)`` seconds, ``steeranglefeedback`` messages; empty when absent.
        steer_rad: ``(S,)`` steering wheel angle, radians (positive left).
    """

    pose_time_s: np.ndarray
    position: np.ndarray
    orientation: np.ndarray
    velocity: np.ndarray
    accel: np.ndarray
    rotation_rate: np.ndarray
    steer_time_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    steer_rad: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def num_messages(self) -> int:
        return len(self.pose_time_s)


@dataclass(frozen=True)
class NuScenesScene(Scene):
    """A :class:`~cordriver.scene.Scene` read from a nuScenes dataroot, with what only nuScenes has.

    One step per keyframe (``dt_s = 0.5``), so ``T == K`` and ``keyframes == arange(K)``.

    Attributes:
        scene_token: the ``scene`` record's token (``scene_id`` is its name, ``scene-0061``).
        version: the dataset version, e.g. ``v1.0-trainval``.
        lidar_tokens: ``K`` tokens of the LIDAR_TOP key-frame sample_data.
        lidar_in_ego: ``(K, 3)`` float64 ``[x, y, yaw]`` of the LIDAR_TOP BEV frame in the ego
            frame at each keyframe (from ``calibrated_sensor``; about ``[0.94, 0, -pi/2]``).
        agent_num_lidar_pts: ``(A, T)`` int64 lidar points in each box, ``-1`` where not annotated.
        agent_num_radar_pts: ``(A, T)`` int64 radar points in each box, ``-1`` where not annotated.
        agent_annotation_tokens: ``A`` tuples of ``T`` sample_annotation tokens (``""`` where none).
        can_bus: CAN bus messages, or None when the CAN bus expansion has none for this scene.
    """

    scene_token: str = ""
    version: str = ""
    lidar_tokens: tuple[str, ...] = ()
    lidar_in_ego: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    agent_num_lidar_pts: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.int64))
    agent_num_radar_pts: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.int64))
    agent_annotation_tokens: tuple[tuple[str, ...], ...] = ()
    can_bus: CanBus | None = None

    def validate(self) -> None:
        super().validate()
        k, a, t = self.num_keyframes, self.agents.num_agents, self.num_steps
        if len(self.lidar_tokens) != k or self.lidar_in_ego.shape != (k, 3):
            raise InputError(
                f"NuScenesScene {self.scene_id}: LiDAR tokens / calibration do not match {k} keyframes"
            )
        for name in ("agent_num_lidar_pts", "agent_num_radar_pts"):
            if getattr(self, name).shape != (a, t):
                raise InputError(
                    f"NuScenesScene {self.scene_id}: {name} has shape {getattr(self, name).shape}, expected {(a, t)}"
                )

    def lidar_pose_global(self, keyframe: int) -> np.ndarray:
        """``[x, y, yaw]`` of the LIDAR_TOP BEV frame in the global frame at a keyframe position."""
        step = int(self.keyframes[keyframe])
        return compose_poses(self.ego.poses[step], self.lidar_in_ego[keyframe])


# --------------------------------------------------------------------------------------------
# Tables
# --------------------------------------------------------------------------------------------


def is_dataroot(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a nuScenes dataroot: a folder with a ``v1.0-*/scene.json`` table."""
    return any((v / "scene.json").is_file() for v in Path(path).glob("v1.0-*"))


def check_dataroot(dataroot: str | os.PathLike, version: str) -> Path:
    """The version's table folder, after checking that every table we read is there.

    Raises:
        SourceReadError: missing dataroot, version folder or table (the message says which and
            where to download it).
    """
    root = Path(dataroot)
    if not root.is_dir():
        raise SourceReadError(root, f"nuScenes dataroot not found (download nuScenes from {DOWNLOAD_URL})")
    table_dir = root / version
    if not table_dir.is_dir():
        found = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("v1.0"))
        hint = f"; versions here: {', '.join(found)}" if found else ""
        raise SourceReadError(
            table_dir,
            f"nuScenes version {version!r} not found{hint} (download the '{version}' metadata from {DOWNLOAD_URL})",
        )
    missing = [f"{t}.json" for t in REQUIRED_TABLES if not (table_dir / f"{t}.json").is_file()]
    if missing:
        raise SourceReadError(
            table_dir,
            f"missing table(s) {', '.join(missing)}; the {version} metadata is incomplete (re-download it from {DOWNLOAD_URL})",
        )
    return table_dir


def _load_table(table_dir: Path, name: str) -> list[dict]:
    path = table_dir / f"{name}.json"
    try:
        with open(path) as fh:
            data = json.load(fh)
    except (OSError, json.JSONDecodeError) as exc:
        raise SourceReadError(path, f"not a readable nuScenes table ({exc})") from None
    if not isinstance(data, list):
        raise SourceReadError(path, f"expected a list of records, got {type(data).__name__}")
    return data


class NuScenesTables:
    """The tables of one version, indexed by token (read once, reused for every scene)."""

    def __init__(self, dataroot: str | os.PathLike, version: str) -> None:
        self.dataroot = Path(dataroot)
        self.version = version
        self.table_dir = check_dataroot(dataroot, version)
        raw = {name: _load_table(self.table_dir, name) for name in REQUIRED_TABLES}
        try:
            self._index(raw)
        except KeyError as exc:
            raise SourceReadError(
                self.table_dir, f"inconsistent nuScenes tables: missing field or token {exc}"
            ) from None

    def _index(self, raw: dict[str, list[dict]]) -> None:
        # sample_data and ego_pose are the big tables (2.6 M records each in v1.0-trainval): keep
        # only the LIDAR_TOP key frames and their ego poses.
        by_token = {
            name: {r["token"]: r for r in recs}
            for name, recs in raw.items()
            if name not in ("sample_data", "ego_pose")
        }
        self.scene = by_token["scene"]
        self.scene_by_name = {r["name"]: r for r in raw["scene"]}
        self.scene_names: tuple[str, ...] = tuple(r["name"] for r in raw["scene"])
        self.sample = by_token["sample"]
        self.calibrated_sensor = by_token["calibrated_sensor"]
        self.log = by_token["log"]
        self.sample_annotation = by_token["sample_annotation"]
        channel_of_sensor = {t: r["channel"] for t, r in by_token["sensor"].items()}
        lidar_calibs = {
            t
            for t, r in self.calibrated_sensor.items()
            if channel_of_sensor.get(r["sensor_token"]) == LIDAR_CHANNEL
        }
        # sample token -> the LIDAR_TOP key-frame sample_data (the devkit's sample['data']['LIDAR_TOP']).
        self.lidar_keyframe: dict[str, dict] = {}
        for sd in raw["sample_data"]:
            if sd.get("is_key_frame") and sd["calibrated_sensor_token"] in lidar_calibs:
                self.lidar_keyframe[sd["sample_token"]] = sd
        needed = {sd["ego_pose_token"] for sd in self.lidar_keyframe.values()}
        self.ego_pose = {r["token"]: r for r in raw["ego_pose"] if r["token"] in needed}
        raw["sample_data"].clear()
        raw["ego_pose"].clear()
        category = {t: r["name"] for t, r in by_token["category"].items()}
        self.instance_category = {t: category[r["category_token"]] for t, r in by_token["instance"].items()}
        self.annotations_of_sample: dict[str, list[dict]] = {}
        for ann in raw["sample_annotation"]:
            self.annotations_of_sample.setdefault(ann["sample_token"], []).append(ann)

    def split_scene_names(self, split: str | None) -> tuple[str, ...]:
        """Scene names of ``split`` that exist in this version, in the version's order.

        ``None`` (or ``"all"``) means every scene of the version. Predefined splits must belong
        to the version (``mini_train`` / ``mini_val`` for v1.0-mini, ``train`` / ``val`` /
        ``train_detect`` / ``train_track`` for v1.0-trainval, ``test`` for v1.0-test); other
        names are looked up in ``<dataroot>/<version>/splits.json`` like the devkit does.

        Raises:
            InputError: unknown split, or a split of another version.
        """
        if split in (None, "", "all"):
            return self.scene_names
        if split in SCENE_SPLITS:
            allowed = VERSION_SPLITS.get(self.version)
            if allowed is not None and split not in allowed:
                raise InputError(
                    f"split {split!r} is not part of {self.version}; use one of {', '.join(allowed)}"
                )
            wanted = set(SCENE_SPLITS[split])
        else:
            custom = self.table_dir / "splits.json"
            names = None
            if custom.is_file():
                try:
                    names = json.loads(custom.read_text()).get(split)
                except (OSError, json.JSONDecodeError, AttributeError) as exc:
                    raise SourceReadError(custom, f"not a readable splits file ({exc})") from None
            if not isinstance(names, list):
                known = ", ".join(VERSION_SPLITS.get(self.version, tuple(SCENE_SPLITS)))
                raise InputError(
                    f"unknown split {split!r} for {self.version}; known: {known} (or a key of {custom})"
                )
            wanted = {str(n) for n in names}
        found = tuple(n for n in self.scene_names if n in wanted)
        if len(found) < len(wanted):
            logger.info(
                "split %s: %d of %d scenes present in %s", split, len(found), len(wanted), self.table_dir
            )
        return found


# --------------------------------------------------------------------------------------------
# CAN bus
# --------------------------------------------------------------------------------------------


def find_can_bus_dir(dataroot: Path, can_bus: str | os.PathLike | bool | None) -> Path | None:
    """``<can_bus>/can_bus`` or ``<can_bus>`` if given; else ``<dataroot>/can_bus`` or ``<dataroot>/../can_bus``."""
    if can_bus is False:
        return None
    if can_bus not in (None, True):
        base = Path(can_bus)
        for cand in (base / "can_bus", base):
            if cand.is_dir():
                return cand
        raise SourceReadError(
            base, f"CAN bus folder not found (download 'CAN bus expansion' from {DOWNLOAD_URL})"
        )
    for cand in (dataroot / "can_bus", dataroot.parent / "can_bus"):
        if cand.is_dir():
            return cand
    return None


def read_can_bus(can_dir: Path, scene_name: str, start_utime: int) -> CanBus | None:
    """The ``pose`` (and ``steeranglefeedback``) messages of a scene, or None if there are none."""
    pose_path = can_dir / f"{scene_name}_pose.json"
    if not pose_path.is_file():
        return None
    try:
        msgs = json.loads(pose_path.read_text())
        t = (np.array([m["utime"] for m in msgs], np.float64) - start_utime) * 1e-6
        cb = CanBus(
            pose_time_s=t,
            position=np.array([m["pos"] for m in msgs], np.float64).reshape(-1, 3),
            orientation=np.array([m["orientation"] for m in msgs], np.float64).reshape(-1, 4),
            velocity=np.array([m["vel"] for m in msgs], np.float64).reshape(-1, 3),
            accel=np.array([m["accel"] for m in msgs], np.float64).reshape(-1, 3),
            rotation_rate=np.array([m["rotation_rate"] for m in msgs], np.float64).reshape(-1, 3),
        )
        steer_path = can_dir / f"{scene_name}_steeranglefeedback.json"
        if steer_path.is_file():
            steer = json.loads(steer_path.read_text())
            cb = CanBus(
                **{
                    k: getattr(cb, k)
                    for k in ("pose_time_s", "position", "orientation", "velocity", "accel", "rotation_rate")
                },
                steer_time_s=(np.array([m["utime"] for m in steer], np.float64) - start_utime) * 1e-6,
                steer_rad=np.array([m["value"] for m in steer], np.float64),
            )
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise SourceReadError(
            pose_path, f"not a readable CAN bus file ({type(exc).__name__}: {exc})"
        ) from None
    return cb


# --------------------------------------------------------------------------------------------
# Scenes
# --------------------------------------------------------------------------------------------


class NuScenesReader:
    """Reads scenes of one dataroot and version; tables and map expansions are loaded once.

    Args:
        dataroot: the folder holding ``<version>/`` and ``maps/``.
        version: ``v1.0-mini``, ``v1.0-trainval`` or ``v1.0-test`` (others are accepted if present).
        map_config: how map layers are cut.
        can_bus: ``None`` / True: use ``<dataroot>/can_bus`` or ``<dataroot>/../can_bus`` when it
            exists; a path: that folder (must exist); False: never read the CAN bus.

    Raises:
        SourceReadError: missing dataroot, version or table.
    """

    def __init__(
        self,
        dataroot: str | os.PathLike,
        version: str = "v1.0-trainval",
        map_config: MapConfig = DEFAULT_MAP_CONFIG,
        can_bus: str | os.PathLike | bool | None = None,
    ) -> None:
        self.tables = NuScenesTables(dataroot, version)
        self.dataroot = Path(dataroot)
        self.version = version
        self.map_config = map_config
        self.can_dir = find_can_bus_dir(self.dataroot, can_bus)
        self._maps: dict[str, MapExpansion] = {}

    def scene_names(self, split: str | None = None) -> tuple[str, ...]:
        return self.tables.split_scene_names(split)

    def map_expansion(self, location: str) -> MapExpansion:
        if location not in self._maps:
            self._maps[location] = MapExpansion.load(self.dataroot, location, self.map_config)
        return self._maps[location]

    def check_maps(self, scene_names: Sequence[str]) -> None:
        """Raise :class:`SourceReadError` now if a map expansion the scenes need is missing."""
        for loc in sorted({self._location(self.tables.scene_by_name[n]) for n in scene_names}):
            path = map_expansion_path(self.dataroot, loc)
            if not path.is_file():
                self.map_expansion(loc)  # raises with the download hint

    def _location(self, scene_rec: dict) -> str:
        return str(self.tables.log[scene_rec["log_token"]]["location"])

    def iter_scenes(self, split: str | None = None) -> Iterator[NuScenesScene]:
        names = self.scene_names(split)
        self.check_maps(names)
        for name in names:
            yield self.read_scene(name)

    def read_scene(self, name: str) -> NuScenesScene:
        """Build the scene called ``name`` (``scene-0061``) or with that scene token.

        Raises:
            InputError: no such scene in this version.
            SourceReadError: broken links between the tables, or a missing map expansion.
        """
        tb = self.tables
        rec = tb.scene_by_name.get(name) or tb.scene.get(name)
        if rec is None:
            raise InputError(f"no scene {name!r} in {tb.table_dir}")
        try:
            return self._read(rec)
        except KeyError as exc:
            raise SourceReadError(
                tb.table_dir, f"scene {rec.get('name')}: broken table link, token {exc} not found"
            ) from None

    def _read(self, rec: dict) -> NuScenesScene:
        tb = self.tables
        notes: list[str] = []
        samples = []
        token = rec["first_sample_token"]
        while token:
            samples.append(tb.sample[token])
            token = samples[-1]["next"]
        num = len(samples)
        if num == 0:
            raise SourceReadError(tb.table_dir, f"scene {rec['name']} has no samples")
        sample_tokens = tuple(s["token"] for s in samples)
        lidar_sd = []
        for s in samples:
            sd = tb.lidar_keyframe.get(s["token"])
            if sd is None:
                raise SourceReadError(
                    tb.table_dir, f"scene {rec['name']}: sample {s['token']} has no {LIDAR_CHANNEL} key frame"
                )
            lidar_sd.append(sd)
        utime = np.array([s["timestamp"] for s in samples], np.int64)
        timestamps = (utime - utime[0]) * 1e-6

        ego_poses = np.stack(
            [
                bev_pose(
                    tb.ego_pose[sd["ego_pose_token"]]["translation"],
                    tb.ego_pose[sd["ego_pose_token"]]["rotation"],
                )
                for sd in lidar_sd
            ]
        )
        lidar_in_ego = np.stack(
            [
                lidar_pose_in_ego(
                    tb.calibrated_sensor[sd["calibrated_sensor_token"]]["translation"],
                    tb.calibrated_sensor[sd["calibrated_sensor_token"]]["rotation"],
                )
                for sd in lidar_sd
            ]
        )
        ego_vel = _centred_velocity(ego_poses[:, :2], timestamps)
        ego = EgoTrack(poses=ego_poses, velocity=ego_vel, valid=np.ones(num, bool))

        agents, lidar_pts, radar_pts, ann_tokens, no_velocity = self._agents(samples, sample_tokens)
        if no_velocity:
            notes.append(
                f"agents: velocity not estimable for {no_velocity} annotations (single or sparse); set to 0"
            )

        location = self._location(rec)
        if location not in LOCATIONS:
            notes.append(f"unknown map location {location!r}")
        expansion = self.map_expansion(location)
        m = self.map_config.patch_margin_m
        bounds = (
            ego_poses[:, 0].min() - m,
            ego_poses[:, 1].min() - m,
            ego_poses[:, 0].max() + m,
            ego_poses[:, 1].max() + m,
        )
        map_layers = expansion.layers_in_patch(bounds, self.map_config)
        if map_layers.road_boundary.num_lines == 0:
            notes.append("map has no road boundaries (curbs) near the ego path")
        if expansion.num_lanes_without_arcline:
            notes.append(
                f"map {location}: {expansion.num_lanes_without_arcline} lanes without arcline path have no centre line"
            )

        can = read_can_bus(self.can_dir, rec["name"], int(utime[0])) if self.can_dir is not None else None

        for note in notes:
            warnings.warn(f"{rec['name']}: {note}", DataQualityWarning, stacklevel=3)
        scene = NuScenesScene(
            scene_id=rec["name"],
            source="nuscenes",
            dt_s=KEYFRAME_INTERVAL_S,
            timestamps_s=timestamps,
            ego=ego,
            agents=agents,
            map=map_layers,
            keyframes=np.arange(num, dtype=np.int64),
            keyframe_tokens=sample_tokens,
            vehicle=NUSCENES_EGO,
            city=location,
            warnings=tuple(notes),
            path=str(tb.table_dir),
            scene_token=rec["token"],
            version=self.version,
            lidar_tokens=tuple(sd["token"] for sd in lidar_sd),
            lidar_in_ego=lidar_in_ego,
            agent_num_lidar_pts=lidar_pts,
            agent_num_radar_pts=radar_pts,
            agent_annotation_tokens=ann_tokens,
            can_bus=can,
        )
        scene.validate()
        return scene

    def _agents(self, samples: list[dict], sample_tokens: tuple[str, ...]):
        tb = self.tables
        num = len(samples)

        rows: dict[str, int] = {}
        anns_by_row: list[list[dict | None]] = []
        for k, s in enumerate(samples):
            for ann in tb.annotations_of_sample.get(s["token"], []):
                inst = ann["instance_token"]
                if inst not in rows:
                    rows[inst] = len(rows)
                    anns_by_row.append([None] * num)
                anns_by_row[rows[inst]][k] = ann
        num_agents = len(rows)
        if num_agents == 0:
            empty = np.zeros((0, num), np.int64)
            tracks = replace(AgentTracks.empty(num), num_lidar_points=empty.copy())
            return tracks, empty, empty.copy(), (), 0
        boxes = np.zeros((num_agents, num, 5))
        vel = np.zeros((num_agents, num, 2))
        valid = np.zeros((num_agents, num), bool)
        lidar_pts = np.full((num_agents, num), -1, np.int64)
        radar_pts = np.full((num_agents, num), -1, np.int64)
        ann_tokens = []
        no_velocity = 0
        sample_time = {s["token"]: s["timestamp"] * 1e-6 for s in samples}
        for a in range(num_agents):
            toks = []
            for k in range(num):
                ann = anns_by_row[a][k]
                if ann is None:
                    toks.append("")
                    continue
                toks.append(ann["token"])
                w, length = float(ann["size"][0]), float(ann["size"][1])  # nuScenes size is [w, l, h]
                boxes[a, k] = [
                    ann["translation"][0],
                    ann["translation"][1],
                    quaternion_yaw(ann["rotation"]),
                    length,
                    w,
                ]
                valid[a, k] = True
                lidar_pts[a, k] = int(ann.get("num_lidar_pts", -1))
                radar_pts[a, k] = int(ann.get("num_radar_pts", -1))
                v = self._box_velocity(ann, sample_time)
                if v is None:
                    no_velocity += 1
                else:
                    vel[a, k] = v
            ann_tokens.append(tuple(toks))
        ids = tuple(rows)
        src_cat = tuple(tb.instance_category[i] for i in ids)
        cats = np.array([category_of(c) for c in src_cat], np.int64)
        tracks = AgentTracks(ids, cats, src_cat, boxes, vel, valid, num_lidar_points=lidar_pts)
        return tracks, lidar_pts, radar_pts, tuple(ann_tokens), no_velocity

    def _box_velocity(self, ann: dict, sample_time: dict[str, float]) -> np.ndarray | None:
        """The devkit's ``box_velocity`` (x, y): centred difference over prev / next annotation."""
        tb = self.tables
        prev_t, next_t = ann.get("prev", ""), ann.get("next", "")
        if not prev_t and not next_t:
            return None
        first = tb.sample_annotation[prev_t] if prev_t else ann
        last = tb.sample_annotation[next_t] if next_t else ann

        def time_of(a: dict) -> float:
            st = a["sample_token"]
            return sample_time[st] if st in sample_time else tb.sample[st]["timestamp"] * 1e-6

        dt = time_of(last) - time_of(first)
        max_dt = VELOCITY_MAX_TIME_DIFF_S * (2 if prev_t and next_t else 1)
        if not (0 < dt <= max_dt):
            return None
        return (
            np.asarray(last["translation"][:2], np.float64) - np.asarray(first["translation"][:2], np.float64)
        ) / dt


def _centred_velocity(xy: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``(K, 2)`` velocity: centred differences inside, one-sided at the ends (like ``box_velocity``)."""
    if len(t) < 2:
        return np.zeros((len(t), 2))
    lo = np.maximum(np.arange(len(t)) - 1, 0)
    hi = np.minimum(np.arange(len(t)) + 1, len(t) - 1)
    return (xy[hi] - xy[lo]) / (t[hi] - t[lo])[:, None]


def iter_scenes(
    dataroot: str | os.PathLike,
    version: str = "v1.0-trainval",
    split: str | None = None,
    *,
    map_config: MapConfig = DEFAULT_MAP_CONFIG,
    can_bus: str | os.PathLike | bool | None = None,
) -> Iterator[NuScenesScene]:
    """Yield the scenes of a split of a nuScenes version, one at a time.

    Args:
        dataroot: folder with ``<version>/*.json`` and ``maps/expansion/*.json``.
        version: ``v1.0-mini``, ``v1.0-trainval`` or ``v1.0-test``.
        split: a devkit split of that version (``mini_train``, ``mini_val``, ``train``, ``val``,
            ``test``, ...), a key of ``<dataroot>/<version>/splits.json``, or None for all scenes.
        map_config: map patch and centre line settings.
        can_bus: see :class:`NuScenesReader`.

    Raises:
        SourceReadError: missing dataroot, version, table or map expansion (before any scene).
        InputError: unknown split or a split of another version.

    Example:
        >>> scenes = list(iter_scenes("/data/nuscenes", "v1.0-mini", "mini_train"))  # doctest: +SKIP
    """
    yield from NuScenesReader(dataroot, version, map_config, can_bus).iter_scenes(split)


@lru_cache(maxsize=2)
def _cached_reader(dataroot: str, version: str, can_bus: str | bool | None) -> NuScenesReader:
    """One reader per dataroot, version and CAN bus rule in each process (the tables are read once)."""
    return NuScenesReader(dataroot, version, can_bus=can_bus)


@dataclass(frozen=True)
class NuScenesRef:
    """One scene of a nuScenes dataroot as a scene ref (:class:`cordriver.sources.SceneRef`):
    small and picklable, it loads its scene wherever it is sent (a worker reads the tables once,
    :func:`_cached_reader`). ``key`` is ``nuscenes:<dataroot>:<version>:<scene name>``."""

    dataroot: str
    version: str
    name: str
    can_bus: str | bool | None = None

    @property
    def key(self) -> str:
        return f"nuscenes:{Path(self.dataroot).resolve()}:{self.version}:{self.name}"

    def __str__(self) -> str:
        return self.key

    def load(self) -> NuScenesScene:
        return _cached_reader(self.dataroot, self.version, self.can_bus).read_scene(self.name)


def dataroot_refs(
    dataroot: str | os.PathLike,
    version: str = "v1.0-trainval",
    split: str | None = None,
    can_bus: str | bool | None = None,
) -> list[NuScenesRef]:
    """A :class:`NuScenesRef` per scene of a split (None: all scenes), after checking the tables
    and the map expansions the scenes need.

    Raises:
        SourceReadError: missing dataroot, version, table or map expansion.
        InputError: unknown split, or a split without scenes.
    """
    root = os.fspath(dataroot)
    reader = _cached_reader(root, version, can_bus)
    names = reader.scene_names(split)
    if not names:
        raise InputError(f"no scenes of split {split!r} in {reader.tables.table_dir}")
    reader.check_maps(names)
    return [NuScenesRef(root, version, n, can_bus) for n in names]


def load_scenes(
    dataroot: str | os.PathLike, version: str = "v1.0-trainval", split: str | None = None, **kwargs
) -> list[NuScenesScene]:
    """All scenes of :func:`iter_scenes` in a list."""
    return list(iter_scenes(dataroot, version, split, **kwargs))


def lidar_from_ego_pose(lidar_in_ego: np.ndarray) -> np.ndarray:
    """The inverse of ``lidar_in_ego``: the ego BEV frame expressed in the LiDAR BEV frame, ``(..., 3)``."""
    return invert_pose(lidar_in_ego)


__all__ = [
    "CanBus",
    "LIDAR_CHANNEL",
    "MapConfig",
    "NuScenesReader",
    "NuScenesRef",
    "NuScenesScene",
    "NuScenesTables",
    "REQUIRED_TABLES",
    "SCENE_SPLITS",
    "VERSIONS",
    "VERSION_SPLITS",
    "arcline_poses",
    "bev_pose",
    "category_of",
    "check_dataroot",
    "dataroot_refs",
    "is_dataroot",
    "iter_scenes",
    "lidar_from_ego_pose",
    "lidar_pose_in_ego",
    "load_scenes",
    "quaternion_matrix",
    "quaternion_yaw",
]
