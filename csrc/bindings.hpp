// Shared by the binding files of the compiled core: pybind11, the array types the entry
// points take (C-contiguous float64 / int64 numpy arrays, never converted: a wrong dtype or
// layout is a TypeError, not a silent copy) and the registration functions.
#pragma once

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include "cordriver_qp/array.hpp"

namespace py = pybind11;

using ArrD = py::array_t<double, py::array::c_style>;
using ArrI = py::array_t<std::int64_t, py::array::c_style>;

void bind_forward(py::module_& m);
void bind_fallback(py::module_& m);
void bind_backward(py::module_& m);
void bind_barrier(py::module_& m);
void bind_testing(py::module_& m);
