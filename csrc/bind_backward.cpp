// Python bindings of the compiled core's backward entry points (registered by core_module.cpp).
#include "bindings.hpp"

void bind_backward(py::module_& m) { (void)m; }
