// Python bindings of the compiled core's barrier entry points (registered by core_module.cpp).
#include <string>

#include "bindings.hpp"
#include "cordriver_qp/barrier.hpp"

using namespace cordriver_qp;
using namespace cordriver_bind;

namespace {

// An input's data (read only by the core; the views are of non-const elements) and an output's.
double* fin(const ArrD& a) { return in(a); }
i64* iin(const ArrI& a) { return in(a); }
double* fout(ArrD& a) { return out(a); }

// The row groups must index inside Su, coef and the basis scratch (numba does not check).
void check_groups(const VecI& grp, const VecI& gt, const VecI& gc, const VecI& gk, const VecI& gb, i64 n_t) {
    const i64 ng = gt.size();
    i64 nbas = 0;
    for (i64 g = 0; g < ng; ++g) nbas += gk[g];
    for (i64 i = 0; i < grp.size(); ++i)
        if (grp[i] >= ng) throw py::value_error("barrier_chunk: grp names a group that does not exist");
    for (i64 g = 0; g < ng; ++g)
        if (gt[g] < 0 || gt[g] >= n_t || gc[g] < 0 || gk[g] < 0 || gk[g] > 3 || gc[g] + gk[g] > 4 || gb[g] < 0 ||
            gb[g] + gk[g] > nbas + 1)
            throw py::value_error("barrier_chunk: a row group indexes outside Su or the basis");
}

// barrier_chunk(batch, par, out, b0, b1) with batch = (P, q, G, h, soft, z0, Su, coef, grp, gt, gc, gk,
// gb) and out = (z, L, iters, converged), as numba's BarrierBatch and BarrierOut.
void barrier_chunk_py(const py::tuple& batch_arrays, ArrD& par, const py::tuple& out_arrays, i64 b0, i64 b1) {
    if (batch_arrays.size() != 13 || out_arrays.size() != 4)
        throw py::value_error("barrier_chunk: batch is 13 arrays (P .. gb), out 4 (z, L, iters, converged)");
    const py::tuple& bt = batch_arrays;
    ArrD P = strict<ArrD>(bt[0], "P"), q = strict<ArrD>(bt[1], "q"), G = strict<ArrD>(bt[2], "G");
    ArrD h = strict<ArrD>(bt[3], "h"), z0 = strict<ArrD>(bt[5], "z0"), Su = strict<ArrD>(bt[6], "Su");
    ArrD coef = strict<ArrD>(bt[7], "coef");
    ArrB soft = strict<ArrB>(bt[4], "soft");
    ArrI grp = strict<ArrI>(bt[8], "grp"), gt = strict<ArrI>(bt[9], "gt"), gc = strict<ArrI>(bt[10], "gc");
    ArrI gk = strict<ArrI>(bt[11], "gk"), gb = strict<ArrI>(bt[12], "gb");
    ArrD z = strict<ArrD>(out_arrays[0], "z"), L = strict<ArrD>(out_arrays[1], "L");
    ArrI iters = strict<ArrI>(out_arrays[2], "iters");
    ArrB converged = strict<ArrB>(out_arrays[3], "converged");
    need_shape(G, "G", {-1, -1, -1});
    const i64 B = G.shape(0), m = G.shape(1), n = G.shape(2);
    need_shape(P, "P", {B, n, n});
    need_shape(q, "q", {B, n});
    need_shape(h, "h", {B, m});
    need_shape(soft, "soft", {m});
    need_shape(z0, "z0", {B, n});
    need_shape(Su, "Su", {B, -1, 4, n});
    need_shape(coef, "coef", {B, m, 3});
    need_shape(grp, "grp", {m});
    need_shape(gt, "gt", {-1});
    const i64 ng = gt.shape(0);
    need_shape(gc, "gc", {ng});
    need_shape(gk, "gk", {ng});
    need_shape(gb, "gb", {ng});
    need_shape(par, "par", {barrier::NUM_B});
    need_shape(z, "z", {B, n});
    need_shape(L, "L", {B, n, n});
    need_shape(iters, "iters", {B});
    need_shape(converged, "converged", {B});
    if (!(0 <= b0 && b0 <= b1 && b1 <= B)) throw py::value_error("barrier_chunk: need 0 <= b0 <= b1 <= B");
    const i64 nt = Su.shape(1);
    Owned<i64> soft_i(m);  // the mask as the core's 0 / 1 integers
    const bool* sb = soft.data();
    for (i64 i = 0; i < m; ++i) soft_i.data[i] = sb[i] ? 1 : 0;
    const barrier::BarrierBatch batch{
        {fin(P), B, n, n},       {fin(q), B, n},  {fin(G), B, m, n},     {fin(h), B, m},
        soft_i.vec(),             {fin(z0), B, n}, {fin(Su), B, nt, 4, n}, {fin(coef), B, m, 3},
        {iin(grp), m},           {iin(gt), ng},   {iin(gc), ng},          {iin(gk), ng},
        {iin(gb), ng}};
    check_groups(batch.grp, batch.gt, batch.gc, batch.gk, batch.gb, nt);
    const barrier::BarrierOut out{{fout(z), B, n}, {fout(L), B, n, n}, {iters.mutable_data(), B},
                                  {converged.mutable_data(), B}};
    const VecD pv{fin(par), barrier::NUM_B};
    py::gil_scoped_release release;
    barrier::barrier_chunk(batch, pv, out, b0, b1);
}

}  // namespace

void bind_barrier(py::module_& m) {
    static_assert(sizeof(bool) == 1, "numpy bool arrays are read as C++ bool");
    m.attr("BARRIER_BAD_START") = barrier::BAD_START;
    m.attr("BARRIER_NUM_B") = static_cast<i64>(barrier::NUM_B);
    // the Newton's constants, shared with the torch twin in cordriver.planning.smooth
    m.attr("BARRIER_ARMIJO") = barrier::ARMIJO;
    m.attr("BARRIER_FRACTION_TO_BOUNDARY") = barrier::FRACTION_TO_BOUNDARY;
    m.attr("BARRIER_MAX_HALVINGS") = barrier::MAX_HALVINGS;
    m.attr("BARRIER_CONTINUATION_FACTOR") = barrier::CONTINUATION_FACTOR;
    m.attr("BARRIER_STAGE_DECREMENT") = barrier::STAGE_DECREMENT;
    m.attr("BARRIER_STAGE_MAX_ITER") = barrier::STAGE_MAX_ITER;
    m.def("barrier_chunk", &barrier_chunk_py, py::arg("batch"), py::arg("par").noconvert(), py::arg("out"),
          py::arg("b0"), py::arg("b1"),
          "Solve samples [b0, b1) of the barrier problems (numba barrier.barrier_chunk): batch = (P (B, n, n),\n"
          "q (B, n), G (B, m, n), h (B, m) float64; soft (m,) numpy bool; z0 (B, n); Su (B, N + 1, 4, n);\n"
          "coef (B, m, 3); grp (m,), gt, gc, gk, gb (groups,) int64); par (5,) = mu, rho, mu_start, tol,\n"
          "max_iter; out = (z (B, n), L (B, n, n) float64, iters (B,) int64 (BARRIER_BAD_START for an\n"
          "infeasible start), converged (B,) numpy bool), written. C-contiguous arrays of exactly these\n"
          "dtypes (no conversion: TypeError); shapes and row groups are checked first (ValueError);\n"
          "releases the GIL.");
}
