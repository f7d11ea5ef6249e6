// Python bindings of the compiled core's fallback entry points (registered by core_module.cpp):
// forward_fallback over the layer's buffers and solve_generic_batch on given dense QPs.
#include <string>

#include "bind_buffers.hpp"
#include "bindings.hpp"
#include "cordriver_qp/fallback.hpp"

using namespace cordriver_qp;
using namespace cordriver_bind;

namespace {

// h as an array of A with ndim dimensions (strict: C-contiguous, exact dtype, not converted).
template <class A>
A strict_nd(py::handle h, const char* name, py::ssize_t ndim) {
    A a = strict<A>(h, name);
    if (a.ndim() != ndim) throw py::value_error(std::string(name) + ": wrong number of dimensions");
    return a;
}

// solve_generic_batch(qp, cfg, v, status, iters) with the tuples of numba's call:
// qp = (P, q, G, h, soft, zb), cfg = (use_soft, rho, mus, tol, max_iter, ipm_par),
// v = (z, s, lam, sig, lsig); soft an int64 0 / 1 mask.
void py_solve_generic_batch(const py::tuple& qp, const py::tuple& cfg, const py::tuple& v, ArrI& status,
                            ArrI& iters) {
    need(qp.size() == 6 && cfg.size() == 6 && v.size() == 5, "qp: 6 arrays, cfg: 6 settings, v: 5 arrays");
    ArrD P = strict_nd<ArrD>(qp[0], "P", 3), q = strict_nd<ArrD>(qp[1], "q", 2), G = strict_nd<ArrD>(qp[2], "G", 3);
    ArrD h = strict_nd<ArrD>(qp[3], "h", 2), zb = strict_nd<ArrD>(qp[5], "zb", 2);
    ArrI soft = strict_nd<ArrI>(qp[4], "soft", 1);
    ArrD par = strict_nd<ArrD>(cfg[5], "ipm_par", 1);
    ArrD z = strict_nd<ArrD>(v[0], "z", 2), s = strict_nd<ArrD>(v[1], "s", 2), lam = strict_nd<ArrD>(v[2], "lam", 2);
    ArrD sig = strict_nd<ArrD>(v[3], "sig", 2), lsig = strict_nd<ArrD>(v[4], "lsig", 2);
    const py::ssize_t B = G.shape(0), m = G.shape(1), n = G.shape(2);
    need(P.shape(0) == B && P.shape(1) == n && P.shape(2) == n, "P: (B, n, n)");
    need(q.shape(0) == B && q.shape(1) == n && zb.shape(0) == B && zb.shape(1) == n && z.shape(0) == B &&
             z.shape(1) == n,
         "q, zb, z: (B, n)");
    for (ArrD* a : {&h, &s, &lam, &sig, &lsig})
        need(a->shape(0) == B && a->shape(1) == m, "h, s, lam, sig, lsig: (B, m)");
    need(soft.shape(0) == m, "soft: (m,)");
    need(par.shape(0) == NUM_P, "ipm_par: (NUM_P,)");
    need(status.ndim() == 1 && status.shape(0) == B && iters.ndim() == 1 && iters.shape(0) == B,
         "status, iters: (B,)");
    const GenericBatch batch{ten3_in(P), mat_in(q), ten3_in(G), mat_in(h), vec_in(soft), mat_in(zb)};
    const Settings set{cfg[0].cast<bool>(), cfg[1].cast<double>(), cfg[2].cast<double>(), cfg[3].cast<double>(),
                       cfg[4].cast<i64>(), vec_in(par)};
    const BatchIterate it{mat_out(z), mat_out(s), mat_out(lam), mat_out(sig), mat_out(lsig)};
    const VecI st = vec_out(status), its = vec_out(iters);
    py::gil_scoped_release release;
    solve_generic_batch(batch, set, it, st, its);
}

// forward_fallback(sf, si, fw, iw, b0, b1) over the buffers of forward_chunk; returns the paths
// taken as a tuple (see FallbackPaths).
py::tuple py_forward_fallback(ArrD& sf, ArrI& si, ArrD& fw, ArrI& iw, i64 b0, i64 b1) {
    check_solve(sf, si, fw, iw, b0, b1);
    const Statics st = statics(in(sf), in(si));
    const Work wk = work_views(fw.mutable_data(), iw.mutable_data());
    FallbackPaths p;
    {
        py::gil_scoped_release release;
        p = forward_fallback(st, wk, b0, b1);
    }
    return py::make_tuple(p.samples, p.degenerate_polished, p.hard_ipm, p.slack, p.slack_retry, p.soft_exact,
                          p.sqp);
}

}  // namespace

void bind_fallback(py::module_& m) {
    m.def("forward_fallback", &py_forward_fallback, py::arg("sf").noconvert(), py::arg("si").noconvert(),
          py::arg("fw").noconvert(), py::arg("iw").noconvert(), py::arg("b0"), py::arg("b1"),
          "Finish the samples of [b0, b1) that forward_chunk left over (numba drivers.forward_fallback). Returns "
          "the paths taken: (samples, degenerate_polished, hard_ipm, slack, slack_retry, soft_exact, sqp).");
    m.def("solve_generic_batch", &py_solve_generic_batch, py::arg("qp"), py::arg("cfg"), py::arg("v"),
          py::arg("status").noconvert(), py::arg("iters").noconvert(),
          "The interior point and its polish on each dense QP of a batch (numba drivers.solve_generic_batch); "
          "qp = (P, q, G, h, soft (int64), zb), cfg = (use_soft, rho, mus, tol, max_iter, ipm_par), "
          "v = (z, s, lam, sig, lsig) overwritten, status and iters (B,) written.");
}
