// Python bindings of the compiled core's forward entry points (registered by core_module.cpp).
#include "bindings.hpp"

void bind_forward(py::module_& m) { (void)m; }
