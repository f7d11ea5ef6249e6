"""The ``ray`` executor of :mod:`cordriver.runner`: shards as Ray tasks, on one machine or a cluster.

:class:`RayExecutor` implements the runner's one-method :class:`~cordriver.runner.Executor`
protocol with Ray tasks (``pip install "cordriver[ray]"``), so every job that runs on
:class:`~cordriver.runner.LocalExecutor` runs on a Ray cluster unchanged and writes the
same files. Each item becomes one task reserving ``cpus_per_task`` CPUs (one worker per
core by default) and, if given, ``memory_mb`` of memory, which Ray uses to decide how many
tasks a node runs at once. At most ``max_in_flight`` tasks are submitted at a time
(default: twice the task slots of the cluster), so a lazy stream of items is never
materialised at once and the object store holds only a few results.

Failures follow the protocol: an exception raised by the function comes back as that
exception (never retried: it would fail again); a task whose worker process or node dies
is retried ``max_retries`` times by Ray, then returned as
:class:`~cordriver.runner.WorkerLost`. Shard tasks write their outputs atomically under
fixed names, so a task that runs twice writes the same bytes and the job's merge sees one
copy.

Where the cluster comes from: ``address=None`` starts a Ray instance on this machine with
``workers`` CPUs (all cores by default) when the first job runs, and :meth:`close` stops it;
``address="auto"``, ``"HOST:PORT"`` or ``"ray://HOST:10001"`` connects to a running cluster
(the cluster's CPUs then set the parallelism); if this process has already called
``ray.init``, that connection is used as it is and left open. On a cluster, the job's
output folder must be a file system every node mounts (NFS, a FUSE-mounted bucket): the
workers write the shards there.

Example:
    >>> from cordriver.runner import run_shards
    >>> from cordriver.runner_ray import RayExecutor
    >>> with RayExecutor(workers=2) as ex:  # doctest: +SKIP
    ...     reports = list(run_shards(job, refs, "out.parts", ex))
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Iterator
from typing import Any, TypeVar

from cordriver.errors import InputError
from cordriver.runner import WORKER_DIED, WorkerLost

logger = logging.getLogger(__name__)

T = TypeVar("T")
R = TypeVar("R")

INSTALL_HINT = 'the ray executor needs Ray: pip install "cordriver[ray]"'

# Ray errors that mean the task's process or node went away, not that the function failed.
_LOST = (
    "WorkerCrashedError",
    "NodeDiedError",
    "LocalRayletDiedError",
    "OutOfMemoryError",
    "ObjectLostError",
    "OwnerDiedError",
    "TaskCancelledError",
)


def _import_ray():
    try:
        import ray
    except ImportError:
        raise InputError(INSTALL_HINT) from None
    return ray


class RayExecutor:
    """Ray tasks on a local Ray instance or a cluster (see the module docstring).

    Args:
        address: ``None`` (start Ray on this machine), ``"auto"``, ``"HOST:PORT"`` or
            ``"ray://HOST:PORT"`` (connect to a running cluster).
        workers: CPUs of the Ray instance started here (default: all cores); must be None
            when connecting to a cluster, whose size sets the parallelism.
        cpus_per_task: CPUs each task reserves (1: one worker per core).
        memory_mb: memory each task reserves, in MiB (None: no reservation); Ray then runs
            at most ``node memory / memory_mb`` tasks per node.
        max_retries: Ray retries of a task whose worker or node died (exceptions raised by
            the function itself are never retried).
        max_in_flight: tasks submitted at a time (default: twice the task slots).
        runtime_env: Ray runtime environment of the job (for example
            ``{"env_vars": {...}}``), used when this executor connects or starts Ray.

    Raises:
        InputError: Ray is not installed, or a bad argument; when the first job starts,
            no Ray cluster at ``address``.
    """

    def __init__(
        self,
        address: str | None = None,
        workers: int | None = None,
        *,
        cpus_per_task: float = 1.0,
        memory_mb: float | None = None,
        max_retries: int = 2,
        max_in_flight: int | None = None,
        runtime_env: dict | None = None,
    ):
        _import_ray()
        if workers is not None and workers < 1:
            raise InputError(f"RayExecutor: workers must be >= 1, got {workers}")
        if workers is not None and address is not None:
            raise InputError(
                f"RayExecutor: workers={workers} sizes a Ray instance started here; with address="
                f"{address!r} the cluster's CPUs set the number of workers"
            )
        if cpus_per_task <= 0:
            raise InputError(f"RayExecutor: cpus_per_task must be > 0, got {cpus_per_task}")
        if memory_mb is not None and memory_mb <= 0:
            raise InputError(f"RayExecutor: memory_mb must be > 0, got {memory_mb}")
        if max_retries < 0:
            raise InputError(f"RayExecutor: max_retries must be >= 0, got {max_retries}")
        if max_in_flight is not None and max_in_flight < 1:
            raise InputError(f"RayExecutor: max_in_flight must be >= 1, got {max_in_flight}")
        self.address = address
        self.workers = workers
        self.cpus_per_task = float(cpus_per_task)
        self.memory_mb = memory_mb
        self.max_retries = max_retries
        self.max_in_flight = max_in_flight
        self.runtime_env = runtime_env
        self._started = False

    def __repr__(self) -> str:
        where = self.address or (f"local, {self.workers} CPUs" if self.workers else "local")
        return f"RayExecutor({where}, cpus_per_task={self.cpus_per_task:g})"

    def __enter__(self) -> RayExecutor:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def connect(self):
        """Start or join Ray (once); returns the ``ray`` module."""
        ray = _import_ray()
        if ray.is_initialized():
            return ray
        kwargs: dict[str, Any] = {"include_dashboard": False, "logging_level": logging.WARNING}
        if self.runtime_env:
            kwargs["runtime_env"] = self.runtime_env
        if self.address is None:
            kwargs["num_cpus"] = self.workers
        else:
            kwargs["address"] = self.address
        logger.info("ray.init(%s)", kwargs)
        try:
            ray.init(**kwargs)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            where = f"the Ray cluster at {self.address!r}" if self.address else "a local Ray instance"
            raise InputError(f"cannot start or reach {where}: {type(exc).__name__}: {exc}") from None
        self._started = True
        return ray

    def num_slots(self) -> int:
        """Tasks the cluster can run at once (its CPUs / ``cpus_per_task``, at least 1)."""
        ray = self.connect()
        return max(1, int(ray.cluster_resources().get("CPU", 1.0) // self.cpus_per_task))

    def close(self) -> None:
        """Stop the Ray instance this executor started (a connection it found stays open)."""
        if self._started:
            ray = _import_ray()
            ray.shutdown()
            self._started = False

    def map_unordered(
        self, fn: Callable[[T], R], items: Iterable[T]
    ) -> Iterator[tuple[T, R | BaseException]]:
        """``(item, fn(item))`` in completion order; see :class:`~cordriver.runner.Executor`."""
        ray = self.connect()
        options: dict[str, Any] = {
            "num_cpus": self.cpus_per_task,
            "max_retries": self.max_retries,
            "retry_exceptions": False,
        }
        if self.memory_mb is not None:
            options["memory"] = int(self.memory_mb * 2**20)
        task = ray.remote(_call).options(**options)
        fn_ref = ray.put(fn)  # any picklable callable (a function, a functools.partial), sent once
        limit = self.max_in_flight or 2 * self.num_slots()
        items = iter(items)
        pending: dict[Any, T] = {}
        exhausted = False
        try:
            while True:
                while not exhausted and len(pending) < limit:
                    item = next(items, _END)
                    if item is _END:
                        exhausted = True
                    else:
                        pending[task.remote(fn_ref, item)] = item
                if not pending:
                    return
                ready, _ = ray.wait(list(pending), num_returns=1)
                for ref in ready:
                    item = pending.pop(ref)
                    yield item, _result(ray, ref)
        finally:  # the caller stopped early (an error, Ctrl-C): do not leave tasks running
            for ref in pending:
                ray.cancel(ref, force=True)


_END = object()


def _call(fn, item):
    """The Ray task: ``fn(item)`` in a worker."""
    return fn(item)


def _result(ray, ref) -> Any:
    """The task's value, the exception its function raised, or :class:`WorkerLost`."""
    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as exc:
        cause = getattr(exc, "cause", None)
        return cause if isinstance(cause, BaseException) else exc
    except ray.exceptions.RayError as exc:
        name = type(exc).__name__
        if isinstance(exc, tuple(getattr(ray.exceptions, n) for n in _LOST if hasattr(ray.exceptions, n))):
            return WorkerLost(f"{WORKER_DIED} (Ray {name})")
        first_line = (str(exc).strip().splitlines() or [""])[0]
        return RuntimeError(f"Ray {name}: {first_line}")


__all__ = ["INSTALL_HINT", "RayExecutor"]
