// The layer's common forward over a chunk [b0, b1) of the batch: every sample whose hard QPs
// the dual active-set method settles is finished, the others are marked for the fallback
// (stage >= 0). A line-by-line port of src/cordriver/planning/_numba/drivers.py (_load,
// _assemble, _dual_active_set, _finish, forward_chunk, inputs_ok, work_buffers).
#pragma once

#include <cmath>

#include "array.hpp"
#include "assembly.hpp"
#include "dual.hpp"
#include "linalg.hpp"
#include "shared.hpp"
#include "work.hpp"

namespace cordriver_qp {

// One forward's inputs in the layer's convention (numba drivers.Inputs; float64, rear axle):
// x0 (B, 4), uprev (B, 2), ref (B, T, D), corr (B, Kc, 5); qw, rw the log-weights (1, 4),
// (1, 2) when log_weights, else per sample (B, 4), (B, 2); a given nominal nom_x (B, N+1, 4),
// nom_u (B, N, 2) (read only when mode == NOMINAL_GIVEN); d the state origin ahead of the rear
// axle; mode the nominal (NOMINAL_*).
struct Inputs {
    MatD x0, uprev;
    Ten3D ref, corr;
    MatD qw, rw;
    Ten3D nom_x, nom_u;
    bool log_weights;
    double d;
    i64 mode;
};

// Rows [b0, b1) of a matrix (a contiguous view).
template <class T>
inline Mat<T> row_block(const Mat<T>& a, i64 b0, i64 b1) {
    return {a.p + b0 * a.n1, b1 - b0, a.n1};
}

// Samples [b0, b1) of a 3-tensor (a contiguous view).
template <class T>
inline Ten3<T> row_block(const Ten3<T>& a, i64 b0, i64 b1) {
    return {a.p + b0 * a.n1 * a.n2, b1 - b0, a.n1, a.n2};
}

// Sample b's weights (log-weights exponentiated, or the sample's own) into wk.Qw, wk.Rw.
inline void load_weights(const Inputs& inp, const Work& wk, i64 b) {
    for (i64 j = 0; j < 4; ++j) wk.Qw(b, j) = inp.log_weights ? std::exp(inp.qw(0, j)) : inp.qw(b, j);
    for (i64 j = 0; j < 2; ++j) wk.Rw(b, j) = inp.log_weights ? std::exp(inp.rw(0, j)) : inp.rw(b, j);
}

// Sample b of the inputs into the work arrays: weights, the move to the state origin, the
// start of the solve (numba drivers._load).
inline void load(const Inputs& inp, const Work& wk, i64 b) {
    const i64 N = wk.ipar[I_N];
    for (i64 j = 0; j < 4; ++j) wk.x0(b, j) = inp.x0(b, j);
    for (i64 j = 0; j < 2; ++j) wk.uprev(b, j) = inp.uprev(b, j);
    load_weights(inp, wk, b);
    wk.ref[b].copy_from(inp.ref[b]);
    wk.corr[b].copy_from(inp.corr[b]);
    const bool given = inp.mode == NOMINAL_GIVEN;
    if (given) {
        wk.xbar[b].copy_from(inp.nom_x[b]);
        wk.ubar[b].copy_from(inp.nom_u[b]);
    }
    wk.off(b, 0) = 0.0;
    wk.off(b, 1) = 0.0;
    if (inp.d != 0.0) {
        wk.off(b, 0) = inp.d * std::cos(inp.x0(b, 2));
        wk.off(b, 1) = inp.d * std::sin(inp.x0(b, 2));
        for (i64 j = 0; j < 2; ++j) {
            wk.x0(b, j) += wk.off(b, j);
            for (i64 k = 0; k < wk.T; ++k) wk.ref(b, k, j) += wk.off(b, j);
            if (given)
                for (i64 t = 0; t <= N; ++t) wk.xbar(b, t, j) += wk.off(b, j);
        }
    }
    wk.U[b].fill(0.0);
    wk.sig[b].fill(0.0);
    wk.lsig[b].fill(0.0);
    wk.status[b] = ST_FAILED;
    wk.iters[b] = 0;
    wk.used_soft[b] = 0;
    wk.stage[b] = STAGE_DONE;
}

// The QP of sample b at SQP iteration sqp: the nominal (the configured one, or the rollout of
// the previous solution), the condensed model, the QP data, the rows' nonzero ranges and the
// factor of P (numba drivers._assemble).
inline void assemble(const Statics& st, const Work& wk, i64 b, i64 sqp) {
    const i64 N = wk.ipar[I_N];
    const VecD& fp = st.fpar;
    const double dt = fp[F_DT], L = fp[F_L];
    const VecD x0 = wk.x0[b], U = wk.U[b];
    const MatD xbar = wk.xbar[b], ubar = wk.ubar[b];
    const i64 mode = wk.ipar[I_NOMINAL];
    if (sqp > 0) {
        rollout_sample(x0, U, N, dt, L, xbar);
        for (i64 t = 0; t < N; ++t) {
            ubar(t, 0) = U[2 * t];
            ubar(t, 1) = U[2 * t + 1];
        }
    } else if (mode == NOMINAL_CONSTANT) {
        const VecD up = wk.uprev[b];
        Owned<double> Ut_(2 * N);
        const VecD Ut = Ut_.vec();
        for (i64 t = 0; t < N; ++t) {
            Ut[2 * t] = up[0];
            Ut[2 * t + 1] = up[1];
            ubar(t, 0) = up[0];
            ubar(t, 1) = up[1];
        }
        rollout_sample(x0, Ut, N, dt, L, xbar);
    } else if (mode == NOMINAL_REFERENCE) {
        reference_nominal_sample(x0, wk.ref[b], st.track_steps, N, dt, L, fp[F_AMAX], fp[F_DMAX], xbar, ubar);
    }
    condense_sample(xbar, ubar, N, dt, L, wk.Sx[b], wk.Su[b], wk.w[b]);
    wk.coef[b].fill(0.0);
    wk.cnst[b] = build_sample(st, wk, b, xbar);
    row_ranges(wk.G[b], wk.lo[b], wk.hi[b]);
    wk.lp_ok[b] = factor_p(wk.P[b], wk.Lp[b]) ? 1 : 0;
}

// The hard QP by the dual active-set method when it applies (P factored, steps > 0): the
// DAS_* code or DAS_NOT_RUN, the steps in *iters; sig, lsig zeroed on an optimal or
// degenerate answer (numba drivers._dual_active_set).
inline i64 run_dual_active_set(const Statics& st, const Work& wk, i64 b, i64* iters) {
    if (!(wk.lp_ok[b] != 0 && wk.ipar[I_AS_STEPS] > 0)) {
        *iters = 0;
        return DAS_NOT_RUN;
    }
    const i64 das = dual_active_set(wk.P[b], wk.q[b], sample_ops(st, wk, b), wk.h[b], st.zb, wk.Lp[b],
                                    wk.ipar[I_AS_STEPS], wk.U[b], wk.s[b], wk.lam[b], iters);
    if (das == DAS_OPTIMAL || das == DAS_DEGENERATE) {
        wk.sig[b].fill(0.0);
        wk.lsig[b].fill(0.0);
    }
    return das;
}

// The largest row violation max_i (G_i U - h_i) (0 at least) of sample b (part of numba _finish).
inline double max_violation(const Work& wk, i64 b) {
    const MatD G = wk.G[b];
    const VecD h = wk.h[b], U = wk.U[b];
    const VecI lo = wk.lo[b], hi = wk.hi[b];
    double viol = 0.0;
    for (i64 i = 0; i < G.rows(); ++i) {
        double acc = -h[i];
        for (i64 a = lo[i]; a < hi[i]; ++a) acc += G(i, a) * U[a];
        viol = std::max(viol, acc);
    }
    return viol;
}

// The outputs of sample b: controls kept finite inside the box on failure, the objective, the
// linear-model states, the largest row violation, the exact rollout and its gap to the linear
// model, then the positions moved back from the state origin (numba drivers._finish).
inline void finish(const Statics& st, const Work& wk, i64 b) {
    const i64 N = wk.ipar[I_N], n = 2 * N;
    const VecD& fp = st.fpar;
    const VecD U = wk.U[b], q = wk.q[b];
    const MatD P = wk.P[b], Xc = wk.Xc[b], X = wk.X[b];
    const Ten3D Su = wk.Su[b];
    if (wk.status[b] == ST_FAILED) {
        for (i64 t = 0; t < N; ++t) {
            const double a = U[2 * t];
            U[2 * t] = std::min(std::max(std::isfinite(a) ? a : 0.0, -fp[F_AMAX]), fp[F_AMAX]);
            const double d = U[2 * t + 1];
            U[2 * t + 1] = std::min(std::max(std::isfinite(d) ? d : 0.0, -fp[F_DMAX]), fp[F_DMAX]);
        }
    }
    double obj = wk.cnst[b];
    for (i64 a = 0; a < n; ++a) {
        double acc = 0.0;
        for (i64 c = 0; c < n; ++c) acc += P(a, c) * U[c];
        obj += U[a] * (0.5 * acc + q[a]);
    }
    for (i64 t = 1; t <= N; ++t)
        for (i64 i = 0; i < 4; ++i) {
            double acc = Xc(t, i);
            for (i64 a = 0; a < 2 * t; ++a) acc += Su(t, i, a) * U[a];
            X(t - 1, i) = acc;
        }
    const double viol = max_violation(wk, b);
    Owned<double> Xr_(4 * (N + 1));
    const MatD Xr = Xr_.mat(N + 1, 4);
    rollout_sample(wk.x0[b], U, N, fp[F_DT], fp[F_L], Xr);
    double dev = 0.0;
    for (i64 t = 1; t <= N; ++t) {
        const double dx = Xr(t, 0) - X(t - 1, 0), dy = Xr(t, 1) - X(t - 1, 1);
        dev = std::max(dev, std::sqrt(dx * dx + dy * dy));
    }
    if (wk.used_soft[b] && wk.status[b] == ST_SLACK) {
        // the soft solve met the hard rows: the problem was feasible after all
        double maxsig = 0.0;
        for (i64 i = 0; i < wk.m; ++i)
            if (st.soft[i]) maxsig = std::max(maxsig, wk.sig(b, i));
        if (viol <= 1e-7 && maxsig <= 1e-7) wk.status[b] = ST_SOLVED;
    }
    wk.obj[b] = obj;
    wk.viol[b] = viol;
    wk.dev[b] = dev;
    const MatD roll = wk.roll[b];
    for (i64 t = 0; t < N; ++t) {
        for (i64 j = 0; j < 4; ++j) roll(t, j) = Xr(t + 1, j);
        for (i64 j = 0; j < 2; ++j) {
            X(t, j) -= wk.off(b, j);
            roll(t, j) -= wk.off(b, j);
        }
    }
    for (i64 k = 0; k < wk.K; ++k)
        for (i64 j = 0; j < 2; ++j) wk.traj(b, k, j) = X((k + 1) * st.knot_every - 1, j);
}

// True when every entry of a is finite (numba drivers._finite2 / _finite3 on a flat view).
inline bool all_finite(const double* a, i64 size) {
    for (i64 i = 0; i < size; ++i)
        if (!std::isfinite(a[i])) return false;
    return true;
}

// Fused whole-batch input check (numba drivers.inputs_ok): 0 when some entry is non-finite, a
// corridor size is negative or a weight is not positive, else 1, or 2 when additionally some
// |uprev[b, 1]| > dmax.
inline i64 inputs_ok(const MatD& x0, const MatD& uprev, const Ten3D& ref, const Ten3D& corr, const MatD& Qw,
                     const MatD& Rw, double dmax) {
    if (!(all_finite(x0.p, x0.size()) && all_finite(uprev.p, uprev.size()) && all_finite(Qw.p, Qw.size()) &&
          all_finite(Rw.p, Rw.size()) && all_finite(ref.p, ref.size()) && all_finite(corr.p, corr.size())))
        return 0;
    for (i64 b = 0; b < corr.n0; ++b)
        for (i64 k = 0; k < corr.n1; ++k)
            if (!(corr(b, k, 3) >= 0.0 && corr(b, k, 4) >= 0.0)) return 0;
    for (i64 i = 0; i < Qw.size(); ++i)
        if (!(Qw.p[i] > 0.0)) return 0;
    for (i64 i = 0; i < Rw.size(); ++i)
        if (!(Rw.p[i] > 0.0)) return 0;
    bool clip = false;
    for (i64 b = 0; b < uprev.rows(); ++b)
        if (std::abs(uprev(b, 1)) > dmax) clip = true;
    return clip ? 2 : 1;
}

// The layer's forward on samples [b0, b1) (numba drivers.forward_chunk): the samples whose
// every hard QP the dual active-set method solves are finished; the others stop at the SQP
// iteration that needs more (stage, das_code, das_iters, for the fallback). With check, a
// chunk whose input inputs_ok does not pass as 1 is not solved. Returns that code (1 without
// check); the samples left over in *pending.
inline i64 forward_chunk(const Inputs& inp, bool check, const Statics& st, const Work& wk, i64 b0, i64 b1,
                         i64* pending) {
    *pending = 0;
    for (i64 b = b0; b < b1; ++b) load_weights(inp, wk, b);
    if (check) {
        const i64 code = inputs_ok(row_block(inp.x0, b0, b1), row_block(inp.uprev, b0, b1), row_block(inp.ref, b0, b1),
                                   row_block(inp.corr, b0, b1), row_block(wk.Qw, b0, b1), row_block(wk.Rw, b0, b1),
                                   st.fpar[F_DMAX]);
        if (code != 1) return code;
    }
    for (i64 b = b0; b < b1; ++b) {
        load(inp, wk, b);
        for (i64 sqp = 0; sqp <= wk.ipar[I_SQP]; ++sqp) {
            assemble(st, wk, b, sqp);
            i64 it = 0;
            const i64 das = run_dual_active_set(st, wk, b, &it);
            if (das != DAS_OPTIMAL) {
                wk.stage[b] = sqp;
                wk.das_code[b] = das;
                wk.das_iters[b] = it;
                break;
            }
            wk.iters[b] += it;
            wk.used_soft[b] = 0;
            wk.status[b] = ST_SOLVED;
        }
        if (wk.stage[b] == STAGE_DONE)
            finish(st, wk, b);
        else
            *pending += 1;
    }
    return 1;
}

// The sizes of a solve's buffers (numba drivers.work_buffers): the header's
// (B, N, m, T, D, Kc, K, len(ipar)) from si, the int array of pack_statics.
struct WorkShape {
    i64 B, N, m, T, D, Kc, K, ni;
    i64 float_len() const { return float_size(B, N, m, T, D, Kc, K); }
    i64 int_len() const { return int_size(B, m, ni); }
};

inline WorkShape work_shape(i64 B, i64 T, i64 D, i64 Kc, const i64* si) {
    const i64* st_ipar = si + STATIC_HEADER;
    const i64 N = st_ipar[I_N], m = si[4], ke = si[7];
    return {B, N, m, T, D, Kc, N / ke, si[1]};
}

// Write the header, the call's ipar (nominal mode) and the state-origin move into buffers of
// work_shape's lengths (the rest stays uninitialised, as numba drivers.work_buffers leaves it).
inline void init_work_buffers(const WorkShape& ws, i64 mode, double d, const i64* si, double* fw, i64* iw) {
    const i64 head[WORK_HEADER] = {ws.B, ws.N, ws.m, ws.T, ws.D, ws.Kc, ws.K, ws.ni};
    for (i64 i = 0; i < WORK_HEADER; ++i) iw[i] = head[i];
    const Work wk = work_views(fw, iw);
    for (i64 i = 0; i < ws.ni; ++i) wk.ipar[i] = si[STATIC_HEADER + i];
    wk.ipar[I_NOMINAL] = mode;
    wk.dmove[0] = d;
    // a sample no forward_chunk has run reads as failed and finished: the fallback and the
    // backward skip it instead of reading its uninitialised rows
    wk.status.fill(ST_FAILED);
    wk.stage.fill(STAGE_DONE);
}

}  // namespace cordriver_qp
