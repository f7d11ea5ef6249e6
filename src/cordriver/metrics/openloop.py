"""Former home of the open-loop metrics, kept so that ``cordriver.metrics.openloop`` imports work.

The code lives in :mod:`cordriver.metrics.batch` (:class:`OpenLoopBatch`),
:mod:`cordriver.metrics.evaluation` (:func:`evaluate`, :class:`OpenLoopResult`),
:mod:`cordriver.metrics.summary` (:func:`summarize`) and :mod:`cordriver.metrics.raster` (the
raster rules); import from there or from :mod:`cordriver.metrics`.
"""

from cordriver.metrics.batch import HORIZON_STEPS, NUM_STEPS, OpenLoopBatch, category_code
from cordriver.metrics.evaluation import OpenLoopResult, evaluate, footprint_extents
from cordriver.metrics.raster import (
    agent_vertex_cells,
    boundary_vertex_cells,
    footprint_cells,
    footprint_lattice,
    protocol_headings,
)
from cordriver.metrics.summary import METRIC_NAMES, MetricSummary, per_sample_values, summarize

__all__ = [
    "HORIZON_STEPS",
    "METRIC_NAMES",
    "MetricSummary",
    "NUM_STEPS",
    "OpenLoopBatch",
    "OpenLoopResult",
    "agent_vertex_cells",
    "boundary_vertex_cells",
    "category_code",
    "evaluate",
    "footprint_cells",
    "footprint_extents",
    "footprint_lattice",
    "per_sample_values",
    "protocol_headings",
    "summarize",
]
