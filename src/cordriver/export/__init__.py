"""Corridors to and from other pipelines' files (VAD-style nuScenes info pickles) and comparisons."""

from cordriver.export.compare import Comparison, compare_corridors, rectangle_iou
from cordriver.export.vad import (
    CorridorSet,
    ExportReport,
    annotations_as_set,
    ego_from_lidar_rectangles,
    export_vad,
    import_vad,
    lidar_from_ego_rectangles,
    load_corridor_set,
    read_infos,
)

__all__ = [
    "Comparison",
    "CorridorSet",
    "ExportReport",
    "annotations_as_set",
    "compare_corridors",
    "ego_from_lidar_rectangles",
    "export_vad",
    "import_vad",
    "lidar_from_ego_rectangles",
    "load_corridor_set",
    "read_infos",
    "rectangle_iou",
]
