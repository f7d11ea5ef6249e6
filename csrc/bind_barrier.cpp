// Python bindings of the compiled core's barrier entry points (registered by core_module.cpp).
#include "bindings.hpp"

void bind_barrier(py::module_& m) { (void)m; }
