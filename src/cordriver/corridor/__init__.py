"""Corridor annotation: obstacle points, the exact maximum empty rectangle, in-memory annotation, the file;
refinement of predicted corridors (CorDriver+).

Whole datasets in parallel: :func:`cordriver.jobs.annotate_to_file`.
"""

from cordriver.corridor.annotate import (
    CorridorRows,
    SceneCorridors,
    annotate_sample,
    annotate_samples,
    annotate_scene,
    corridor_from_local,
    sample_config,
)
from cordriver.corridor.mer import (
    MerResult,
    MerStatus,
    compile_kernels,
    max_empty_rectangle,
    max_empty_rectangles,
    pad_point_sets,
    rects_to_boxes,
)
from cordriver.corridor.obstacles import (
    OFFICIAL,
    PAPER,
    PRESETS,
    CorridorConfig,
    ObstacleKind,
    SampleObstacles,
    load_config,
    sample_obstacles,
    touched_lane_dividers,
)
from cordriver.corridor.refine import (
    REFINE_PAPER,
    RefineConfig,
    RefinedCorridor,
    RefineStatus,
    refine_corridors,
    refinement_points,
)
from cordriver.corridor.store import FORMAT_NAME, FORMAT_VERSION, CorridorAnnotations, load_annotations

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "OFFICIAL",
    "PAPER",
    "PRESETS",
    "REFINE_PAPER",
    "CorridorAnnotations",
    "CorridorConfig",
    "CorridorRows",
    "MerResult",
    "MerStatus",
    "ObstacleKind",
    "RefineConfig",
    "RefineStatus",
    "RefinedCorridor",
    "SampleObstacles",
    "SceneCorridors",
    "annotate_sample",
    "annotate_samples",
    "annotate_scene",
    "compile_kernels",
    "corridor_from_local",
    "load_annotations",
    "load_config",
    "max_empty_rectangle",
    "max_empty_rectangles",
    "pad_point_sets",
    "rects_to_boxes",
    "refine_corridors",
    "refinement_points",
    "sample_config",
    "sample_obstacles",
    "touched_lane_dividers",
]
