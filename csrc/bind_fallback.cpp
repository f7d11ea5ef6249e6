// Python bindings of the compiled core's fallback entry points (registered by core_module.cpp).
#include "bindings.hpp"

void bind_fallback(py::module_& m) { (void)m; }
