"""Vehicle parameters: one dataclass with the sources of its numbers.

The ego reference point is the origin of the ego frame: for nuScenes and the ScenarioNet
conversion of it, the ego pose (midpoint of the rear axle, "IMU" frame). The footprint is
a rectangle of ``length_m`` x ``width_m`` whose centre lies ``center_offset_m`` ahead of
the reference point along the heading.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np


@dataclass(frozen=True)
class VehicleParams:
    """Geometry and control limits of the ego vehicle (metres, seconds, radians)."""

    length_m: float = 4.084  # Renault Zoe, nuScenes ego (ST-P3 / BEV-Planner value)
    width_m: float = 1.85  # Renault Zoe incl. mirrors (ST-P3 / BEV-Planner value)
    center_offset_m: float = 1.485793  # footprint centre ahead of the rear axle (BEV-Planner)
    wheelbase_m: float = 2.588  # Renault Zoe specification sheet
    max_accel_mps2: float = 4.0  # |a| bound (CorDriver official QP)
    max_steer_rad: float = 1.0  # |delta| bound (CorDriver official QP)
    max_steer_rate_radps: float = 1.0  # |d delta / dt| bound (CorDriver official QP)
    min_speed_mps: float = -0.1  # speed lower bound (CorDriver official QP)
    max_speed_mps: float = 15.0  # speed upper bound (CorDriver official QP)

    def __post_init__(self) -> None:
        for name in ("length_m", "width_m", "wheelbase_m", "max_accel_mps2", "max_steer_rad"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"VehicleParams.{name} must be positive and finite, got {value}")
        if not self.min_speed_mps < self.max_speed_mps:
            raise ValueError(
                f"VehicleParams: min_speed_mps {self.min_speed_mps} must be < max_speed_mps {self.max_speed_mps}"
            )

    @property
    def rear_overhang_m(self) -> float:
        """Distance from the rear end of the footprint to the reference point."""
        return self.length_m / 2 - self.center_offset_m

    def footprint_box(self) -> np.ndarray:
        """The footprint as a box ``[cx, cy, yaw, length, width]`` in the ego frame, ``(5,)``."""
        return np.array([self.center_offset_m, 0.0, 0.0, self.length_m, self.width_m])

    def footprint_extent(self) -> tuple[float, float, float, float]:
        """Footprint bounds ``(x_rear, x_front, y_right, y_left)`` in the vehicle's own frame."""
        half_w = self.width_m / 2
        return (
            self.center_offset_m - self.length_m / 2,
            self.center_offset_m + self.length_m / 2,
            -half_w,
            half_w,
        )


NUSCENES_EGO = VehicleParams()
"""nuScenes ego (Renault Zoe) with the reference point at the rear axle."""

CORDRIVER_OFFICIAL_QP = VehicleParams(wheelbase_m=2.0)
"""The official CorDriver QP settings (wheelbase 2.0 m), otherwise the nuScenes ego."""

WAYMO_EGO = VehicleParams(
    length_m=5.286,  # WOMD's box of the SDC in every Scenario proto / conversion (README of waymo-json)
    width_m=2.332,  # WOMD's box of the SDC (incl. mirrors and sensors)
    center_offset_m=0.0,  # WOMD positions are box centres: the reference point is the box centre
    wheelbase_m=3.089,  # Chrysler Pacifica, Waymo's car in WOMD (nuplan-devkit get_pacifica_parameters)
)
"""Waymo Open Motion ego (a Chrysler Pacifica with sensors), reference point at the box centre."""

NUPLAN_EGO = VehicleParams(
    length_m=5.176,  # front_length 4.049 + rear_length 1.127 (nuplan-devkit get_pacifica_parameters)
    width_m=2.297,  # 2 x 1.1485 (nuplan-devkit get_pacifica_parameters)
    center_offset_m=1.461,  # box centre ahead of the rear axle: 5.176 / 2 - 1.127 (nuplan-devkit)
    wheelbase_m=3.089,  # nuplan-devkit get_pacifica_parameters
)
"""nuPlan ego (Chrysler Pacifica) with the reference point at the rear axle, as nuPlan's ego pose."""

VEHICLE_PRESETS: dict[str, VehicleParams] = {
    "nuscenes": NUSCENES_EGO,
    "waymo": WAYMO_EGO,
    "nuplan": NUPLAN_EGO,
}
"""Ego presets by dataset name (``Scene.source``); readers pick theirs from here."""

AV2_EGO = VehicleParams(
    length_m=4.877,  # the EGO_VEHICLE box of AV2's scenario-mining annotations (4.877 x 2.0 m)
    width_m=2.0,  # same box (the Ford Fusion Hybrid is 1.852 m without mirrors)
    center_offset_m=1.339,  # rear axle to body centre, py123d's estimate for the AV2 Fusion Hybrid
    wheelbase_m=2.850,  # Ford Fusion Hybrid, second generation (Ford specification, 112.2 in)
)
"""Argoverse 2 ego (Ford Fusion Hybrid) with the reference point at the rear axle (the AV2
ego-vehicle frame origin); control limits as the nuScenes ego."""

AV2_EGO_CENTERED = replace(AV2_EGO, center_offset_m=0.0)
"""The AV2 ego with its reference point at the box centre: the motion-forecasting ``AV`` track,
whose position ScenarioNet's AV2 converter also takes as the box centre."""

NGSIM_WHEELBASE_RATIO = (
    1.1561957064 + 1.4227170936
) / 4.508  # CommonRoad vehicle model 2 (BMW 320i): (a + b) / l
NGSIM_MAX_SPEED_MPS = 35.0  # above US 101's 65 mph (29 m/s) limit; NGSIM freeway cars reach 30 m/s


def ngsim_car(length_m: float = 4.508, width_m: float = 1.61) -> VehicleParams:
    """An NGSIM car (CommonRoad NGSIM scenarios) of the track's own size, reference point at its centre.

    NGSIM gives each car's length and width (CommonRoad's ``shape/rectangle``) and its centre
    position; the wheelbase is not recorded, so it is the length times the wheelbase-to-length
    ratio of CommonRoad's vehicle model 2 (BMW 320i, 2.579 m / 4.508 m). The defaults are that
    model's size. The speed bound is raised to :data:`NGSIM_MAX_SPEED_MPS` for freeway traffic.
    """
    return VehicleParams(
        length_m=float(length_m),
        width_m=float(width_m),
        center_offset_m=0.0,
        wheelbase_m=float(length_m) * NGSIM_WHEELBASE_RATIO,
        max_speed_mps=NGSIM_MAX_SPEED_MPS,
    )


NGSIM_CAR = ngsim_car()
"""An NGSIM car of CommonRoad vehicle model 2's size (BMW 320i, 4.508 m x 1.61 m)."""
