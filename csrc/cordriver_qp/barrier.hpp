// Compiled solve of the smoothed corridor QP (the log-barrier problem of
// cordriver.planning.smooth) over a chunk [b0, b1) of the batch. A line-by-line port of
// src/cordriver/planning/_numba/barrier.py (same loops, same order, same constants).
//
// For each sample: the continuation in mu (stages to a Newton decrement of STAGE_DECREMENT,
// STAGE_MAX_ITER iterations each, mu divided by CONTINUATION_FACTOR), the final stage to tol /
// max_iter, the Newton step of the Cholesky factor of P + G' diag(d) G (d = mu / s^2 on a hard
// row, phi'' on a soft one), the fraction-to-boundary rule on the hard rows and the Armijo
// backtracking. It returns the solution, the iterations, the convergence flags and the Cholesky
// factor of the Hessian at the solution. The rows are applied through RowOps (dense rows on
// their nonzero range, grouped rows through the basis rows of the condensed dynamics); a
// grouped row whose coefficients do not reproduce its row of G (to GROUP_TOL) is applied
// densely. Serial; the caller runs chunks on threads.
#pragma once

#include <algorithm>
#include <cmath>
#include <limits>

#include "array.hpp"
#include "linalg.hpp"

namespace cordriver_qp {
namespace barrier {

constexpr double ARMIJO = 1e-4;                // sufficient-decrease constant of the line search
constexpr double FRACTION_TO_BOUNDARY = 0.99;  // a step stops this fraction of the way to the nearest hard row
constexpr i64 MAX_HALVINGS = 40;
constexpr double CONTINUATION_FACTOR = 10.0;  // mu is divided by this per continuation stage
constexpr double STAGE_DECREMENT = 1.0;       // Newton decrement at which an intermediate stage ends
constexpr i64 STAGE_MAX_ITER = 25;

// entries of the parameter vector par
enum : i64 { B_MU = 0, B_RHO = 1, B_MU_START = 2, B_TOL = 3, B_MAX_ITER = 4, NUM_B = 5 };

constexpr double GROUP_TOL = 1e-13;  // a grouped row is used if coef x basis matches G's row to this (relative)
constexpr i64 BAD_START = -1;        // iterations of a sample whose start is not strictly inside the hard rows

constexpr double INF = std::numeric_limits<double>::infinity();

// The barrier problems of a batch (numba BarrierBatch): P (B, n, n); q (B, n); G (B, m, n);
// h (B, m); soft (m,) 0 / 1 (rows with a priced slack); z0 (B, n) start strictly inside the
// hard rows; Su (B, N + 1, 4, n) the basis rows; coef (B, m, 3); grp (m,), gt, gc, gk, gb
// (groups,) the row groups of RowOps (grp all -1: every row dense).
struct BarrierBatch {
    Ten3D P;
    MatD q;
    Ten3D G;
    MatD h;
    VecI soft;
    MatD z0;
    Ten4D Su;
    Ten3D coef;
    VecI grp, gt, gc, gk, gb;
};

// The solve's outputs (numba BarrierOut): z (B, n); L (B, n, n) lower Cholesky factor of the
// Hessian at z (zeros above the diagonal); iters (B,) Newton steps of all stages (BAD_START for
// an infeasible start); converged (B,).
struct BarrierOut {
    MatD z;
    Ten3D L;
    VecI iters;
    Vec<bool> converged;
};

// One sample's problem (views) with its rows as RowOps (numba _Sample).
struct Sample {
    MatD P;
    VecD q;
    VecD h;
    VecI soft;
    RowOps ops;
};

// Per-chunk work arrays (numba _Scratch, owning them): r, sg, tt (m,) the row residuals and,
// on the soft rows, the slack parts sigma, t at the last point objective() saw; w, d, gd (m,)
// first and second derivatives of the row terms, G dz; g, gw, dz, trial (n,); M (n, n) the
// Hessian, then its factor; bz, tb (nb,), wb (nb, 3), v (3, n) the basis scratch of the row ops.
struct Scratch {
    Owned<double> r_, sg_, tt_, w_, d_, gd_, g_, gw_, dz_, trial_, M_, bz_, tb_, wb_, v_;
    VecD r, sg, tt, w, d, gd, g, gw, dz, trial;
    MatD M;
    VecD bz, tb;
    MatD wb, v;
    Scratch(i64 m, i64 n, i64 nbas)
        : r_(m), sg_(m), tt_(m), w_(m), d_(m), gd_(m), g_(n), gw_(n), dz_(n), trial_(n), M_(n * n),
          bz_(nbas), tb_(nbas), wb_(nbas * 3), v_(3 * n),
          r(r_.vec()), sg(sg_.vec()), tt(tt_.vec()), w(w_.vec()), d(d_.vec()), gd(gd_.vec()), g(g_.vec()),
          gw(gw_.vec()), dz(dz_.vec()), trial(trial_.vec()), M(M_.mat(n, n)), bz(bz_.vec()), tb(tb_.vec()),
          wb(wb_.mat(nbas, 3)), v(v_.mat(3, n)) {}
};

// r = G z - h (numba _residuals).
inline void residuals(const Sample& S, const Scratch& W, const VecD& z, const VecD& r) {
    ops_gemv(S.ops, z, W.bz, r);
    for (i64 i = 0; i < r.size(); ++i) r[i] -= S.h[i];
}

struct SlackParts {
    double sigma, t;
};

// (sigma, t) of phi_mu(r) without cancellation (numba _slack_parts, as smooth._slack_parts).
inline SlackParts slack_parts(double r, double mu, double rho) {
    const double a = rho * r;
    const double b = 2.0 * mu;
    const double s = std::hypot(a, b);
    const double a_plus_s = a >= 0 ? a + s : b * b / (s - a);
    const double s_minus_a = a <= 0 ? s - a : b * b / (s + a);
    return {(b + a_plus_s) / (2.0 * rho), (b + s_minus_a) / (2.0 * rho)};
}

// The barrier objective at z (inf outside the hard rows); leaves the residuals and the slack
// parts at z in W.r, W.sg, W.tt (numba _objective).
inline double objective(const Sample& S, const Scratch& W, const VecD& z, double mu, double rho) {
    const VecD& r = W.r;
    residuals(S, W, z, r);
    double hard = 0.0;
    double soft = 0.0;
    bool inside = true;
    for (i64 i = 0; i < r.size(); ++i) {
        if (S.soft[i]) {
            const SlackParts sp = slack_parts(r[i], mu, rho);
            W.sg[i] = sp.sigma;
            W.tt[i] = sp.t;
            soft += rho * sp.sigma - mu * (std::log(sp.sigma) + std::log(sp.t));
        } else {
            const double slack = -r[i];
            if (!(slack > 0.0)) inside = false;
            hard += std::log(std::max(slack, 1e-300));
        }
    }
    if (!inside) return INF;
    const i64 n = z.size();
    double quad = 0.0;
    double lin = 0.0;
    for (i64 a = 0; a < n; ++a) {
        double acc = 0.0;
        for (i64 b = 0; b < n; ++b) acc += S.P(a, b) * z[b];
        quad += z[a] * acc;
        lin += S.q[a] * z[a];
    }
    return 0.5 * quad + lin + (-mu * hard) + soft;
}

// W.g = P z + q + G' w and W.M (lower triangle) = P + G' diag(d) G from the residuals and
// slack parts at z that objective() left in W (numba _derivatives).
inline void derivatives(const Sample& S, const VecD& z, double mu, const Scratch& W) {
    for (i64 i = 0; i < W.r.size(); ++i) {
        if (S.soft[i]) {
            const double sigma = W.sg[i], t = W.tt[i];
            W.w[i] = mu / t;
            W.d[i] = mu / (sigma * sigma + t * t);
        } else {
            const double slack = -W.r[i];
            W.w[i] = mu / slack;
            W.d[i] = mu / (slack * slack);
        }
    }
    ops_gemv_t(S.ops, W.w, W.tb, W.gw);
    const i64 n = z.size();
    for (i64 a = 0; a < n; ++a) {
        double acc = 0.0;
        for (i64 b = 0; b < n; ++b) acc += S.P(a, b) * z[b];
        W.g[a] = acc + S.q[a] + W.gw[a];
    }
    ops_form_normal(S.P, S.ops, W.d, W.wb, W.v, W.M);
}

// derivatives() at any z, the objective's pass first (numba _gradient_hessian).
inline void gradient_hessian(const Sample& S, const VecD& z, double mu, double rho, const Scratch& W) {
    objective(S, W, z, mu, rho);
    derivatives(S, z, mu, W);
}

// min(1, FRACTION_TO_BOUNDARY x the longest step along W.dz inside the hard rows); W.r holds
// the residuals at the current point (numba _max_step).
inline double max_step(const Sample& S, const Scratch& W) {
    ops_gemv(S.ops, W.dz, W.bz, W.gd);
    double ratio = INF;
    for (i64 i = 0; i < W.r.size(); ++i)
        if (!S.soft[i] && W.gd[i] > 0.0) ratio = std::min(ratio, -W.r[i] / W.gd[i]);
    return std::min(FRACTION_TO_BOUNDARY * ratio, 1.0);
}

struct Accepted {
    double f;
    bool accepted;
};

// Armijo backtracking from the fraction-to-boundary step along W.dz; on acceptance z moves and
// the new objective is returned with true, else (f, false) (numba _line_search).
inline Accepted line_search(const Sample& S, const VecD& z, double f, double lam2, double mu, double rho,
                            const Scratch& W) {
    double step = max_step(S, W);
    const i64 n = z.size();
    for (i64 h = 0; h < MAX_HALVINGS; ++h) {
        for (i64 a = 0; a < n; ++a) W.trial[a] = z[a] + step * W.dz[a];
        const double ft = objective(S, W, W.trial, mu, rho);
        bool ok = ft <= f - ARMIJO * step * lam2 + 1e-13 * std::abs(f);  // rounding of the objective
        // near the solution the decrease is below rounding: take the (feasible) full step
        ok = ok || (lam2 < 1e-12 && std::isfinite(ft));
        if (ok) {
            z.copy_from(W.trial);
            return {ft, true};
        }
        step = 0.5 * step;
    }
    return {f, false};
}

struct StageResult {
    i64 iters;
    double dec;
    bool factored;
};

// Damped Newton on one mu from z (updated in place); returns the steps taken, the last Newton
// decrement (inf if the Hessian could not be factored) and whether W.M holds the Cholesky
// factor at the final z (the stage ended on the decrement test) (numba _newton_stage).
inline StageResult newton_stage(const Sample& S, const VecD& z, double mu, double rho, double tol, i64 max_iter,
                                const Scratch& W) {
    const i64 n = z.size();
    i64 iters = 0;
    double dec = INF;
    double f = objective(S, W, z, mu, rho);
    for (i64 it = 0; it < max_iter; ++it) {
        // W holds the rows at z: from the objective above or the line search's accepted trial
        derivatives(S, z, mu, W);
        if (!chol(W.M, n)) {
            dec = INF;  // not positive definite (a non-finite row): stops, not converged
            break;
        }
        chol_solve(W.M, W.g, W.dz, n);
        double lam2 = 0.0;
        for (i64 a = 0; a < n; ++a) {
            W.dz[a] = -W.dz[a];
            lam2 -= W.g[a] * W.dz[a];
        }
        dec = lam2 > 0.0 ? std::sqrt(lam2) : (lam2 <= 0.0 ? 0.0 : std::numeric_limits<double>::quiet_NaN());
        if (!(dec > tol)) return {iters, dec, true};
        const Accepted ls = line_search(S, z, f, lam2, mu, rho, W);
        f = ls.f;
        if (!ls.accepted) break;  // a sample whose line search fails stops (not converged)
        iters += 1;
    }
    return {iters, dec, false};
}

struct SampleResult {
    i64 iters;
    bool converged;
};

// The continuation in mu then the final stage; returns (iterations, converged) with W.M the
// Cholesky factor of the Hessian at the solution (numba _solve_sample).
inline SampleResult solve_sample(const Sample& S, const VecD& z, const VecD& par, const Scratch& W) {
    const double mu = par[B_MU], rho = par[B_RHO];
    i64 iters = 0;
    double stage_mu = std::max(mu, par[B_MU_START]);
    while (stage_mu > mu * (1 + 1e-12)) {
        iters += newton_stage(S, z, stage_mu, rho, STAGE_DECREMENT, STAGE_MAX_ITER, W).iters;
        stage_mu = std::max(mu, stage_mu / CONTINUATION_FACTOR);
    }
    const StageResult last = newton_stage(S, z, mu, rho, par[B_TOL], static_cast<i64>(par[B_MAX_ITER]), W);
    if (!last.factored) {
        gradient_hessian(S, z, mu, rho, W);
        chol(W.M, z.size());
    }
    return {iters + last.iters, last.dec <= par[B_TOL]};
}

// Sample b's RowOps; grp gets the batch's groups less the rows whose coefficients do not
// reproduce G (those are applied densely) (numba _sample_ops).
inline RowOps sample_ops(const BarrierBatch& batch, i64 b, const VecI& lo, const VecI& hi, const VecI& grp) {
    const MatD G = batch.G[b];
    const Ten3D Su = batch.Su[b];
    const MatD coef = batch.coef[b];
    row_ranges(G, lo, hi);
    for (i64 i = 0; i < G.rows(); ++i) {
        const i64 g = batch.grp[i];
        grp[i] = g;
        if (g < 0) continue;
        const i64 t = batch.gt[g], c0 = batch.gc[g], kg = batch.gk[g];
        double scale = 1.0;
        double err = 0.0;
        for (i64 a = 0; a < G.cols(); ++a) {
            double acc = 0.0;
            if (a < 2 * t)
                for (i64 k = 0; k < kg; ++k) acc += coef(i, k) * Su(t, c0 + k, a);
            scale = std::max(scale, std::abs(G(i, a)));
            err = std::max(err, std::abs(acc - G(i, a)));
        }
        if (!(err <= GROUP_TOL * scale)) grp[i] = -1;
    }
    return RowOps{G, lo, hi, Su, grp, coef, batch.gt, batch.gc, batch.gk, batch.gb};
}

// Solve samples [b0, b1) of batch into out; par (NUM_B,): mu, rho, mu_start, tol, max_iter
// (numba barrier_chunk).
inline void barrier_chunk(const BarrierBatch& batch, const VecD& par, const BarrierOut& out, i64 b0, i64 b1) {
    const i64 m = batch.G.n1, n = batch.G.n2;
    Owned<i64> lo_(m), hi_(m), grp_(m);
    const VecI lo = lo_.vec(), hi = hi_.vec(), grp = grp_.vec();
    i64 nbas = 1;
    for (i64 g = 0; g < batch.gk.size(); ++g) nbas += batch.gk[g];
    const Scratch W(m, n, nbas);
    for (i64 b = b0; b < b1; ++b) {
        const RowOps ops = sample_ops(batch, b, lo, hi, grp);
        const Sample S{batch.P[b], batch.q[b], batch.h[b], batch.soft, ops};
        const VecD z = out.z[b];
        z.copy_from(batch.z0[b]);
        residuals(S, W, z, W.r);
        bool inside = true;
        for (i64 i = 0; i < m; ++i)
            if (!S.soft[i] && !(W.r[i] < 0.0)) inside = false;
        if (!inside) {
            out.iters[b] = BAD_START;
            out.converged[b] = false;
            out.L[b].fill(0.0);
            continue;
        }
        const SampleResult res = solve_sample(S, z, par, W);
        out.iters[b] = res.iters;
        out.converged[b] = res.converged;
        const MatD L = out.L[b];  // the factor at the solution, for the implicit gradient
        for (i64 a = 0; a < n; ++a)
            for (i64 c = 0; c < n; ++c) L(a, c) = c <= a ? W.M(a, c) : 0.0;
    }
}

}  // namespace barrier
}  // namespace cordriver_qp
