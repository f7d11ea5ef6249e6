"""Build the C++ prototype of the dual active-set solve (bench only, not part of the package).

    python bench/cpp_prototype/build.py [EXTRA_FLAGS ...]

runs ``g++ -O2 -std=c++17 -shared -fPIC`` (then any extra flags, e.g. ``-O3 -march=native``)
on ``dual.cpp`` and writes ``bench/cpp_prototype/build/libdas.so`` (git-ignored) and the
flags it was built with (``libdas.flags``); prints the build time.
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
FLAGS_FILE = HERE / "build" / "libdas.flags"
FLAGS = ("-O2", "-std=c++17", "-shared", "-fPIC")


def build(extra: tuple[str, ...] = (), compiler: str = "g++") -> float:
    """Compile ``dual.cpp`` into ``LIBRARY`` with ``FLAGS`` and ``extra`` (written to a
    temporary name, then moved, so a failed build leaves an existing library intact);
    returns the wall time in seconds."""
    if shutil.which(compiler) is None:
        raise FileNotFoundError(f"{compiler} not found on PATH")
    LIBRARY.parent.mkdir(exist_ok=True)
    tmp = LIBRARY.with_suffix(".so.tmp")
    t0 = time.perf_counter()
    subprocess.run([compiler, *FLAGS, *extra, str(SOURCE), "-o", str(tmp)], check=True)
    seconds = time.perf_counter() - t0
    tmp.replace(LIBRARY)
    FLAGS_FILE.write_text(" ".join((compiler, *FLAGS, *extra)) + "\n")
    return seconds


def built_flags() -> str:
    """The command line the library was built with (empty if unknown)."""
    return FLAGS_FILE.read_text().strip() if FLAGS_FILE.exists() else ""


def main() -> int:
    seconds = build(tuple(sys.argv[1:]))
    print(f"{built_flags()} {SOURCE.name} -> {LIBRARY.relative_to(HERE.parent.parent)}: {seconds:.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
