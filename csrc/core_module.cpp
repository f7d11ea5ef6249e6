// Python module of the compiled corridor-QP core (cordriver.planning._core): the batch entry
// points over the buffers of cordriver.planning.qp, each releasing the GIL so that the layer
// can run chunks of a batch on a few threads.
#include "bindings.hpp"
#include <utility>

#include "cordriver_qp/dual.hpp"
#include "cordriver_qp/ipm.hpp"
#include "cordriver_qp/shared.hpp"
#include "cordriver_qp/work.hpp"

using namespace cordriver_qp;

namespace {

// Where each field of work_views(fw, iw) starts in its buffer, and its size: the layout as the
// core reads it, which tests/test_core_layout.py compares with cordriver.planning._layout.
py::dict work_layout(ArrD& fw, ArrI& iw) {
    double* f = fw.mutable_data();
    i64* ip = iw.mutable_data();
    const Work w = work_views(f, ip);
    py::dict out;
    auto put = [&out](const char* name, const auto* p, const auto* base, i64 size) {
        out[name] = py::make_tuple(static_cast<i64>(p - base), size);
    };
#define CORDRIVER_F(field, name) put(name, w.field.p, f, w.field.size())
#define CORDRIVER_I(field, name) put(name, w.field.p, ip, w.field.size())
    CORDRIVER_F(x0, "x0"); CORDRIVER_F(uprev, "uprev"); CORDRIVER_F(ref, "ref"); CORDRIVER_F(corr, "corr");
    CORDRIVER_F(Qw, "Qw"); CORDRIVER_F(Rw, "Rw"); CORDRIVER_F(xbar, "xbar"); CORDRIVER_F(ubar, "ubar");
    CORDRIVER_F(Sx, "Sx"); CORDRIVER_F(Su, "Su"); CORDRIVER_F(w, "w"); CORDRIVER_F(Xc, "Xc");
    CORDRIVER_F(P, "P"); CORDRIVER_F(q, "q"); CORDRIVER_F(G, "G"); CORDRIVER_F(h, "h"); CORDRIVER_F(U, "U");
    CORDRIVER_F(s, "s"); CORDRIVER_F(lam, "lam"); CORDRIVER_F(sig, "sig"); CORDRIVER_F(lsig, "lsig");
    CORDRIVER_F(coef, "coef"); CORDRIVER_F(Lp, "Lp"); CORDRIVER_F(cnst, "const"); CORDRIVER_F(off, "off");
    CORDRIVER_F(X, "X"); CORDRIVER_F(traj, "traj"); CORDRIVER_F(roll, "roll"); CORDRIVER_F(obj, "obj");
    CORDRIVER_F(viol, "viol"); CORDRIVER_F(dev, "dev"); CORDRIVER_F(dmove, "dmove");
    CORDRIVER_I(ipar, "ipar"); CORDRIVER_I(used_soft, "used_soft"); CORDRIVER_I(lo, "lo");
    CORDRIVER_I(hi, "hi"); CORDRIVER_I(status, "status"); CORDRIVER_I(iters, "iters");
    CORDRIVER_I(lp_ok, "lp_ok"); CORDRIVER_I(stage, "stage"); CORDRIVER_I(das_code, "das_code");
    CORDRIVER_I(das_iters, "das_iters"); CORDRIVER_I(ok, "ok");
#undef CORDRIVER_F
#undef CORDRIVER_I
    return out;
}

}  // namespace

