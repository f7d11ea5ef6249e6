"""CLI options and progress shared by the dataset jobs (``annotate``, ``features build``, ...).

``--executor local|ray [--ray-address ADDR] [--ray-memory-mb MB]`` picks where the shards run
(:func:`cordriver.runner.make_executor`); :class:`JobProgress` is the progress callback of
every job: a bar over inputs with samples/s, shards done and failures.
"""

from __future__ import annotations

import sys
import time

from cordriver.runner import EXECUTORS


def add_executor_arguments(parser) -> None:
    """``--executor``, ``--ray-address`` and ``--ray-memory-mb`` (``--workers`` is the command's own)."""
    parser.add_argument(
        "--executor",
        choices=EXECUTORS,
        default="local",
        help="where the work runs: local worker processes (default) or Ray (pip install 'cordriver[ray]')",
    )
    parser.add_argument(
        "--ray-address",
        default=None,
        metavar="ADDR",
        help="with --executor ray: a running cluster (auto, HOST:PORT or ray://HOST:PORT); "
        "default: start Ray on this machine with --workers CPUs",
    )
    parser.add_argument(
        "--ray-memory-mb",
        type=float,
        default=None,
        metavar="MB",
        help="with --executor ray: memory each task reserves, so a node runs at most memory/MB tasks",
    )


def executor_from_args(args):
    """The executor the options name (``args.workers`` None: 1 local process, or all Ray CPUs).

    Raises:
        InputError: Ray options without ``--executor ray``, or Ray not installed.
    """
    from cordriver.runner import make_executor

    options = {"memory_mb": args.ray_memory_mb} if args.ray_memory_mb is not None else {}
    return make_executor(args.executor, args.workers, address=args.ray_address, **options)


def close_executor(executor) -> None:
    """Release what the executor holds (a Ray instance it started); a no-op for local pools."""
    close = getattr(executor, "close", None)
    if close is not None:
        close()


class JobProgress:
    """A job's progress callback ``progress(report, done, total)``: one tqdm bar over inputs.

    The postfix shows shards done, samples/s (samples of the inputs done in this run over the
    wall time since the bar opened) and failures; failed inputs are written above the bar.
    A report without ``shard_id`` counts as a shard of its own.
    """

    def __init__(self, desc: str, *, quiet: bool = False, verb: str = "failed"):
        self.desc = desc
        self.quiet = quiet
        self.verb = verb
        self.bar = None
        self.num_shards = 0
        self.num_samples = 0
        self.num_failed = 0
        self._shards: set[str] = set()
        self._start = time.perf_counter()

    def __call__(self, report, done: int, total: int | None) -> None:
        if self.bar is None:
            from tqdm import tqdm

            tqdm.monitor_interval = 0  # no monitor thread: worker processes are forked after this
            self._start = time.perf_counter()
            self.bar = tqdm(
                total=total, initial=done, unit="scene", desc=self.desc, file=sys.stderr, disable=self.quiet
            )
            if report is None:
                return
        self.bar.update(1)
        if report is None or getattr(report, "skipped", False):
            return
        shard = getattr(report, "shard_id", "") or None
        if shard is None or shard not in self._shards:
            self.num_shards += 1
            if shard is not None:
                self._shards.add(shard)
        if report.error:
            self.num_failed += 1
            if not self.quiet:
                self.bar.write(f"{self.verb}: {report.input}: {report.error}", file=sys.stderr)
        else:
            self.num_samples += report.num_samples
        elapsed = time.perf_counter() - self._start
        rate = self.num_samples / elapsed if elapsed > 0 else 0.0
        self.bar.set_postfix_str(
            f"shards {self.num_shards}, {rate:.0f} samples/s, {self.num_failed} failed", refresh=False
        )

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
