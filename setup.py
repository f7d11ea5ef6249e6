"""Builds the compiled QP core ``cordriver.planning._core`` (C++17, pybind11; sources in
``csrc/``). Everything else about the package is in ``pyproject.toml``. ``pip install -e .``
builds it in place; ``python setup.py build_ext --inplace`` rebuilds it after an edit."""

from glob import glob

from pybind11.setup_helpers import ParallelCompile, Pybind11Extension
from setuptools import setup

ParallelCompile("CORDRIVER_BUILD_JOBS").install()  # the binding files compile side by side

CORE = Pybind11Extension(
    "cordriver.planning._core",
    sources=["csrc/core_module.cpp"]
    + [f"csrc/bind_{part}.cpp" for part in ("forward", "fallback", "backward", "barrier")],
    include_dirs=["csrc"],
    depends=sorted(glob("csrc/**/*.hpp", recursive=True)),  # a header edit rebuilds the module
    cxx_std=17,
    extra_compile_args=["-O2"],
)

setup(ext_modules=[CORE])