PYBIND11_MODULE(_core, m) {
    m.doc() = "The compiled corridor-QP core (C++17): forward, fallback, backward, barrier.";
    m.def(
        "float_size",
        [](i64 B, i64 N, i64 mm, i64 T, i64 D, i64 Kc, i64 K) { return float_size(B, N, mm, T, D, Kc, K); },
        "Length of a solve's float buffer (numba drivers._float_size).");
    // the layout constants of work.hpp, read by cordriver.planning._layout
    const std::pair<const char*, i64> constants[] = {
        {"F_DT", F_DT}, {"F_L", F_L}, {"F_AMAX", F_AMAX}, {"F_DMAX", F_DMAX}, {"F_RATE", F_RATE},
        {"F_VMIN", F_VMIN}, {"F_VMAX", F_VMAX}, {"F_RHO", F_RHO}, {"F_MUS", F_MUS}, {"F_TOL", F_TOL},
        {"F_RW0", F_RW0}, {"F_RW1", F_RW1}, {"F_EPS", F_EPS}, {"F_TW0", F_TW0}, {"F_TW1", F_TW1},
        {"NUM_F", NUM_F}, {"I_N", I_N}, {"I_RATE_FIRST", I_RATE_FIRST}, {"I_YAW_MODE", I_YAW_MODE},
        {"I_MAX_ITER", I_MAX_ITER}, {"I_NOMINAL", I_NOMINAL}, {"I_SQP", I_SQP}, {"I_REFINE", I_REFINE},
        {"I_AS_STEPS", I_AS_STEPS}, {"NUM_I", NUM_I}, {"P_EARLY_TOL", P_EARLY_TOL},
        {"P_EARLY_ROUNDS", P_EARLY_ROUNDS}, {"P_POLISH_ROUNDS", P_POLISH_ROUNDS},
        {"P_LOOSE_TOL", P_LOOSE_TOL}, {"P_TIGHT_LOOSE_TOL", P_TIGHT_LOOSE_TOL},
        {"P_STALL_ITERS", P_STALL_ITERS}, {"NUM_P", NUM_P}, {"NOMINAL_CONSTANT", NOMINAL_CONSTANT},
        {"NOMINAL_REFERENCE", NOMINAL_REFERENCE}, {"NOMINAL_GIVEN", NOMINAL_GIVEN},
        {"ST_SOLVED", ST_SOLVED}, {"ST_SLACK", ST_SLACK}, {"ST_FAILED", ST_FAILED},
        {"DAS_NOT_RUN", DAS_NOT_RUN}, {"STAGE_DONE", STAGE_DONE}, {"STATIC_HEADER", STATIC_HEADER},
        {"WORK_HEADER", WORK_HEADER}};
    for (const auto& [name, value] : constants) m.attr(name) = value;
    // the solvers' codes and defaults (ipm.hpp, dual.hpp, shared.hpp), shared with the torch twin
    const std::pair<const char*, i64> codes[] = {
        {"IPM_CONVERGED", IPM_CONVERGED}, {"IPM_INFEASIBLE", IPM_INFEASIBLE}, {"IPM_MAX_ITER", IPM_MAX_ITER},
        {"IPM_NUMERICAL", IPM_NUMERICAL}, {"IPM_LOOSE", IPM_LOOSE}, {"DAS_OPTIMAL", DAS_OPTIMAL},
        {"DAS_INFEASIBLE", DAS_INFEASIBLE}, {"DAS_FAILED", DAS_FAILED}, {"DAS_DEGENERATE", DAS_DEGENERATE},
        {"N_NEWTON_REFINE", N_NEWTON_REFINE}, {"RANGE_REFINE", RANGE_REFINE}};
    for (const auto& [name, value] : codes) m.attr(name) = value;
    m.attr("RANGE_REG") = RANGE_REG;
    m.attr("SHORT_STEP") = SHORT_STEP;
    m.attr("CENTRING") = CENTRING;
    // the interior point's settings vector ipm_par of the defaults (P_* order)
    m.attr("DEFAULT_IPM_PAR") = py::make_tuple(EARLY_POLISH_TOL, static_cast<double>(EARLY_POLISH_ROUNDS),
                                               static_cast<double>(POLISH_ROUNDS), LOOSE_TOL, TIGHT_LOOSE_TOL,
                                               static_cast<double>(STALL_ITERS));
#if defined(__clang__)
    m.attr("COMPILER") = "clang " __clang_version__;
#elif defined(__GNUC__)
    m.attr("COMPILER") = "g++ " __VERSION__;
#else
    m.attr("COMPILER") = "unknown compiler";
#endif
    m.def("work_layout", &work_layout, "Offset and size of each work_views field in its buffer.");
    m.def("int_size", &int_size, "Length of a solve's int buffer for B samples, m rows, ni int parameters.");
    bind_forward(m);
    bind_fallback(m);
    bind_backward(m);
    bind_barrier(m);
    bind_testing(m);
}
