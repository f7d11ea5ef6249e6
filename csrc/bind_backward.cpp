// Python bindings of the compiled core's backward entry points (registered by core_module.cpp):
// backward_chunk, backward_batch, log_weight_grads, grad_size (the ports of numba drivers.backward_chunk,
// log_weight_grads, grad_size). Every array is taken as it is (no conversion: a wrong dtype,
// layout or size is an error) and the GIL is released around the compute.
#include <algorithm>
#include <string>
#include <vector>

#include "bind_buffers.hpp"
#include "bindings.hpp"
#include "cordriver_qp/backward.hpp"

using namespace cordriver_qp;
using namespace cordriver_bind;

namespace {

// backward_chunk(g_traj, g_controls, g_states, sf, si, fw, iw, gb, log_weights, b0, b1).
py::tuple backward_chunk_py(const ArrD& g_traj, const ArrD& g_controls, const ArrD& g_states, const ArrD& sf,
                            const ArrI& si, ArrD& fw, ArrI& iw, ArrD& gb, bool log_weights, i64 b0, i64 b1) {
    const WorkShape ws = check_solve(sf, si, fw, iw, b0, b1);
    const i64 B = ws.B, N = ws.N, K = ws.K;
    need_shape(gb, "gb", {grad_size(iw.data())});
    need_shape(g_traj, "g_traj", {B, K, 2});
    need_shape(g_controls, "g_controls", {B, N, 2});
    need_shape(g_states, "g_states", {B, N, 4});
    const Ten3D gt = ten3_in(g_traj), gc = ten3_in(g_controls), gs = ten3_in(g_states);
    double* fwp = fw.mutable_data();
    i64* iwp = iw.mutable_data();
    double* gbp = gb.mutable_data();
    const bool whole = log_weights && b0 == 0 && b1 == B;
    ArrD gq(std::vector<py::ssize_t>{1, 4}), grw(std::vector<py::ssize_t>{1, 2});
    bool all_ok;
    {
        py::gil_scoped_release release;
        all_ok = backward_chunk(gt, gc, gs, const_cast<double*>(sf.data()), const_cast<i64*>(si.data()), fwp, iwp,
                                gbp, b0, b1);
        if (whole) {
            const Grads gr = grad_views(gbp, iwp);
            log_weight_grads(gr.Qw, gr.Rw, work_views(fwp, iwp), MatD{gq.mutable_data(), 1, 4},
                             MatD{grw.mutable_data(), 1, 2});
        }
    }
    if (!whole) return py::make_tuple(all_ok, py::none(), py::none());
    return py::make_tuple(all_ok, gq, grw);
}

// An output gradient as backward_chunk takes it: g as a C-contiguous float64 array (converted
// when it is not one, as np.ascontiguousarray(g, dtype=np.float64) would), or zeros of shape
// (n0, n1, n2) for None.
ArrD grad_or_zeros(const py::object& g, i64 n0, i64 n1, i64 n2) {
    if (g.is_none()) {
        ArrD z(std::vector<py::ssize_t>{n0, n1, n2});
        std::fill(z.mutable_data(), z.mutable_data() + z.size(), 0.0);
        return z;
    }
    ArrD a = py::array_t<double, py::array::c_style | py::array::forcecast>::ensure(g);
    if (!a) throw py::error_already_set();
    return a;
}

// backward_batch(g_traj, g_controls, g_states, sf, si, fw, iw, log_weights): backward_chunk on the
// whole batch into a new gradient buffer (a gradient None: zero), in one call; returns all_ok and
// the views of grad_views (x0, uprev, ref, corr, Qw, Rw, Tw), Qw and Rw replaced by the
// log-weights' gradients (4,), (2,) when log_weights.
py::tuple backward_batch_py(const py::object& g_traj, const py::object& g_controls, const py::object& g_states,
                            const ArrD& sf, const ArrI& si, ArrD& fw, ArrI& iw, bool log_weights) {
    check_work(fw, iw);  // the header read here; backward_chunk_py checks the rest
    const i64* w = iw.data();
    const i64 B = w[0], N = w[1], T = w[3], D = w[4], Kc = w[5], K = w[6];
    const ArrD gt_a = grad_or_zeros(g_traj, B, K, 2);
    const ArrD gc_a = grad_or_zeros(g_controls, B, N, 2);
    const ArrD gs_a = grad_or_zeros(g_states, B, N, 4);
    ArrD gb(grad_size(w));
    const py::tuple r = backward_chunk_py(gt_a, gc_a, gs_a, sf, si, fw, iw, gb, log_weights, 0, B);
    const py::ssize_t sizes[7][3] = {{B, 4, 0}, {B, 2, 0}, {B, T, D}, {B, Kc, 5}, {B, 4, 0}, {B, 2, 0}, {B, 2, 0}};
    py::tuple out(8);
    out[0] = r[0];
    double* p = gb.mutable_data();
    for (int k = 0; k < 7; ++k) {
        const py::ssize_t* sh = sizes[k];
        std::vector<py::ssize_t> shape(sh, sh + (sh[2] ? 3 : 2));
        out[1 + k] = ArrD(shape, p, gb);
        p += sh[0] * sh[1] * (sh[2] ? sh[2] : 1);
    }
    if (log_weights) {  // r[1], r[2]: (1, 4), (1, 2)
        out[5] = ArrD(std::vector<py::ssize_t>{4}, r[1].cast<ArrD>().data(), r[1]);
        out[6] = ArrD(std::vector<py::ssize_t>{2}, r[2].cast<ArrD>().data(), r[2]);
    }
    return out;
}

// log_weight_grads(gQ, gR, fw, iw) -> (gq (1, 4), grw (1, 2)).
py::tuple log_weight_grads_py(const ArrD& gQ, const ArrD& gR, ArrD& fw, ArrI& iw) {
    const i64 B = check_work(fw, iw).B;
    const i64* w = iw.data();
    need_shape(gQ, "gQ", {B, 4});
    need_shape(gR, "gR", {B, 2});
    const MatD q = mat_in(gQ), r = mat_in(gR);
    ArrD gq(std::vector<py::ssize_t>{1, 4}), grw(std::vector<py::ssize_t>{1, 2});
    double* fwp = const_cast<double*>(fw.data());
    i64* iwp = const_cast<i64*>(w);
    {
        py::gil_scoped_release release;
        log_weight_grads(q, r, work_views(fwp, iwp), MatD{gq.mutable_data(), 1, 4}, MatD{grw.mutable_data(), 1, 2});
    }
    return py::make_tuple(gq, grw);
}

}  // namespace

