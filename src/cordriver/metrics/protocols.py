"""Open-loop metric protocols as frozen config values.

A :class:`Protocol` fixes every choice that changes an L2 / ACR / CCR number: the working
frame, the footprint, the heading rule, which obstacles count, how they are rasterised, and
how per-step flags become a per-sample value per horizon. Each quirk of the official code is
one named field with its source, so a preset can be changed one quirk at a time
(``dataclasses.replace(CORDRIVER, obstacle_categories=None)``).

Presets (``../shared/metrics-protocol.md`` specifies B and C, ``metrics-protocol-vad-uniad.md``
VAD [V] and UniAD [U]):

* :data:`BEVPLANNER` -- variant B, BEV-Planner's ``metric_stp3.py`` and data pipeline.
* :data:`CORDRIVER` -- variant C, the metric CorDriver's code actually ran (``metric_bp.py``).
* :data:`CORDRIVER_LIDARSEG` -- variant C with category ids read as lidarseg indices (Q1's
  intended reading).
* :data:`VAD` -- VAD's official metric (``metric_stp3.py``, the C data pipeline): 0.5 m grid,
  no footprint rotation, L2 and collision averaged over the steps up to the horizon;
  :data:`VAD_LIDARSEG` with the lidarseg reading of the id table.
* :data:`UNIAD` -- UniAD's official metric (v1.0, the paper's code): vehicles of every future
  keyframe, values at the horizon step, all samples in the denominator; :data:`UNIAD_V2` with
  the v2.0 data path (box length and width swapped).
* :data:`EXACT` -- ours: continuous geometry, the true footprint at the logged or predicted
  heading, all agent categories, curb polylines as given.

Numbers from different protocols are not comparable (see ``docs/metrics.md``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

from cordriver.scene import KEYFRAME_INTERVAL_S, AgentCategory
from cordriver.vehicle import NUSCENES_EGO

# nuScenes v1.0 category.json order: CorDriver's converter stores an agent's category as its
# position in this list (``cat2idx``), which is what variant C's id table is applied to (Q1).
NUSCENES_CATEGORIES: tuple[str, ...] = (
    "human.pedestrian.adult",
    "human.pedestrian.child",
    "human.pedestrian.wheelchair",
    "human.pedestrian.stroller",
    "human.pedestrian.personal_mobility",
    "human.pedestrian.police_officer",
    "human.pedestrian.construction_worker",
    "animal",
    "vehicle.car",
    "vehicle.motorcycle",
    "vehicle.bicycle",
    "vehicle.bus.bendy",
    "vehicle.bus.rigid",
    "vehicle.truck",
    "vehicle.construction",
    "vehicle.emergency.ambulance",
    "vehicle.emergency.police",
    "vehicle.trailer",
    "movable_object.barrier",
    "movable_object.trafficcone",
    "movable_object.pushable_pullable",
    "movable_object.debris",
    "static_object.bicycle_rack",
)

# nuScenes-lidarseg class indices (1..23 are the annotation categories above, 0 is noise).
NUSCENES_LIDARSEG_INDEX: dict[str, int] = {
    "animal": 1,
    "human.pedestrian.adult": 2,
    "human.pedestrian.child": 3,
    "human.pedestrian.construction_worker": 4,
    "human.pedestrian.personal_mobility": 5,
    "human.pedestrian.police_officer": 6,
    "human.pedestrian.stroller": 7,
    "human.pedestrian.wheelchair": 8,
    "movable_object.barrier": 9,
    "movable_object.debris": 10,
    "movable_object.pushable_pullable": 11,
    "movable_object.trafficcone": 12,
    "static_object.bicycle_rack": 13,
    "vehicle.bicycle": 14,
    "vehicle.bus.bendy": 15,
    "vehicle.bus.rigid": 16,
    "vehicle.car": 17,
    "vehicle.construction": 18,
    "vehicle.emergency.ambulance": 19,
    "vehicle.emergency.police": 20,
    "vehicle.motorcycle": 21,
    "vehicle.trailer": 22,
    "vehicle.truck": 23,
}

# mmdet3d ``NuScenesDataset.NameMapping``: only these categories become one of the 10
# detection classes; every other category is dropped by both data pipelines.
NUSCENES_DETECTION_CLASS: dict[str, str] = {
    "movable_object.barrier": "barrier",
    "vehicle.bicycle": "bicycle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.car": "car",
    "vehicle.construction": "construction_vehicle",
    "vehicle.motorcycle": "motorcycle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone",
    "vehicle.trailer": "trailer",
    "vehicle.truck": "truck",
}

# A source without nuScenes names (synthetic, other datasets) is read as the most common
# nuScenes category of its unified class, so that presets still select sensibly.
FALLBACK_CATEGORY: dict[AgentCategory, str] = {
    AgentCategory.VEHICLE: "vehicle.car",
    AgentCategory.PEDESTRIAN: "human.pedestrian.adult",
    AgentCategory.CYCLIST: "vehicle.bicycle",
    AgentCategory.STATIC: "movable_object.barrier",
    AgentCategory.OTHER: "movable_object.debris",
}

# The id table of metric_bp.py / metric_stp3.py (ST-P3, written for lidarseg indices).
_STP3_IDS = frozenset(range(2, 9)) | frozenset(range(14, 24))


def _cordriver_categories(lidarseg: bool) -> frozenset[str]:
    index = NUSCENES_LIDARSEG_INDEX if lidarseg else {n: i for i, n in enumerate(NUSCENES_CATEGORIES)}
    return frozenset(n for n in NUSCENES_DETECTION_CLASS if index[n] in _STP3_IDS)


# Variant C, standard category.json order (Q1): police officer, construction worker, car,
# construction vehicle, trailer, barrier, traffic cone.
CORDRIVER_CATEGORIES = _cordriver_categories(lidarseg=False)
# Variant C with lidarseg indices: every detection class except barrier and traffic cone.
CORDRIVER_LIDARSEG_CATEGORIES = _cordriver_categories(lidarseg=True)
# Variant B: detection labels {0,1,2,3,4,6,7} = car, truck, construction_vehicle, bus, trailer,
# motorcycle, bicycle (Q2: no pedestrians, barriers or cones).
BEVPLANNER_CATEGORIES = frozenset(
    n
    for n, c in NUSCENES_DETECTION_CLASS.items()
    if c in {"car", "truck", "construction_vehicle", "bus", "trailer", "motorcycle", "bicycle"}
)

HORIZONS_S: tuple[float, ...] = (1.0, 2.0, 3.0)
STEP_S = KEYFRAME_INTERVAL_S  # keyframe spacing, treated as exact by the official codes

# nuScenes LIDAR_TOP ahead of the ego reference point (rear axle), metres (BEV-Planner's comment
# "0.985793 is the distance between the LiDAR and the IMU(ego)").
NUSCENES_LIDAR_OFFSET_M = 0.985793


@dataclass(frozen=True)
class Protocol:
    """One way of computing L2, agent collision (ACR) and curb collision (CCR).

    Lengths are metres in the protocol's working frame; "step" is one 0.5 s keyframe.
    Fields marked [B] / [C] cite the variant of ``metrics-protocol.md`` they reproduce and
    the quirk number (Qn) they implement; [V] / [U] / [U2] cite VAD, UniAD v1.0 and UniAD
    v2.0 in ``metrics-protocol-vad-uniad.md`` (quirks Vn, Un).
    """

    name: str
    geometry: Literal["raster", "exact"]  # lattice-vs-raster tests (B, C) or polygon overlap (ours)

    # Frame (section 2). "ego": x forward, y left, origin at the reference point [B].
    # "lidar": x right, y forward, origin at the LiDAR [C]; inputs are rotated into it and
    # shifted by the batch's lidar_offset_m.
    working_frame: Literal["ego", "lidar"] = "ego"

    # Footprint along the heading / across it, relative to the trajectory point (section 5).
    footprint_rear_m: float = -0.556207  # [B] -L/2 + 0.5 + 0.985793; [C] -1.542
    footprint_front_m: float = 3.527793  # [B] +L/2 + 0.5 + 0.985793; [C] +2.542
    footprint_half_width_m: float = 0.925  # W/2 with W = 1.85 (both)
    # Use each sample's own vehicle (OpenLoopBatch.ego_dims: Waymo / nuPlan logs carry the ego's
    # size) instead of the fields above, which stay the fallback where a batch has none.
    # Ours (exact) only: the official protocols fix the nuScenes Renault Zoe.
    footprint_from_batch: bool = False

    # Heading rule (section 6, Q5): atan2 of the step displacement when it is at least
    # heading_min_step_m long, otherwise "zero" (reset to straight ahead) [B] or "previous" [C].
    rotate_footprint: bool = True  # False: the footprint always points straight ahead (VAD/UniAD)
    heading_min_step_m: float = 1.0  # [B] 1.0, [C] 0.5
    heading_fallback: Literal["zero", "previous"] = "zero"  # [B] zero, [C] previous

    # Obstacles (section 8).
    obstacle_categories: frozenset[str] | None = BEVPLANNER_CATEGORIES  # None: every category
    agent_size: Literal["per_step", "t0"] = "per_step"  # [C] t0 size for all steps (Q4)
    # Strict range filter on the t0 box centre, working frame (x_min, x_max, y_min, y_max) [C] (Q3).
    agent_t0_range_m: tuple[float, float, float, float] | None = None
    # Agents need at least this many lidar points at t0 [C: 1]. Applied only when the batch
    # carries point counts (``agent_num_lidar_points``); ScenarioNet's nuScenes pickles do not,
    # so on them every agent passes. B's lidar+radar > 0 rule is handled the same way.
    min_lidar_points: int = 0
    # Agent vertex to cell: "round": round((c - bx + dx/2)/dx) [C, V, U]; "trunc": trunc((c - bx)/dx) [B] (Q9).
    agent_vertex_rule: Literal["round", "trunc"] = "trunc"
    # Box length along the heading (False) or across it (True): UniAD v2.0's converter stores
    # [w, l, h] and mmdet3d 1.0 reads size[0] along the heading, turning boxes by 90 deg [U2] (U5).
    agent_swap_length_width: bool = False

    # Road boundaries (section 9). "official": each polyline clipped to the map patch and every
    # piece inside resampled to map_points_per_piece equidistant points (Q10, Q12); pieces of
    # different polylines are not line-merged. "raw": drawn as given (the golden cases).
    map_mode: Literal["raw", "official"] = "official"
    map_half_extent_m: tuple[float, float] = (51.0, 24.8)  # |x|, |y| of the patch, working frame
    map_points_per_piece: int = 20

    # Grid (section 4): [grid_min_m, grid_max_m) with cells of cell_m.
    grid_min_m: float = -50.0
    grid_max_m: float = 50.0
    cell_m: float = 0.1
    # Pixel arithmetic in float32 as the official tensors (Q8); False computes it in float64.
    float32: bool = True
    # Image rows run against the working frame's y axis [V]: VAD draws obstacles at (x, -y) and
    # looks the ego up at row = G - y/dx - rr, so its forward position snaps up to the next cell
    # (ceil) where UniAD's (no flip, row = y/dx + rr) snaps down (floor); protocol file, sec. 2.1
    # / 3.2. Only for the unrotated footprint (rotate_footprint=False).
    raster_flip_y: bool = False

    # Aggregation (sections 3, 10). "max": cumulative, any counted collision up to the horizon
    # [B, C]; "mean": mean over steps up to the horizon (VAD); "at": at the horizon step (UniAD).
    collision_reduce: Literal["max", "mean", "at"] = "max"
    l2_reduce: Literal["mean", "at"] = "mean"  # "mean": VAD/ST-P3 style [B, C]; "at": UniAD style
    exclude_gt_collisions: bool = True  # hit = pred AND NOT gt per step (Q13)
    # Samples whose logged future is shorter than 6 steps: "invalid" leaves them out of the
    # means [B, C, V]; "mask_steps" counts them [U] (U2: UniAD divides by all samples): the
    # missing steps add 0 to L2 and are never counted as collisions (UniAD fills those frames
    # with its ignore value, so the GT "collides" there and every flag of the step is set).
    incomplete_future: Literal["invalid", "mask_steps"] = "invalid"

    # Exact protocol only: heading of a prediction without explicit yaw is the motion direction
    # of the central difference; displacements shorter than this keep the previous heading, and
    # motion opposite to the previous heading counts as reversing (the box does not flip).
    exact_min_motion_m: float = 0.05

    def __post_init__(self) -> None:
        if self.geometry not in ("raster", "exact"):
            raise ValueError(f"Protocol.geometry must be 'raster' or 'exact', got {self.geometry!r}")
        if self.working_frame not in ("ego", "lidar"):
            raise ValueError(f"Protocol.working_frame must be 'ego' or 'lidar', got {self.working_frame!r}")
        if not self.footprint_rear_m < self.footprint_front_m or self.footprint_half_width_m <= 0:
            raise ValueError(
                f"Protocol {self.name}: footprint needs rear < front and half width > 0, got "
                f"{self.footprint_rear_m}, {self.footprint_front_m}, {self.footprint_half_width_m}"
            )
        if self.heading_fallback not in ("zero", "previous"):
            raise ValueError(
                f"Protocol.heading_fallback must be 'zero' or 'previous', got {self.heading_fallback!r}"
            )
        if self.agent_vertex_rule not in ("round", "trunc"):
            raise ValueError(
                f"Protocol.agent_vertex_rule must be 'round' or 'trunc', got {self.agent_vertex_rule!r}"
            )
        if self.map_mode not in ("raw", "official"):
            raise ValueError(f"Protocol.map_mode must be 'raw' or 'official', got {self.map_mode!r}")
        if self.collision_reduce not in ("max", "mean", "at") or self.l2_reduce not in ("mean", "at"):
            raise ValueError(
                f"Protocol {self.name}: bad reduce {self.collision_reduce!r} / {self.l2_reduce!r}"
            )
        if not (self.cell_m > 0 and self.grid_max_m > self.grid_min_m):
            raise ValueError(
                f"Protocol {self.name}: bad grid [{self.grid_min_m}, {self.grid_max_m}) / {self.cell_m}"
            )
        if self.incomplete_future not in ("invalid", "mask_steps"):
            raise ValueError(
                f"Protocol.incomplete_future must be 'invalid' or 'mask_steps', got {self.incomplete_future!r}"
            )
        if self.raster_flip_y and (self.rotate_footprint or self.geometry != "raster"):
            raise ValueError(
                f"Protocol {self.name}: raster_flip_y needs geometry='raster', rotate_footprint=False"
            )
        if self.footprint_from_batch and self.geometry != "exact":
            raise ValueError(f"Protocol {self.name}: footprint_from_batch needs geometry='exact'")
        if self.map_points_per_piece < 2:
            raise ValueError(f"Protocol.map_points_per_piece must be >= 2, got {self.map_points_per_piece}")

    @property
    def grid_size(self) -> int:
        """Cells per axis (1000 for the official 0.1 m grid)."""
        return int(round((self.grid_max_m - self.grid_min_m) / self.cell_m))

    @property
    def initial_heading_rad(self) -> float:
        """Straight ahead in the working frame: 0 in ego axes, pi/2 in LiDAR axes."""
        return 0.0 if self.working_frame == "ego" else 1.5707963267948966


BEVPLANNER = Protocol(name="bevplanner", geometry="raster")
"""Variant B: BEV-Planner (NVlabs/BEV-Planner @ 01c28d6, ``metric_stp3.py``)."""

CORDRIVER = Protocol(
    name="cordriver",
    geometry="raster",
    working_frame="lidar",
    footprint_rear_m=-1.542,  # -L/2 + 0.5 (ST-P3 / UniAD centre 0.5 m ahead of the LiDAR)
    footprint_front_m=2.542,
    heading_min_step_m=0.5,
    heading_fallback="previous",
    obstacle_categories=CORDRIVER_CATEGORIES,
    agent_size="t0",
    agent_t0_range_m=(-15.0, 15.0, -30.0, 30.0),  # VAD's point-cloud range filter, LiDAR axes
    min_lidar_points=1,
    agent_vertex_rule="round",
    map_half_extent_m=(14.8, 29.8),  # 30 m x 60 m patch shrunk by 0.2 m
)
"""Variant C: CorDriver's official metric (Drive-in-Corridors @ 5a0ef06, ``metric_bp.py``)."""

