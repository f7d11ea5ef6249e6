"""cordriver: corridors for safe end-to-end driving (after CorDriver, RA-L 2025)."""

from cordriver._version import __version__
from cordriver.vehicle import CORDRIVER_OFFICIAL_QP, NUSCENES_EGO, VehicleParams

__all__ = ["__version__", "VehicleParams", "NUSCENES_EGO", "CORDRIVER_OFFICIAL_QP"]