void bind_backward(py::module_& m) {
    m.def("backward_chunk", &backward_chunk_py, py::arg("g_traj").noconvert(), py::arg("g_controls").noconvert(),
          py::arg("g_states").noconvert(), py::arg("sf").noconvert(), py::arg("si").noconvert(),
          py::arg("fw").noconvert(), py::arg("iw").noconvert(), py::arg("gb").noconvert(), py::arg("log_weights"),
          py::arg("b0"), py::arg("b1"),
          "Adjoint of the forward on samples [b0, b1) into the gradient buffer gb (numba "
          "drivers.backward_chunk): (all_ok, gq (1, 4), grw (1, 2)), the log-weights' gradients "
          "when log_weights and the chunk is the whole batch, else (all_ok, None, None).");
    m.def("backward_batch", &backward_batch_py, py::arg("g_traj"), py::arg("g_controls"), py::arg("g_states"),
          py::arg("sf").noconvert(), py::arg("si").noconvert(), py::arg("fw").noconvert(), py::arg("iw").noconvert(),
          py::arg("log_weights"),
          "backward_chunk on the whole batch into a new gradient buffer, in one call (a gradient None: zero, "
          "else converted to C-contiguous float64 where it is not): (all_ok, x0, uprev, ref, corr, Qw, Rw, Tw), "
          "the gradient views as grad_views cuts them, Qw and Rw the log-weights' gradients (4,), (2,) when "
          "log_weights.");
    m.def("log_weight_grads", &log_weight_grads_py, py::arg("gQ").noconvert(), py::arg("gR").noconvert(),
          py::arg("fw").noconvert(), py::arg("iw").noconvert(),
          "Per-sample weight gradients gQ (B, 4), gR (B, 2) as those of the log-weights (1, 4), "
          "(1, 2) (numba drivers.log_weight_grads).");
    m.def(
        "grad_size",
        [](const ArrI& iw) {
            need(iw.ndim() == 1 && iw.size() >= WORK_HEADER, "iw: a solve's int buffer with its header");
            return grad_size(iw.data());
        },
        py::arg("iw").noconvert(), "Length of backward_chunk's gradient buffer (numba drivers.grad_size).");
}