CORDRIVER_LIDARSEG = replace(
    CORDRIVER, name="cordriver_lidarseg", obstacle_categories=CORDRIVER_LIDARSEG_CATEGORIES
)
"""Variant C with the category ids read as lidarseg indices (the intent of ST-P3's id table)."""

VAD = replace(
    CORDRIVER,
    name="vad",
    cell_m=0.5,  # metric_stp3.py: [-50, 50, 0.5] grid
    rotate_footprint=False,  # the footprint always points straight ahead (+y, LiDAR forward)
    raster_flip_y=True,  # image rows flipped: the ego's forward position snaps up
    collision_reduce="mean",  # plan_obj_box_col_{h}s: mean over steps 1..2h
)
"""VAD's official metric (hustvl/VAD @ 1688c4b, ``metric_stp3.py`` via ``VAD.py``), on VAD's data
pipeline (which CorDriver's reuses): t0 agents with >= 1 lidar point inside +-15 / +-30 m, the
category-id bug (V1 = Q1), t0 sizes, 0.5 m grid, unrotated footprint, L2 and collision averaged
over the steps up to the horizon. Flag-exact on the VAD golden cases.

VAD reports no curb metric; CCR under this preset uses the same grid and reductions.
"""

VAD_LIDARSEG = replace(VAD, name="vad_lidarseg", obstacle_categories=CORDRIVER_LIDARSEG_CATEGORIES)
""":data:`VAD` with the category ids read as lidarseg indices (golden reading
``vad_lidarseg_categories``): every detection class except barrier and traffic cone."""

