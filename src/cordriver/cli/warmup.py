"""``cordriver warmup``: compile the corridor QP's kernels now, into numba's cache.

A fresh install compiles them on the first QP call (tens of seconds of one core, more for the
first slack re-solve); this compiles them in two processes at once
(:func:`cordriver.planning.warmup.warm_up`), so that every later command loads them in well
under a second. Run it once after installing or upgrading; run again, it checks the cache and
returns at once.
"""

from __future__ import annotations

import os
import time

from cordriver.cli._common import err


def run(args) -> int:
    from cordriver.planning.warmup import warm_up

    where = os.environ.get("NUMBA_CACHE_DIR") or "the package's __pycache__ folders"
    print(f"compiling the corridor QP's kernels into {where} ({args.jobs} processes) ...", flush=True)
    t = time.perf_counter()
    try:
        times = warm_up(jobs=args.jobs, force=args.force)
    except RuntimeError as e:
        err(f"error: {e}")
        return 1
    if not times:
        print("the cache already holds every kernel for this version (--force compiles them again)")
        return 0
    for group, s in times.items():
        print(f"  {group}: {s:.1f} s")
    print(f"done in {time.perf_counter() - t:.1f} s; the first QP call now loads them from the cache")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("warmup", help="compile the corridor QP's kernels now (once after installing)")
    p.add_argument(
        "-j",
        "--jobs",
        type=int,
        choices=(1, 2),
        default=2,
        help="processes compiling at once: 1 or 2 (default 2)",
    )
    p.add_argument("--force", action="store_true", help="compile even what the cache already holds")
    p.set_defaults(func=run)
