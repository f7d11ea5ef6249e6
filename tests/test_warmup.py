"""The QP kernels' warm-up (``cordriver.planning.warmup``): it covers what the layer runs."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import pytest
import torch

from cordriver.cli.main import main
from cordriver.planning import warmup
from cordriver.planning._numba import barrier, drivers
from cordriver.planning.options import BarrierOptions
from cordriver.planning.smooth import barrier_solve


def test_unknown_entry_point_is_refused():
    with pytest.raises(ValueError, match="unknown entry points"):
        warmup.compile_entry_points(["forward_chunk", "nope"])


def test_a_failing_process_is_reported():
    with pytest.raises(RuntimeError, match="nope .exit 1.*unknown entry points"):
        warmup.WarmUp([("nope",)]).wait()


def test_an_empty_cache_holds_nothing(tmp_path):
    code = "from cordriver.planning import warmup; print(sorted(warmup.cached().items()))"
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == str(sorted(dict.fromkeys(warmup.ENTRY_POINTS, False).items()))


@pytest.mark.skipif(
    os.environ.get("CORDRIVER_KERNELS_WARMED") != "1",
    reason="the suite ran without the warm-up (it runs before a parallel run, pytest -n 2)",
)
def test_every_entry_point_the_layer_runs_was_loaded_from_the_cache():
    # the hard path, the slack re-solve (corridor narrower than the car) and the smoothed solve
    warmup.forward_and_backward(4.0)
    warmup.forward_and_backward(1.0)
    n = 2
    G = torch.tensor([[[1.0, 0.0], [0.0, 1.0], [-1.0, -1.0]]], dtype=torch.float64)
    one = torch.ones(1, n, dtype=torch.float64)
    barrier_solve(
        torch.eye(n, dtype=torch.float64)[None], one, G, torch.ones(1, 3, dtype=torch.float64),
        torch.tensor([False, False, True]), 0 * one, 1e-3, 10.0, options=BarrierOptions(backend="numba"),
    )  # fmt: skip
    kernels = {
        "forward_chunk": drivers.forward_chunk,
        "backward_chunk": drivers.backward_chunk,
        "forward_fallback": drivers.forward_fallback,
        "barrier_chunk": barrier.barrier_chunk,
    }
    assert set(kernels) == set(warmup.ENTRY_POINTS)
    assert warmup.cached() == dict.fromkeys(warmup.ENTRY_POINTS, True)
    for name, fn in kernels.items():
        assert fn.signatures == [warmup.signatures()[name][1]], name
        assert not fn.stats.cache_misses, f"{name} was compiled here, not loaded: {fn.stats.cache_misses}"
        assert fn.stats.cache_hits, name


@pytest.mark.skipif(
    os.environ.get("CORDRIVER_KERNELS_WARMED") != "1",
    reason="without the suite's warm-up this would compile every kernel (minutes)",
)
def test_cli_warmup_reports_each_group(capsys):
    assert main(["warmup"]) == 0
    assert "already holds every kernel" in capsys.readouterr().out
    assert main(["warmup", "-j", "2", "--force"]) == 0
    out = capsys.readouterr().out
    for group in warmup.GROUPS:
        assert re.search(rf"  {re.escape('+'.join(group))}: \d+\.\d s", out), out
    assert "done in" in out


def test_cli_warmup_refuses_a_bad_job_count(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["warmup", "-j", "3"])
    assert exc.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_only_the_named_entry_points_start():
    with pytest.raises(ValueError, match="unknown entry points"):
        warmup.start_warm_up(names=("nope",))
    warm = warmup.start_warm_up(force=True, names=("barrier_chunk",))
    assert set(warm.wait(names=("barrier_chunk",))) == {"barrier_chunk"}
    assert warm.done() and warm.wait() == {}