# UniAD (GenerateOccFlowLabels, only_vehicle=True): NameMapping to the 10 detection classes,
# then vehicles only -- car, bus, construction_vehicle, bicycle, motorcycle, truck, trailer (U1);
# the same set as variant B's labels {0,1,2,3,4,6,7}.
UNIAD_CATEGORIES = frozenset(
    n
    for n, c in NUSCENES_DETECTION_CLASS.items()
    if c in {"car", "bus", "construction_vehicle", "bicycle", "motorcycle", "truck", "trailer"}
)

UNIAD = replace(
    VAD,
    name="uniad",
    # Obstacles: every vehicle annotation of each future keyframe with its own box; no t0 set,
    # no range, lidar-point or visibility filter (protocol file sec. 3.3, U1).
    obstacle_categories=UNIAD_CATEGORIES,
    agent_size="per_step",
    agent_t0_range_m=None,
    min_lidar_points=0,
    raster_flip_y=False,  # rows follow +y: the forward position snaps down (sec. 3.2)
    collision_reduce="at",  # planning_evaluation_strategy "uniad": the value at step 2h (U4)
    l2_reduce="at",
    incomplete_future="mask_steps",  # all samples in the denominator (U2)
)
"""UniAD's official metric (OpenDriveLab/UniAD @ 532fc33, branch main = v1.0, the paper's code:
``planning_metrics.py`` with the occupancy of ``occflow_label.py``). Differences from
:data:`VAD`, each a field: ``obstacle_categories`` (vehicles only), ``agent_size`` (each
keyframe's box), no ``agent_t0_range_m`` / ``min_lidar_points`` (objects appearing after t0
count), ``raster_flip_y`` (ego snapping), ``collision_reduce`` / ``l2_reduce`` (at the step),
``incomplete_future`` (all-samples denominator). Flag-exact on the UniAD golden cases."""

