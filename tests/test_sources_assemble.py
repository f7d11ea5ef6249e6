"""The readers' shared map builder: its vectorised dropping of non-finite vertices against a per-line loop."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from cordriver.sources._assemble import MAP_LAYER_NAMES, MapBuilder


def reference_layer(lines):
    """Per line: drop non-finite vertices, then drop the line if fewer than 2 are left."""
    kept, ids, dropped = [], [], 0
    for fid, pts in lines:
        pts = np.asarray(pts, np.float64)[:, :2]
        ok = np.isfinite(pts).all(1)
        dropped += int((~ok).sum())
        if ok.sum() >= 2:
            kept.append(pts[ok])
            ids.append(fid)
    return kept, ids, dropped


line = st.lists(
    st.tuples(
        st.sampled_from([0.0, 1.5, -3.0, np.nan, np.inf, 1e4]),
        st.sampled_from([0.0, 2.0, np.nan, -7.25]),
        st.just(0.5),
    ),
    min_size=1,
    max_size=6,
)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(MAP_LAYER_NAMES), line), max_size=12))
def test_builder_equals_the_per_line_reference(features):
    builder = MapBuilder()
    by_layer = {name: [] for name in MAP_LAYER_NAMES}
    for k, (layer, pts) in enumerate(features):
        arr = np.asarray(pts, np.float32 if k % 2 else np.float64)
        builder.add(layer, str(k), arr)
        by_layer[layer].append((str(k), arr))
    notes = []
    layers = builder.build(notes)
    total = 0
    for name in MAP_LAYER_NAMES:
        kept, ids, dropped = reference_layer(by_layer[name])
        total += dropped
        pl = getattr(layers, name)
        assert pl.ids == tuple(ids)
        assert [p.tolist() for p in pl.lines()] == [p.tolist() for p in kept]
        assert pl.closed.tolist() == [name == "crosswalk"] * len(ids)
    assert notes == ([f"map: dropped {total} non-finite vertices"] if total else [])
