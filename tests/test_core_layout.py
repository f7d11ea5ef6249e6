"""The Python views of the compiled core's buffers (``planning._layout``) cut them where the core
does (``csrc/cordriver_qp/work.hpp``): every field's offset and size, for several shapes."""

from __future__ import annotations

import numpy as np
import pytest

from cordriver.planning import _core
from cordriver.planning import _layout as lay


def _buffers(B, N, m, T, D, Kc, K, nip):
    fw = np.zeros(_core.float_size(B, N, m, T, D, Kc, K))
    iw = np.zeros(_core.int_size(B, m, nip), np.int64)
    iw[: lay.WORK_HEADER] = (B, N, m, T, D, Kc, K, nip)
    return fw, iw


@pytest.mark.parametrize(
    "shape", [(1, 12, 100, 6, 4, 6, 6, 8), (3, 6, 40, 2, 2, 3, 2, 8), (5, 4, 17, 1, 4, 1, 4, 9)]
)
def test_work_views_match_the_core(shape):
    fw, iw = _buffers(*shape)
    layout = _core.work_layout(fw, iw)
    views = lay.work_views(fw, iw)
    assert list(layout) == list(lay.Work._fields)
    for name, view in zip(lay.Work._fields, views, strict=True):
        base = iw if view.dtype == np.int64 else fw
        offset = (view.__array_interface__["data"][0] - base.__array_interface__["data"][0]) // 8
        assert (offset, view.size) == layout[name], name
        assert view.base is base or view.base.base is base  # a view, never a copy
    # the last float field ends the buffer, the int fields fill theirs
    assert layout["dmove"][0] + 1 == fw.size
    assert layout["ok"][0] + layout["ok"][1] == iw.size


def test_grad_views_cut_the_inputs_block():
    fw, iw = _buffers(2, 6, 40, 3, 4, 2, 2, 8)
    gb = np.arange(lay.grad_size(iw), dtype=np.float64)
    g = lay.grad_views(gb, iw)
    w = lay.work_views(np.arange(fw.size, dtype=np.float64), iw)
    for name in ("x0", "uprev", "ref", "corr", "Qw", "Rw"):  # laid out as the work buffer's inputs
        np.testing.assert_array_equal(getattr(g, name), getattr(w, name))
    assert g.Tw.shape == (2, 2) and g.Tw[-1, -1] == gb[-1]
