// Shared by the binding files of the compiled core: pybind11, the array types the entry
// points take (C-contiguous float64 / int64 numpy arrays, never converted: a wrong dtype or
// layout is a TypeError, not a silent copy) and the registration functions.
#pragma once

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <initializer_list>
#include <string>

#include "cordriver_qp/array.hpp"

namespace py = pybind11;

using ArrD = py::array_t<double, py::array::c_style>;
using ArrI = py::array_t<std::int64_t, py::array::c_style>;
using ArrB = py::array_t<bool, py::array::c_style>;

namespace cordriver_bind {

using cordriver_qp::i64;

// ValueError(what) unless ok (what: a literal, nothing is built on success).
inline void need(bool ok, const char* what) {
    if (!ok) throw py::value_error(what);
}

// a has the shape want (entries -1: any extent); a ValueError naming the array otherwise.
inline void need_shape(const py::array& a, const char* name, std::initializer_list<i64> want) {
    bool ok = a.ndim() == static_cast<py::ssize_t>(want.size());
    py::ssize_t d = 0;
    for (const i64 w : want) {
        ok = ok && (w < 0 || a.shape(d) == w);
        ++d;
    }
    if (ok) return;
    std::string got, exp;
    for (py::ssize_t k = 0; k < a.ndim(); ++k) got += std::to_string(a.shape(k)) + ",";
    for (const i64 w : want) exp += (w < 0 ? std::string("*") : std::to_string(w)) + ",";
    throw py::value_error(std::string(name) + ": shape (" + got + ") where (" + exp + ") is needed");
}

// h as an array of A (C-contiguous, exactly A's dtype), never converted: a TypeError otherwise.
template <class A>
A strict(py::handle h, const char* name) {
    if (!A::check_(h)) throw py::type_error(std::string(name) + ": a C-contiguous array of the exact dtype is needed");
    return py::reinterpret_borrow<A>(h);
}

// The data of an input (read through data(): a read-only array is fine, the core never writes
// it) and of an output (mutable_data(): a read-only array is an error).
template <class T>
T* in(const py::array_t<T, py::array::c_style>& a) {
    return const_cast<T*>(a.data());
}
template <class T>
T* out(py::array_t<T, py::array::c_style>& a) {
    return a.mutable_data();
}

// Views of whole arrays (their own shapes).
template <class T>
cordriver_qp::Vec<T> vec_in(const py::array_t<T, py::array::c_style>& a) {
    return {in(a), static_cast<i64>(a.size())};
}
template <class T>
cordriver_qp::Vec<T> vec_out(py::array_t<T, py::array::c_style>& a) {
    return {out(a), static_cast<i64>(a.size())};
}
inline cordriver_qp::MatD mat_in(const ArrD& a) { return {in(a), a.shape(0), a.shape(1)}; }
inline cordriver_qp::MatD mat_out(ArrD& a) { return {out(a), a.shape(0), a.shape(1)}; }
inline cordriver_qp::Ten3D ten3_in(const ArrD& a) { return {in(a), a.shape(0), a.shape(1), a.shape(2)}; }
inline cordriver_qp::Ten3D ten3_out(ArrD& a) { return {out(a), a.shape(0), a.shape(1), a.shape(2)}; }

}  // namespace cordriver_bind

void bind_forward(py::module_& m);
void bind_fallback(py::module_& m);
void bind_backward(py::module_& m);
void bind_barrier(py::module_& m);
void bind_testing(py::module_& m);
