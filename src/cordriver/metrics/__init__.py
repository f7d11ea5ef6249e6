"""Open-loop planning metrics (L2, agent and curb collision) and corridor quality metrics.

``protocols`` holds the presets (``bevplanner``, ``cordriver``, ``vad``, ``uniad``, ``exact``, ...),
``batch`` the metric batch (:class:`OpenLoopBatch`), ``evaluation`` the batched evaluation
(:func:`evaluate`), ``summary`` the aggregation (:func:`summarize`), ``raster`` the raster rules
and the exact re-implementation of the OpenCV drawing the official codes use, ``corridor`` the
corridor metrics, ``predictions`` the predictions file. (``openloop`` re-exports the first three
for older imports.)
"""

from cordriver.metrics.batch import HORIZON_STEPS, NUM_STEPS, OpenLoopBatch, category_code
from cordriver.metrics.evaluation import OpenLoopResult, evaluate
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
from cordriver.metrics.summary import MetricSummary, summarize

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