UNIAD_V2 = replace(UNIAD, name="uniad_v2", agent_swap_length_width=True)
"""UniAD's v2.0 branch (@ dd161b2, the repository's default): the same metric files, but its data
path swaps box length and width in the obstacle raster (U5). Flag-exact on its golden reading."""

EXACT = Protocol(
    name="exact",
    geometry="exact",
    working_frame="ego",
    footprint_rear_m=-NUSCENES_EGO.rear_overhang_m,
    footprint_front_m=NUSCENES_EGO.length_m - NUSCENES_EGO.rear_overhang_m,
    footprint_half_width_m=NUSCENES_EGO.width_m / 2,
    footprint_from_batch=True,  # each sample's own vehicle; the nuScenes ego where unknown
    obstacle_categories=None,
    agent_size="per_step",
    min_lidar_points=0,
    map_mode="raw",  # curb polylines as the map gives them
)
"""Ours: each sample's own ego rectangle (``Sample.vehicle``: the Renault Zoe on nuScenes, the
logged ego box on Waymo / nuPlan; the nuScenes ego where a batch has no dimensions) at the
logged (GT) or predicted heading, polygon overlap with every agent box and intersection with
curb polylines; no grid, no category filter."""

PROTOCOLS: dict[str, Protocol] = {
    p.name: p for p in (BEVPLANNER, CORDRIVER, CORDRIVER_LIDARSEG, VAD, VAD_LIDARSEG, UNIAD, UNIAD_V2, EXACT)
}


def get_protocol(name: str) -> Protocol:
    """The preset called ``name``.

    Raises:
        KeyError: unknown name; the message lists the presets.
    """
    try:
        return PROTOCOLS[name]
    except KeyError:
        raise KeyError(f"unknown protocol {name!r}; choose from {sorted(PROTOCOLS)}") from None


__all__ = [
    "BEVPLANNER",
    "BEVPLANNER_CATEGORIES",
    "CORDRIVER",
    "CORDRIVER_CATEGORIES",
    "CORDRIVER_LIDARSEG",
    "CORDRIVER_LIDARSEG_CATEGORIES",
    "EXACT",
    "FALLBACK_CATEGORY",
    "HORIZONS_S",
    "NUSCENES_CATEGORIES",
    "NUSCENES_DETECTION_CLASS",
    "NUSCENES_LIDARSEG_INDEX",
    "NUSCENES_LIDAR_OFFSET_M",
    "PROTOCOLS",
    "Protocol",
    "STEP_S",
    "UNIAD",
    "UNIAD_CATEGORIES",
    "UNIAD_V2",
    "VAD",
    "VAD_LIDARSEG",
    "get_protocol",
]
