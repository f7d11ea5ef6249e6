"""Builds the compiled QP core ``cordriver.planning._core`` (C++17, pybind11; sources in
``csrc/``). Everything else about the package is in ``pyproject.toml``. ``pip install -e .``
builds it in place; ``python setup.py build_ext --inplace`` rebuilds it after an edit."""

import os
from glob import glob

from pybind11.setup_helpers import ParallelCompile, Pybind11Extension
from setuptools import setup

ParallelCompile("CORDRIVER_BUILD_JOBS").install()  # the binding files compile side by side

CORE = Pybind11Extension(
    "cordriver.planning._core",
    sources=["csrc/core_module.cpp"]
    + [f"csrc/bind_{part}.cpp" for part in ("forward", "fallback", "backward", "barrier", "testing")],
    include_dirs=["csrc"],
    depends=sorted(glob("csrc/**/*.hpp", recursive=True)),  # a header edit rebuilds the module
    cxx_std=17,
    # -O2 with the dynamic vectorizer cost model: the element-wise loops (Givens rotations,
    # triangular solves with several right-hand sides, axpy updates) run on vector registers,
    # 10-15 % off a small solve; sums keep their order (no -ffast-math), so results are the
    # same bits. -O3 vectorizes alike but grows the code, and the B = 1 call got no faster.
    # CORDRIVER_CXXFLAGS replaces these flags (bench/bench_core_builds.py times builds against each other)
    extra_compile_args=os.environ.get("CORDRIVER_CXXFLAGS", "-O2 -fvect-cost-model=dynamic").split(),
)

setup(ext_modules=[CORE])
