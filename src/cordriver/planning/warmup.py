"""Compile the QP layer's kernels ahead of the first call, in parallel processes.

A fresh install compiles the compiled backend's four entry points on first use, one after
the other and each in full (``forward_chunk``, then ``backward_chunk``, ``forward_fallback``
at the first slack re-solve, ``barrier_chunk`` at the first smoothed solve): tens of seconds
of one core (docs/qp.md, "First call"). :func:`warm_up` compiles them at once, each group in
its own process, into numba's on-disk cache (``NUMBA_CACHE_DIR``, else the package's
``__pycache__``), where every later process loads them in well under a second. The
specialisations are exactly the layer's: a small forward and backward through
:class:`~cordriver.planning.qp.CorridorQP` for the first two, the types the layer passes for
the fallback (``forward_fallback.compile``), a small solve of the smoothed layer for the last.
Nothing else changes: the cache holds what the first call would have compiled.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence

ENTRY_POINTS = ("forward_chunk", "backward_chunk", "forward_fallback", "barrier_chunk")

# Two processes on two cores: the fallback (the interior point, its polish and the slack
# re-solve) costs about what the forward and the smoothed solve cost together (docs/qp.md).
GROUPS: tuple[tuple[str, ...], ...] = (
    ("forward_fallback",),
    ("forward_chunk", "backward_chunk", "barrier_chunk"),
)


def _forward_and_backward() -> None:
    """A forward and backward of ``CorridorQP(OFFICIAL)`` on a wide corridor (the dual
    active-set path): compiles ``forward_chunk``, ``backward_chunk`` and the helpers the
    layer calls from Python."""
    import torch

    from cordriver.planning import OFFICIAL, CorridorQP

    B = 2
    t = torch.arange(1, 7, dtype=torch.float64) * 0.5
    x0 = torch.zeros(B, 4, dtype=torch.float64)
    x0[:, 3] = 5.0
    ref = torch.stack([5 * t, 0 * t], -1).expand(B, 6, 2).clone().requires_grad_(True)
    corr = torch.stack([5 * t, 0 * t, 0 * t, torch.full_like(t, 8.0), torch.full_like(t, 4.0)], -1)
    out = CorridorQP(OFFICIAL)(x0, ref, corr.expand(B, 6, 5).clone())
    out.trajectory.sum().backward()


def _fallback() -> None:
    """``forward_fallback`` for the types the layer passes (``qp.CorridorQP._numba_solve``:
    the packed statics and the work buffers, 1-d C arrays, and the chunk bounds)."""
    import numpy as np
    from numba import typeof, types

    from cordriver.planning._numba import drivers

    f1, i1 = typeof(np.empty(1)), typeof(np.empty(1, np.int64))
    drivers.forward_fallback.compile((f1, i1, f1, i1, types.int64, types.int64))


def _barrier() -> None:
    """A small compiled solve of the smoothed layer's barrier problem (``barrier_chunk``)."""
    import torch

    from cordriver.planning.options import BarrierOptions
    from cordriver.planning.smooth import barrier_solve

    n, m = 2, 3
    P = torch.eye(n, dtype=torch.float64).expand(1, n, n).clone()
    q = torch.ones(1, n, dtype=torch.float64)
    G = torch.tensor([[[1.0, 0.0], [0.0, 1.0], [-1.0, -1.0]]], dtype=torch.float64)
    h = torch.ones(1, m, dtype=torch.float64)
    soft = torch.tensor([False, False, True])
    barrier_solve(
        P,
        q,
        G,
        h,
        soft,
        torch.zeros(1, n, dtype=torch.float64),
        1e-3,
        10.0,
        options=BarrierOptions(backend="numba"),
    )


_COMPILERS = {
    "forward_chunk": _forward_and_backward,
    "backward_chunk": _forward_and_backward,
    "forward_fallback": _fallback,
    "barrier_chunk": _barrier,
}


def compile_entry_points(names: Sequence[str]) -> None:
    """Compile the named entry points (of :data:`ENTRY_POINTS`) in this process."""
    unknown = sorted(set(names) - set(ENTRY_POINTS))
    if unknown:
        raise ValueError(f"unknown entry points {unknown}; expected some of {list(ENTRY_POINTS)}")
    done = set()
    for name in names:
        fn = _COMPILERS[name]
        if fn not in done:
            fn()
            done.add(fn)


def warm_up(jobs: int = 2, timeout_s: float | None = None) -> dict[str, float]:
    """Compile every entry point into numba's on-disk cache: with ``jobs >= 2`` the groups of
    :data:`GROUPS` in as many processes at once, else all in one process (a subprocess, so
    that the caller's process does not hold the compiled code twice).

    Returns:
        Wall seconds per group, keyed by the group's names joined with ``+``.

    Raises:
        RuntimeError: a compiling process failed or ran past ``timeout_s`` (its stderr's last
            lines in the message).
    """
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    groups = GROUPS if jobs >= 2 else (tuple(n for g in GROUPS for n in g),)
    with tempfile.TemporaryDirectory() as tmp:
        running = []
        for k, group in enumerate(groups):
            log = open(os.path.join(tmp, f"{k}.err"), "w+")  # noqa: SIM115 (closed below)
            cmd = [sys.executable, "-m", "cordriver.planning.warmup", *group]
            running.append(("+".join(group), time.perf_counter(), subprocess.Popen(cmd, stderr=log), log))
        times: dict[str, float] = {}
        failed = []
        deadline = None if timeout_s is None else time.perf_counter() + timeout_s
        while running:
            for item in list(running):
                key, t0, proc, log = item
                if proc.poll() is None and (deadline is None or time.perf_counter() < deadline):
                    continue
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
                times[key] = time.perf_counter() - t0
                if proc.returncode != 0:
                    log.seek(0)
                    tail = " | ".join(log.read().strip().splitlines()[-3:])
                    failed.append(f"{key} (exit {proc.returncode}): {tail}")
                log.close()
                running.remove(item)
            time.sleep(0.05)
    if failed:
        raise RuntimeError("compiling the QP kernels failed: " + "; ".join(failed))
    return times


if __name__ == "__main__":
    compile_entry_points(sys.argv[1:])
