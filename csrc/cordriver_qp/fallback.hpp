// The layer's fallback for the samples the dual active set leaves over (the polish of a
// degenerate active set, the interior point, the slack re-solve, the remaining SQP iterations)
// and the interior point on given dense QP data (tests). A port of the fallback half of
// src/cordriver/planning/_numba/drivers.py (same loops, same order).
#pragma once

#include <utility>

#include "array.hpp"
#include "dual.hpp"
#include "forward.hpp"
#include "ipm.hpp"
#include "iterate.hpp"
#include "linalg.hpp"
#include "shared.hpp"
#include "work.hpp"

namespace cordriver_qp {

// A batch of dense QPs (numba solve_generic_batch's qp): P (B, n, n), q (B, n), G (B, m, n),
// h (B, m), soft (m,) (0 / 1), zb (B, n).
struct GenericBatch {
    Ten3D P;
    MatD q;
    Ten3D G;
    MatD h;
    VecI soft;
    MatD zb;
};

// The primal-dual points of a batch: z (B, n), s, lam, sig, lsig (B, m).
struct BatchIterate {
    MatD z, s, lam, sig, lsig;
};

// ipm_solve on each QP of a batch from the default start, statuses and iteration counts into
// status, iters (B,) (numba drivers.solve_generic_batch).
inline void solve_generic_batch(const GenericBatch& qp, const Settings& cfg, const BatchIterate& v,
                                const VecI& status, const VecI& iters) {
    const i64 B = qp.G.n0, m = qp.G.n1, n = qp.G.n2;
    Owned<i64> lo_buf(m), hi_buf(m), neg_buf(m);
    Owned<double> lp_buf(n * n);
    const VecI lo = lo_buf.vec(), hi = hi_buf.vec(), neg = neg_buf.vec();
    neg.fill(-1);
    const MatD Lp = lp_buf.mat(n, n);
    for (i64 b = 0; b < B; ++b) {
        const MatD G = qp.G[b];
        row_ranges(G, lo, hi);
        const bool lp_ok = factor_p(qp.P[b], Lp);
        const Problem prob{qp.P[b], qp.q[b], dense_ops(G, lo, hi, neg), qp.h[b], qp.soft, qp.zb[b]};
        const Iterate it{v.z[b], v.s[b], v.lam[b], v.sig[b], v.lsig[b]};
        const auto r = ipm_solve(prob, cfg, it, Factor{Lp, lp_ok}, false, 0);
        status[b] = r.first;
        iters[b] = r.second;
    }
}

// Which paths the fallback took, counted over its samples (for tests and diagnostics):
// samples finished, degenerate optima polished, hard interior points, slack re-solves, slack
// re-solves retried from the other start, exact slack re-solves (soft_exact), SQP iterations
// assembled in the fallback.
struct FallbackPaths {
    i64 samples = 0, degenerate_polished = 0, hard_ipm = 0, slack = 0, slack_retry = 0, soft_exact = 0, sqp = 0;
};

// Sample b's QP as the solvers take it (numba drivers._problem).
inline Problem sample_problem(const Statics& st, const Work& wk, i64 b) {
    return Problem{wk.P[b], wk.q[b], sample_ops(st, wk, b), wk.h[b], st.soft, st.zb};
}

// The layer's solver settings, with the soft rows' slack or without (numba drivers._settings).
inline Settings layer_settings(const Statics& st, const Work& wk, bool use_soft) {
    const VecD& fp = st.fpar;
    return Settings{use_soft, fp[F_RHO], fp[F_MUS], fp[F_TOL], wk.ipar[I_MAX_ITER], st.ipm_par};
}

// Sample b's solution arrays as an Iterate (numba drivers._iterate).
inline Iterate sample_iterate(const Work& wk, i64 b) {
    return Iterate{wk.U[b], wk.s[b], wk.lam[b], wk.sig[b], wk.lsig[b]};
}

// Sample b's factor of P (numba drivers._factor).
inline Factor sample_factor(const Work& wk, i64 b) { return Factor{wk.Lp[b], wk.lp_ok[b] != 0}; }

// ipm_solve on sample b: (status, iterations) (numba drivers._ipm).
inline std::pair<i64, i64> sample_ipm(const Statics& st, const Work& wk, i64 b, bool use_soft, bool accept_loose,
                                      i64 init_mode) {
    return ipm_solve(sample_problem(st, wk, b), layer_settings(st, wk, use_soft), sample_iterate(wk, b),
                     sample_factor(wk, b), accept_loose, init_mode);
}

// The rest of the hard QP after the dual active set gave das (numba drivers._hard_after_das):
// a degenerate optimum polished, else the interior point from scratch; (IPM_*, iterations).
inline std::pair<i64, i64> hard_after_das(const Statics& st, const Work& wk, i64 b, i64 das, i64 das_it,
                                          FallbackPaths& paths) {
    if (das == DAS_INFEASIBLE) return {IPM_INFEASIBLE, das_it};
    if (das == DAS_OPTIMAL) return {IPM_CONVERGED, das_it};
    if (das == DAS_DEGENERATE) {
        const bool ok = polish(sample_problem(st, wk, b), layer_settings(st, wk, false), sample_iterate(wk, b),
                               sample_factor(wk, b), static_cast<i64>(st.ipm_par[P_POLISH_ROUNDS]), true)
                            .first;
        if (ok) {
            paths.degenerate_polished += 1;
            return {IPM_CONVERGED, das_it};
        }
    }
    paths.hard_ipm += 1;
    return sample_ipm(st, wk, b, false, false, 0);
}

// The slack re-solve's last resort (numba drivers._soft_exact): the dual active set on its
// explicit form, then the polish, whose point is kept only when it certifies itself.
// (IPM_CONVERGED or IPM_MAX_ITER, steps).
inline std::pair<i64, i64> soft_exact(const Statics& st, const Work& wk, i64 b) {
    const VecD& fp = st.fpar;
    const Iterate v = sample_iterate(wk, b);
    const MatD Lp = wk.Lp[b];
    const i64 max_steps = std::max(wk.ipar[I_AS_STEPS], 4 * (wk.h[b].size() + v.z.size()));
    i64 it = 0;
    const i64 das = soft_dual_active_set(wk.P[b], wk.q[b], wk.G[b], wk.h[b], st.soft, fp[F_RHO], fp[F_MUS], Lp,
                                         max_steps, v, &it);
    if (das != DAS_OPTIMAL && das != DAS_DEGENERATE) return {IPM_MAX_ITER, it};
    OwnedIterate copy(v.z.size(), v.s.size());
    const Iterate& p = copy.v;
    copy_point(p, v);
    const auto pc = polish(sample_problem(st, wk, b), layer_settings(st, wk, true), p, Factor{Lp, true},
                           static_cast<i64>(st.ipm_par[P_POLISH_ROUNDS]), false);
    if (pc.first && pc.second) copy_point(v, p);
    return {IPM_CONVERGED, it};
}

// Sample b's status after its hard QP ended in hard (IPM_*; numba drivers._settle): solved, or
// the slack re-solve (from init mode 1, retried from 0, then solved exactly).
inline void settle(const Statics& st, const Work& wk, i64 b, i64 hard, FallbackPaths& paths) {
    wk.used_soft[b] = 0;
    if (hard == IPM_CONVERGED) {
        wk.status[b] = ST_SOLVED;
        return;
    }
    paths.slack += 1;
    i64 sst = IPM_MAX_ITER;
    const i64 modes[2] = {1, 0};
    for (const i64 init_mode : modes) {
        if (init_mode == 0) paths.slack_retry += 1;
        const auto r = sample_ipm(st, wk, b, true, true, init_mode);
        sst = r.first;
        wk.iters[b] += r.second;
        if (sst == IPM_CONVERGED || sst == IPM_LOOSE) break;
    }
    if (!(sst == IPM_CONVERGED || sst == IPM_LOOSE) && wk.lp_ok[b] != 0) {
        paths.soft_exact += 1;
        const auto r = soft_exact(st, wk, b);
        sst = r.first;
        wk.iters[b] += r.second;
    }
    wk.used_soft[b] = 1;
    wk.status[b] = (sst == IPM_CONVERGED || sst == IPM_LOOSE) ? ST_SLACK : ST_FAILED;
}

// Finish the samples of [b0, b1) that forward_chunk left over (numba drivers.forward_fallback):
// the hard QP beyond the dual active set, the slack re-solve, the remaining SQP iterations and
// the outputs. Returns the paths taken.
inline FallbackPaths forward_fallback(const Statics& st, const Work& wk, i64 b0, i64 b1) {
    FallbackPaths paths;
    for (i64 b = b0; b < b1; ++b) {
        const i64 sqp0 = wk.stage[b];
        if (sqp0 == STAGE_DONE) continue;
        paths.samples += 1;
        i64 das = wk.das_code[b], das_it = wk.das_iters[b];
        for (i64 sqp = sqp0; sqp < wk.ipar[I_SQP] + 1; ++sqp) {
            if (sqp > sqp0) {
                if (wk.status[b] == ST_FAILED) break;
                paths.sqp += 1;
                assemble(st, wk, b, sqp);
                das = run_dual_active_set(st, wk, b, &das_it);
            }
            const auto hard = hard_after_das(st, wk, b, das, das_it, paths);
            wk.iters[b] += hard.second;
            settle(st, wk, b, hard.first, paths);
        }
        wk.stage[b] = STAGE_DONE;
        finish(st, wk, b);
    }
    return paths;
}

}  // namespace cordriver_qp
