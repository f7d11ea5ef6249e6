"""Builds the package as a user who installs from PyPI gets it, and checks the result works
without the source tree or a compiler: the sdist (does it hold every header of the C++ core?),
a wheel built from that sdist alone, the wheel installed into an empty directory, and a solve
with its gradient run from there, in a fresh process whose ``PATH`` has no compiler, against
the pure-torch backend of the same install. With ``auditwheel`` installed it also prints the
manylinux tag the wheel qualifies for.

Usage: ``python tools/wheel_check.py [--keep DIR]`` (the dev extra has ``build`` and
``pybind11``; the build runs without isolation, in this environment). Exit 1 on any failure.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

SMOKE = r"""
import sys, time
t0 = time.perf_counter()
import torch
import cordriver
from cordriver.planning import OFFICIAL, CorridorQP, SolverOptions, Status, _core

site = sys.argv[1]
assert cordriver.__file__.startswith(site), f"cordriver imported from {cordriver.__file__}, not {site}"
assert _core.__file__.startswith(site), f"the core imported from {_core.__file__}"
layer = CorridorQP(OFFICIAL)
x0 = torch.tensor([[0.0, 0.0, 0.0, 5.0]], dtype=torch.float64)
ref = torch.stack([torch.linspace(2.5, 15, 6), 0.1 * torch.linspace(0, 1, 6) ** 2], -1)[None].double()
corridor = torch.tensor([[[2.5 * k + 1.5, 0.0, 0.0, 12.0, 4.0] for k in range(1, 7)]], dtype=torch.float64)
results = {}
for backend in ("compiled", "torch"):
    r = ref.clone().requires_grad_(True)
    out = layer(x0, r, corridor, solver=SolverOptions(backend=backend))
    (out.trajectory.square().sum() + out.controls.sum()).backward()
    assert int(out.info.status[0]) == Status.SOLVED, (backend, out.info.status)
    results[backend] = (out.controls.detach(), r.grad)
(uc, gc), (ut, gt) = results["compiled"], results["torch"]
du, dg = float((uc - ut).abs().max()), float((gc - gt).abs().max())
assert du < 1e-6 and dg < 1e-5, f"compiled and torch backends differ: controls {du:.2e}, gradient {dg:.2e}"
print(f"installed wheel: {_core.__file__}")
print(f"core built by {_core.COMPILER}; compiled vs torch backend: controls {du:.1e}, reference gradient {dg:.1e}")
print(f"import, two solves and their gradients: {time.perf_counter() - t0:.1f} s")
"""


def run(cmd: list[str], quiet: bool = False, **kw) -> None:
    """``cmd`` (the smoke script shown as ``<smoke>``); ``quiet``: its output only if it fails."""
    print("+", " ".join("<smoke>" if c == SMOKE else str(c) for c in cmd), flush=True)
    done = subprocess.run(cmd, capture_output=quiet, text=True, **kw)
    if done.returncode:
        if quiet:
            print(done.stdout[-4000:], done.stderr[-4000:], sep="\n", file=sys.stderr)
        raise subprocess.CalledProcessError(done.returncode, cmd[:3])


def no_compiler_path() -> str:
    """``PATH`` with every directory that holds a C / C++ compiler left out."""
    compilers = ("cc", "gcc", "g++", "c++", "clang", "clang++")
    keep = [
        d
        for d in os.environ.get("PATH", "").split(os.pathsep)
        if d and not any((Path(d) / c).exists() for c in compilers)
    ]
    # the interpreter's own directory stays (a venv's bin holds no compiler)
    return os.pathsep.join([str(Path(sys.executable).parent)] + keep)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--keep", type=Path, help="put the sdist, the wheel and the install here (else a temporary dir)"
    )
    args = ap.parse_args(argv)
    work = args.keep or Path(tempfile.mkdtemp(prefix="cordriver-wheel-"))
    if args.keep and args.keep.exists() and any(args.keep.iterdir()):
        print(f"wheel_check: {args.keep} is not empty; give an empty or new directory", file=sys.stderr)
        return 2
    dist, site = work / "dist", work / "site"
    py = sys.executable
    try:
        t = time.perf_counter()
        run([py, "-m", "build", "--sdist", "--no-isolation", "--outdir", str(dist), str(ROOT)], quiet=True)
        (sdist,) = dist.glob("cordriver-*.tar.gz")
        run(
            [
                py,
                "-m",
                "pip",
                "wheel",
                "--quiet",
                "--no-deps",
                "--no-build-isolation",
                "-w",
                str(dist),
                str(sdist),
            ]
        )
        (wheel,) = dist.glob("cordriver-*.whl")
        print(f"sdist and wheel built in {time.perf_counter() - t:.1f} s: {sdist.name}, {wheel.name}")
        if shutil.which("auditwheel"):
            run(["auditwheel", "show", str(wheel)])
        run([py, "-m", "pip", "install", "--quiet", "--no-deps", "--target", str(site), str(wheel)])
        env = {**os.environ, "PYTHONPATH": str(site), "PATH": no_compiler_path()}
        env.pop("CC", None)
        env.pop("CXX", None)
        run([py, "-c", SMOKE, str(site)], env=env, cwd=work)
    except (subprocess.CalledProcessError, ValueError) as err:
        print(f"wheel_check: FAILED: {err}", file=sys.stderr)
        return 1
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    print("wheel_check: ok")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
