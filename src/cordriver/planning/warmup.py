"""Compile the QP layer's kernels ahead of the first call, in parallel processes.

A fresh install compiles the compiled backend's four entry points on first use, one after
the other and each in full (``forward_chunk``, then ``backward_chunk``, ``forward_fallback``
at the first slack re-solve, ``barrier_chunk`` at the first smoothed solve): tens of seconds
of one core (docs/qp.md, "Compile time"). :func:`warm_up` compiles them at once, each group
of :data:`GROUPS` in its own process, into numba's on-disk cache (``NUMBA_CACHE_DIR``, else the
package's ``__pycache__``), where every later process loads them in well under a second. The
specialisations are exactly the layer's (:func:`signatures`): a small forward and backward
through :class:`~cordriver.planning.qp.CorridorQP` for the first two (which also compiles the
helpers the layer calls from Python), ``compile(signature)`` for the other two. Nothing else
changes: the cache holds what the first call would have compiled.
"""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence

ENTRY_POINTS = ("forward_chunk", "backward_chunk", "forward_fallback", "barrier_chunk")

# Two processes on two cores, about even (docs/qp.md, "Compiling ahead"; idle machine, CPU s):
# the fallback (interior point, polish, slack re-solve; ~35) and the smoothed solve (~13)
# beside the forward (~29) and backward (~10).
GROUPS: tuple[tuple[str, ...], ...] = (
    ("forward_fallback", "barrier_chunk"),
    ("forward_chunk", "backward_chunk"),
)


def _a(ndim: int, dtype=None):
    """The numba type of a C-contiguous array of ``ndim`` dimensions (float64 by default)."""
    import numpy as np
    from numba import typeof

    return typeof(np.empty((1,) * ndim, dtype or np.float64))


def signatures() -> dict:
    """The specialisation the layer calls of each entry point: ``name -> (dispatcher, types)``
    (``qp.CorridorQP._numba_solve`` / ``_numba_backward``, ``smooth._numba_solve``: C-contiguous
    float64 / int64 / bool arrays, Python bools, floats and ints)."""
    import numpy as np
    from numba import typeof, types

    from cordriver.planning._numba import barrier, drivers

    f1, i1, i64, yes = _a(1), _a(1, np.int64), types.int64, types.boolean
    inputs = drivers.Inputs(*(np.empty((1,) * k) for k in (2, 2, 3, 3, 2, 2, 3, 3)), False, 0.0, 0)
    batch = barrier.BarrierBatch(
        *(np.empty((1,) * k) for k in (3, 2, 3, 2)), np.empty(1, np.bool_), np.empty((1, 1)),
        np.empty((1, 1, 1, 1)), np.empty((1, 1, 1)), *(np.empty(1, np.int64) for _ in range(5)),
    )  # fmt: skip
    out = barrier.BarrierOut(
        np.empty((1, 1)), np.empty((1, 1, 1)), np.empty(1, np.int64), np.empty(1, np.bool_)
    )
    return {
        "forward_chunk": (drivers.forward_chunk, (typeof(inputs), yes, f1, i1, f1, i1, i64, i64)),
        "backward_chunk": (drivers.backward_chunk, (_a(3), _a(3), _a(3), f1, i1, f1, i1, f1, yes, i64, i64)),
        "forward_fallback": (drivers.forward_fallback, (f1, i1, f1, i1, i64, i64)),
        "barrier_chunk": (barrier.barrier_chunk, (typeof(batch), f1, typeof(out), i64, i64)),
    }


def cached() -> dict[str, bool]:
    """Whether numba's on-disk cache holds each entry point's specialisation for the current
    source (its index lists it; nothing is loaded). False where numba's cache is laid out
    otherwise than this reads it (numba's ``Cache._index_key`` and ``_cache_file``)."""
    out = {}
    for name, (fn, sig) in signatures().items():
        try:
            key = fn._cache._index_key(sig, fn.targetctx.codegen())
            out[name] = key in fn._cache._cache_file._load_index()
        except (AttributeError, TypeError, ValueError, OSError, EOFError, pickle.UnpicklingError):
            out[name] = False  # not readable as expected: count it as missing (compiled again)
    return out


def _check_names(names: Sequence[str]) -> None:
    unknown = sorted(set(names) - set(ENTRY_POINTS))
    if unknown:
        raise ValueError(f"unknown entry points {unknown}; expected some of {list(ENTRY_POINTS)}")


