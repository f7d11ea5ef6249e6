"""Build the C++ prototype of the dual active-set solve (bench only, not part of the package).

    python bench/cpp_prototype/build.py

runs ``g++ -O2 -std=c++17 -shared -fPIC`` on ``dual.cpp`` and writes
``bench/cpp_prototype/build/libdas.so`` (git-ignored); prints the build time.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
SOURCE = HERE / "dual.cpp"
LIBRARY = HERE / "build" / "libdas.so"
FLAGS = ("-O2", "-std=c++17", "-shared", "-fPIC")


def build(compiler: str = "g++") -> float:
    """Compile ``dual.cpp`` into ``LIBRARY`` (written to a temporary name, then moved, so a
    failed build leaves an existing library intact); returns the wall time in seconds."""
    if shutil.which(compiler) is None:
        raise FileNotFoundError(f"{compiler} not found on PATH")
    LIBRARY.parent.mkdir(exist_ok=True)
    tmp = LIBRARY.with_suffix(".so.tmp")
    t0 = time.perf_counter()
    subprocess.run([compiler, *FLAGS, str(SOURCE), "-o", str(tmp)], check=True)
    seconds = time.perf_counter() - t0
    tmp.replace(LIBRARY)
    return seconds


def main() -> int:
    seconds = build()
    print(
        f"g++ {' '.join(FLAGS)} {SOURCE.name} -> {LIBRARY.relative_to(HERE.parent.parent)}: {seconds:.2f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
