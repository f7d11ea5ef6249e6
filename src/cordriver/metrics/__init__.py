"""Open-loop planning metrics (L2, agent and curb collision) and corridor quality metrics.

``protocols`` holds the presets (``bevplanner``, ``cordriver``, ``vad``, ``uniad``, ``exact``, ...),
``openloop`` the batched evaluation and aggregation, ``raster`` the exact re-implementation of
the OpenCV drawing the official codes use, ``corridor`` the corridor metrics.
"""

from cordriver.metrics.openloop import (
    HORIZON_STEPS,
    NUM_STEPS,
    MetricSummary,
    OpenLoopBatch,
    OpenLoopResult,
    category_code,
    evaluate,
    summarize,
)
from cordriver.metrics.protocols import (
    BEVPLANNER,
    CORDRIVER,
    CORDRIVER_LIDARSEG,
    EXACT,
    HORIZONS_S,
    NUSCENES_LIDAR_OFFSET_M,
    PROTOCOLS,
    UNIAD,
    UNIAD_V2,
    VAD,
    VAD_LIDARSEG,
    Protocol,
    get_protocol,
)

__all__ = [
    "BEVPLANNER",
    "CORDRIVER",
    "CORDRIVER_LIDARSEG",
    "EXACT",
    "HORIZONS_S",
    "HORIZON_STEPS",
    "MetricSummary",
    "NUM_STEPS",
    "NUSCENES_LIDAR_OFFSET_M",
    "OpenLoopBatch",
    "OpenLoopResult",
    "PROTOCOLS",
    "Protocol",
    "UNIAD",
    "UNIAD_V2",
    "VAD",
    "VAD_LIDARSEG",
    "category_code",
    "evaluate",
    "get_protocol",
    "summarize",
]
