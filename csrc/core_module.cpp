// Python module of the compiled corridor-QP core (cordriver.planning._core): the batch entry
// points over the buffers of cordriver.planning.qp, each releasing the GIL so that the layer
// can run chunks of a batch on a few threads.
#include "bindings.hpp"
#include "cordriver_qp/work.hpp"

using namespace cordriver_qp;

PYBIND11_MODULE(_core, m) {
    m.doc() = "The compiled corridor-QP core (C++17): forward, fallback, backward, barrier.";
    m.def(
        "float_size",
        [](i64 B, i64 N, i64 mm, i64 T, i64 D, i64 Kc, i64 K) { return float_size(B, N, mm, T, D, Kc, K); },
        "Length of a solve's float buffer (numba drivers._float_size).");
    bind_forward(m);
    bind_fallback(m);
    bind_backward(m);
    bind_barrier(m);
}
