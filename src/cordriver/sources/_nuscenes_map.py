"""The nuScenes map expansion (``maps/expansion/<location>.json``, version >= 1.3) read with shapely.

Only the layers a corridor needs are built: road segments and lanes (for the curbs), road and
lane dividers, pedestrian crossings, and lane / lane-connector centre lines from
``arcline_path_3``. Geometry stays in the map's global frame (metres).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import LineString, MultiLineString, Polygon, box

from cordriver.errors import SourceReadError
from cordriver.scene import MapLayers, Polylines
from cordriver.sources._nuscenes_geometry import discretize_arclines

logger = logging.getLogger(__name__)

MAP_EXPANSION_URL = "https://www.nuscenes.org/download"
MIN_MAP_VERSION = "1.3"  # the devkit refuses older expansions (no arcline paths)
LOCATIONS = ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown", "boston-seaport")


@dataclass(frozen=True)
class MapConfig:
    """How map layers are cut from the expansion for one scene."""

    patch_margin_m: float = (
        80.0  # patch = bounding box of the ego path grown by this (> the 50 m sample crop)
    )
    centerline_step_m: float = 1.0  # arcline discretisation step for lane centre lines, metres
    min_ring_length_m: float = 0.5  # curb pieces shorter than this are dropped (slivers of the union)

    def __post_init__(self) -> None:
        if not (self.patch_margin_m >= 0 and self.centerline_step_m > 0 and self.min_ring_length_m >= 0):
            raise ValueError(f"MapConfig: margin >= 0, step > 0, min length >= 0 required, got {self}")


DEFAULT_MAP_CONFIG = MapConfig()


def map_expansion_path(dataroot: Path, location: str) -> Path:
    return Path(dataroot) / "maps" / "expansion" / f"{location}.json"


@dataclass
class MapExpansion:
    """One location's map expansion, with the geometry of its records built once.

    Attributes:
        location: e.g. ``singapore-onenorth``.
        version: the expansion's ``version`` string.
        drivable: road_segment and lane polygons, global frame.
        dividers: (token, line) of road_divider and lane_divider records.
        crosswalks: (token, polygon) of ped_crossing records.
        centerlines: (token, ``(M, 2)`` points) of lanes and lane connectors.
        num_lanes_without_arcline: lanes / connectors that have no ``arcline_path_3`` entry.
    """

    location: str
    version: str
    drivable: list[Polygon]
    dividers: list[tuple[str, LineString]]
    crosswalks: list[tuple[str, Polygon]]
    centerlines: list[tuple[str, np.ndarray]]
    num_lanes_without_arcline: int = 0
    _trees: dict = field(default_factory=dict, repr=False)

    @staticmethod
    def load(dataroot: Path, location: str, config: MapConfig = DEFAULT_MAP_CONFIG) -> MapExpansion:
        """Read ``<dataroot>/maps/expansion/<location>.json``.

        Raises:
            SourceReadError: the file is missing (with where to get it), not JSON, too old,
                or lacks a layer.
        """
        path = map_expansion_path(dataroot, location)
        if not path.is_file():
            raise SourceReadError(
                path,
                f"map expansion for {location!r} not found; download 'Map expansion pack (v1.3)' from "
                f"{MAP_EXPANSION_URL} and unzip it into {Path(dataroot) / 'maps'} (it creates maps/expansion/)",
            )
        try:
            with open(path) as fh:
                data = json.load(fh)
        except (OSError, json.JSONDecodeError) as exc:
            raise SourceReadError(path, f"not a readable map expansion JSON ({exc})") from None
        version = str(data.get("version", "1.0"))
        if _version_tuple(version) < _version_tuple(MIN_MAP_VERSION):
            raise SourceReadError(
                path,
                f"map expansion version {version} is older than {MIN_MAP_VERSION}; download the current one from {MAP_EXPANSION_URL}",
            )
        for key in (
            "node",
            "line",
            "polygon",
            "road_segment",
            "lane",
            "road_divider",
            "lane_divider",
            "ped_crossing",
        ):
            if not isinstance(data.get(key), list):
                raise SourceReadError(path, f"map expansion has no {key!r} table")
        try:
            return _build(data, location, version, config)
        except (KeyError, TypeError, ValueError) as exc:
            raise SourceReadError(path, f"malformed map expansion ({type(exc).__name__}: {exc})") from None

    def _tree(self, name: str) -> shapely.STRtree:
        if name not in self._trees:
            geoms = {
                "drivable": self.drivable,
                "dividers": [g for _, g in self.dividers],
                "crosswalks": [g for _, g in self.crosswalks],
                "centerlines": [LineString(p) for _, p in self.centerlines],
            }[name]
            self._trees[name] = shapely.STRtree(geoms)
        return self._trees[name]

    def layers_in_patch(
        self, bounds: tuple[float, float, float, float], config: MapConfig = DEFAULT_MAP_CONFIG
    ) -> MapLayers:
        """Map layers of the records that intersect the axis-aligned patch ``(x_min, y_min, x_max, y_max)``.

        Curbs are the outline of the union of the whole road-segment and lane polygons that
        touch the patch, clipped to the patch as lines (so the patch edge never becomes a curb).
        Dividers, crosswalks and centre lines are kept whole.
        """
        patch = box(*bounds)
        curbs = self._curbs(patch, config)
        div_idx = self._query("dividers", patch)
        xw_idx = self._query("crosswalks", patch)
        cl_idx = self._query("centerlines", patch)
        return MapLayers(
            road_boundary=curbs,
            lane_divider=Polylines.from_list(
                [np.asarray(self.dividers[i][1].coords)[:, :2] for i in div_idx],
                [self.dividers[i][0] for i in div_idx],
            ),
            lane_centerline=Polylines.from_list(
                [self.centerlines[i][1] for i in cl_idx], [self.centerlines[i][0] for i in cl_idx]
            ),
            crosswalk=Polylines.from_list(
                [_ring(self.crosswalks[i][1].exterior) for i in xw_idx],
                [self.crosswalks[i][0] for i in xw_idx],
                [True] * len(xw_idx),
            ),
        )

    def _query(self, name: str, patch: Polygon) -> list[int]:
        items = {"dividers": self.dividers, "crosswalks": self.crosswalks, "centerlines": self.centerlines}[
            name
        ]
        if not items:
            return []
        return sorted(int(i) for i in self._tree(name).query(patch, predicate="intersects"))

    def _curbs(self, patch: Polygon, config: MapConfig) -> Polylines:
        if not self.drivable:
            return Polylines.empty()
        idx = self._tree("drivable").query(patch, predicate="intersects")
        if len(idx) == 0:
            return Polylines.empty()
        union = shapely.union_all([self.drivable[i] for i in idx])
        lines, closed = [], []
        for ring in _rings(union):
            if patch.contains(ring):
                pts = _ring(ring)
                if _length(pts) >= config.min_ring_length_m:
                    lines.append(pts)
                    closed.append(True)
                continue
            for piece in _line_parts(ring.intersection(patch)):
                pts = np.asarray(piece.coords)[:, :2]
                if len(pts) >= 2 and _length(pts) >= config.min_ring_length_m:
                    lines.append(pts)
                    closed.append(False)
        ids = [f"curb_{k}" for k in range(len(lines))]
        return Polylines.from_list(lines, ids, closed)


def _version_tuple(v: str) -> tuple[int, ...]:
    try:
        return tuple(int(p) for p in v.split("."))
    except ValueError:
        return (0,)


def _length(pts: np.ndarray) -> float:
    return float(np.hypot(*np.diff(pts, axis=0).T).sum()) if len(pts) > 1 else 0.0


def _ring(ring) -> np.ndarray:
    """Vertices of a closed ring without the repeated last vertex (Polylines marks it closed)."""
    pts = np.asarray(ring.coords)[:, :2]
    return pts[:-1] if len(pts) > 1 and np.allclose(pts[0], pts[-1]) else pts


def _rings(geom):
    polys = (
        [geom]
        if isinstance(geom, Polygon)
        else [g for g in getattr(geom, "geoms", []) if isinstance(g, Polygon)]
    )
    for p in polys:
        if p.is_empty:
            continue
        yield p.exterior
        yield from p.interiors


def _line_parts(geom):
    if geom.is_empty:
        return
    if isinstance(geom, LineString):
        yield geom
    elif isinstance(geom, MultiLineString) or hasattr(geom, "geoms"):
        for g in geom.geoms:
            yield from _line_parts(g)
    # Points (the ring only touches the patch) carry no curb.


def _build(data: dict, location: str, version: str, config: MapConfig) -> MapExpansion:
    nodes = {n["token"]: (float(n["x"]), float(n["y"])) for n in data["node"]}
    lines = {rec["token"]: rec["node_tokens"] for rec in data["line"]}
    polygons = {rec["token"]: rec for rec in data["polygon"]}

    def polygon(token: str):
        rec = polygons[token]
        ext = [nodes[t] for t in rec["exterior_node_tokens"]]
        holes = [[nodes[t] for t in h["node_tokens"]] for h in rec.get("holes", []) if h.get("node_tokens")]
        if len(ext) < 3:
            return None
        poly = Polygon(ext, holes)
        if not poly.is_valid:  # self-touching outlines exist in the real maps; keep their area
            fixed = shapely.make_valid(poly)
            poly = shapely.union_all([g for g in getattr(fixed, "geoms", [fixed]) if isinstance(g, Polygon)])
        return None if poly.is_empty else poly

    drivable: list[Polygon] = []
    for layer in ("road_segment", "lane"):
        for rec in data[layer]:
            poly = polygon(rec["polygon_token"])
            if poly is not None:
                drivable.extend(getattr(poly, "geoms", [poly]))

    dividers: list[tuple[str, LineString]] = []
    for layer in ("road_divider", "lane_divider"):
        for rec in data[layer]:
            pts = [nodes[t] for t in lines[rec["line_token"]]]
            if len(pts) >= 2:
                dividers.append((rec["token"], LineString(pts)))

    crosswalks: list[tuple[str, Polygon]] = []
    for rec in data["ped_crossing"]:
        poly = polygon(rec["polygon_token"])
        if isinstance(poly, Polygon):
            crosswalks.append((rec["token"], poly))

    arclines = data.get("arcline_path_3") or {}
    centerlines: list[tuple[str, np.ndarray]] = []
    missing = 0
    for layer in ("lane", "lane_connector"):
        for rec in data.get(layer, []):
            paths = arclines.get(rec["token"])
            if not paths:
                missing += 1
                continue
            pts = discretize_arclines(paths, config.centerline_step_m)
            if len(pts) >= 2:
                centerlines.append((rec["token"], pts))
    return MapExpansion(location, version, drivable, dividers, crosswalks, centerlines, missing)