def forward_and_backward(width: float = 4.0) -> None:
    """A forward and backward of ``CorridorQP(OFFICIAL)`` on two samples driving straight at
    5 m/s through rectangles ``width`` m wide: 4 m (the default) takes the dual active-set path
    and compiles ``forward_chunk``, ``backward_chunk`` and the small helpers the layer calls
    from Python; 1 m, narrower than the car, the slack re-solve (``forward_fallback``)."""
    import torch

    from cordriver.planning import OFFICIAL, CorridorQP

    B = 2
    t = torch.arange(1, 7, dtype=torch.float64) * 0.5
    x0 = torch.zeros(B, 4, dtype=torch.float64)
    x0[:, 3] = 5.0
    ref = torch.stack([5 * t, 0 * t], -1).expand(B, 6, 2).clone().requires_grad_(True)
    corr = torch.stack([5 * t, 0 * t, 0 * t, torch.full_like(t, 8.0), torch.full_like(t, width)], -1)
    out = CorridorQP(OFFICIAL)(x0, ref, corr.expand(B, 6, 5).clone())
    out.trajectory.sum().backward()


def compile_entry_points(names: Sequence[str]) -> None:
    """Compile the named entry points (of :data:`ENTRY_POINTS`) in this process."""
    _check_names(names)
    if {"forward_chunk", "backward_chunk"} & set(names):
        forward_and_backward()
    sigs = signatures()
    for name in {"forward_fallback", "barrier_chunk"} & set(names):
        fn, sig = sigs[name]
        fn.compile(sig)


class WarmUp:
    """Compiling processes started by :func:`start_warm_up`; :meth:`wait` collects them."""

    def __init__(self, groups: Sequence[Sequence[str]]):
        self._tmp = tempfile.TemporaryDirectory()
        self._running = []
        for k, group in enumerate(groups):
            log = open(os.path.join(self._tmp.name, f"{k}.err"), "w+")  # noqa: SIM115 (closed in wait)
            cmd = [sys.executable, "-m", "cordriver.planning.warmup", *group]
            self._running.append((tuple(group), time.perf_counter(), subprocess.Popen(cmd, stderr=log), log))

    def done(self, names: Sequence[str] | None = None) -> bool:
        """True when every process compiling any of ``names`` (None: every process) has ended."""
        return all(
            proc.poll() is not None
            for group, _, proc, _ in self._running
            if names is None or set(group) & set(names)
        )

    def wait(self, timeout_s: float | None = None, names: Sequence[str] | None = None) -> dict[str, float]:
        """Wait for the processes compiling any of ``names`` (None: all of them); wall seconds
        per group collected (keyed by its names joined with ``+``) since it started.

        Raises:
            RuntimeError: a process failed or ran past ``timeout_s`` (killed; the last lines of
                its stderr in the message).
        """
        wanted = [item for item in self._running if names is None or set(item[0]) & set(names)]
        times: dict[str, float] = {}
        failed = []
        deadline = None if timeout_s is None else time.perf_counter() + timeout_s
        while wanted:
            for item in list(wanted):
                group, t0, proc, log = item
                if proc.poll() is None and (deadline is None or time.perf_counter() < deadline):
                    continue
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
                times["+".join(group)] = time.perf_counter() - t0
                if proc.returncode != 0:
                    log.seek(0)
                    tail = " | ".join(log.read().strip().splitlines()[-3:])
                    failed.append(f"{'+'.join(group)} (exit {proc.returncode}): {tail}")
                log.close()
                wanted.remove(item)
                self._running.remove(item)
            time.sleep(0.05)
        if not self._running:
            self._tmp.cleanup()
        if failed:
            raise RuntimeError("compiling the QP kernels failed: " + "; ".join(failed))
        return times


def start_warm_up(jobs: int = 2, force: bool = False, names: Sequence[str] = ENTRY_POINTS) -> WarmUp:
    """Start compiling those of the entry points ``names`` that numba's on-disk cache lacks
    (all of them with ``force``) and return at once: with ``jobs >= 2`` in the processes of
    :data:`GROUPS`, else all in one (a subprocess either way: the caller goes on with other
    work meanwhile). Nothing starts when the cache holds them all."""
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    _check_names(names)
    have = {} if force else cached()
    groups = GROUPS if jobs >= 2 else (tuple(n for g in GROUPS for n in g),)
    groups = [tuple(n for n in g if n in names and not have.get(n, False)) for g in groups]
    return WarmUp([g for g in groups if g])


def warm_up(jobs: int = 2, timeout_s: float | None = None, force: bool = False) -> dict[str, float]:
    """:func:`start_warm_up` and :meth:`WarmUp.wait`: wall seconds per group compiled."""
    return start_warm_up(jobs, force).wait(timeout_s)


if __name__ == "__main__":
    compile_entry_points(sys.argv[1:])
