// Primal-dual interior point (Mehrotra predictor-corrector) and the active-set polish of the
// compiled QP core. A line-by-line port of src/cordriver/planning/_numba/ipm.py (same loops,
// same order, same constants); factor_p, certifies_infeasible, classify and range_solve are
// in shared.hpp.
#pragma once

#include <algorithm>
#include <cmath>
#include <utility>

#include "array.hpp"
#include "iterate.hpp"
#include "linalg.hpp"
#include "shared.hpp"
#include "work.hpp"

namespace cordriver_qp {

// status codes of one IPM run (numba ipm.IPM_*)
enum : i64 { IPM_CONVERGED = 0, IPM_INFEASIBLE = 1, IPM_MAX_ITER = 2, IPM_NUMERICAL = 3, IPM_LOOSE = 4,
             IPM_POLISHED = 5 };  // IPM_POLISHED: internal, converged through a certified early polish

constexpr double EARLY_POLISH_TOL = 10.0;  // polish attempts at every iteration once the merit is below this
constexpr i64 EARLY_POLISH_ROUNDS = 2;     // active-set rounds of an early polish attempt
constexpr double SHORT_STEP = 0.1;         // below this step length the centring direction is tried as well
constexpr double CENTRING = 0.5;
constexpr i64 STALL_ITERS = 3;             // stop when the merit has not improved for this many iterations
constexpr double LOOSE_TOL = 1e-4;         // a best merit below this is accepted if the polish is certified
constexpr double TIGHT_LOOSE_TOL = 1e-6;   // ... or below this if the polish is merely feasible, not worse
constexpr i64 POLISH_ROUNDS = 6;           // primal-dual active-set rounds of the polish
constexpr i64 N_NEWTON_REFINE = 1;         // refinement steps of each Newton solve

// One QP  min 1/2 z'Pz + q'z  s.t.  Gz <= h  (numba ipm.Problem): P (n, n), q (n,), the rows
// ops (ops.G, ops.lo, ops.hi the dense rows and their nonzero ranges), h (m,), the soft-row
// mask soft (m,) (0 / 1) and the control box zb (n,) (|z| <= zb on the feasible set).
struct Problem {
    MatD P;
    VecD q;
    RowOps ops;
    VecD h;
    VecI soft;
    VecD zb;
};

// How a QP is solved (numba ipm.Settings): use_soft (the soft rows get their priced slack),
// the slack's price rho sig + mus/2 sig^2, the interior point's tolerance and iteration limit,
// its settings vector ipm_par (NUM_P,) (P_* indices).
struct Settings {
    bool use_soft;
    double rho, mus, tol;
    i64 max_iter;
    VecD ipm_par;
};

// A search direction (dz, dlam, ds, dsig, dlsig): the shape of an Iterate.
using Direction = Iterate;

// The scratch of one interior-point run (numba _ipm_arrays), owning its arrays: the residuals
// (rz, rp, rsg, Gz), the scaling (D, Dt, isv, ilv, isg, ikap, ra, rb), the search direction d
// and the predictor's (or centring) direction da, and the solves' scratch
// (bs, Wg, Vg, M, rhs, rc1, rc2, xi, tt, Gdz, ddz).
struct IpmArrays {
    Owned<double> buf;
    VecD rz, rp, rsg, Gz;
    VecD D, Dt, isv, ilv, isg, ikap, ra, rb;
    Direction d, da;
    VecD bs;
    MatD Wg, Vg, M;
    VecD rhs, rc1, rc2, xi, tt, Gdz, ddz;
    static i64 size(i64 n, i64 m, i64 nbas) { return 8 * n + 24 * m + 4 * nbas + n * n; }
    IpmArrays(i64 n, i64 m, i64 nbas) : buf(size(n, m, nbas), true) {
        Cutter<double> c{buf.data, 0};
        rz = c.vec(n), rp = c.vec(m), rsg = c.vec(m), Gz = c.vec(m);
        D = c.vec(m), Dt = c.vec(m), isv = c.vec(m), ilv = c.vec(m), isg = c.vec(m), ikap = c.vec(m);
        ra = c.vec(m), rb = c.vec(m);
        d = Direction{c.vec(n), c.vec(m), c.vec(m), c.vec(m), c.vec(m)};
        da = Direction{c.vec(n), c.vec(m), c.vec(m), c.vec(m), c.vec(m)};
        bs = c.vec(nbas), Wg = c.mat(nbas, 3), Vg = c.mat(3, n), M = c.mat(n, n);
        rhs = c.vec(n), rc1 = c.vec(m), rc2 = c.vec(m), xi = c.vec(m), tt = c.vec(m), Gdz = c.vec(m);
        ddz = c.vec(n);
        isg.fill(1.0);
    }
};

// The point's five arrays, owned (the numba code's np.empty per array).
struct OwnedIterate {
    Owned<double> buf;
    Iterate v;
    OwnedIterate(i64 n, i64 m) : buf(n + 4 * m) {
        Cutter<double> c{buf.data, 0};
        v = Iterate{c.vec(n), c.vec(m), c.vec(m), c.vec(m), c.vec(m)};
    }
};

// dst = src for the five arrays of an iterate (numba _copy_point).
inline void copy_point(const Iterate& dst, const Iterate& src) {
    dst.z.copy_from(src.z);
    dst.s.copy_from(src.s);
    dst.lam.copy_from(src.lam);
    dst.sig.copy_from(src.sig);
    dst.lsig.copy_from(src.lsig);
}

inline bool is_soft_row(const Problem& qp, const Settings& cfg, i64 i) { return cfg.use_soft && qp.soft[i] != 0; }

// Newton direction d at the iterate v for the complementarity right-hand sides rc1, rc2 of
// wk, with n_ref refinement steps (numba _newton; the slack eliminated free of cancellation).
inline void newton(const Problem& qp, const Settings& cfg, const Iterate& v, IpmArrays& wk, const Direction& d,
                   i64 n_ref) {
    const MatD& P = qp.P;
    const RowOps& ops = qp.ops;
    const i64 n = P.rows(), m = ops.m();
    for (i64 i = 0; i < m; ++i) {
        const double base = wk.D[i] * wk.rp[i] - wk.rc1[i] * wk.isv[i];
        if (is_soft_row(qp, cfg, i)) {
            const double other = wk.rsg[i] + wk.rc2[i] * wk.isg[i];
            wk.xi[i] = base * wk.ra[i] + other * wk.rb[i];
            wk.tt[i] = wk.rb[i] * wk.rp[i] - (wk.rc1[i] * wk.isv[i] + other) * wk.ikap[i];
        } else {
            wk.xi[i] = base;
        }
    }
    ops_gemv_t(ops, wk.xi, wk.bs, wk.rhs);
    for (i64 a = 0; a < n; ++a) wk.rhs[a] = -wk.rz[a] - wk.rhs[a];
    chol_solve(wk.M, wk.rhs, d.z, n);
    ops_gemv(ops, d.z, wk.bs, wk.Gdz);
    for (i64 i = 0; i < m; ++i) {
        if (is_soft_row(qp, cfg, i))
            d.lam[i] = wk.D[i] * wk.ra[i] * wk.Gdz[i] + wk.xi[i];
        else
            d.lam[i] = wk.D[i] * (wk.Gdz[i] + wk.rp[i]) - wk.rc1[i] * wk.isv[i];
    }
    // iterative refinement of the unreduced first block  P dz + G'dlam = -rz
    for (i64 r = 0; r < n_ref; ++r) {
        ops_gemv_t(ops, d.lam, wk.bs, wk.rhs);
        for (i64 a = 0; a < n; ++a) {
            double acc = wk.rhs[a] + wk.rz[a];
            for (i64 b = 0; b < n; ++b) acc += P(a, b) * d.z[b];
            wk.rhs[a] = -acc;
        }
        chol_solve(wk.M, wk.rhs, wk.ddz, n);
        for (i64 a = 0; a < n; ++a) d.z[a] += wk.ddz[a];
        ops_gemv(ops, wk.ddz, wk.bs, wk.xi);
        for (i64 i = 0; i < m; ++i) {
            wk.Gdz[i] += wk.xi[i];
            if (is_soft_row(qp, cfg, i))
                d.lam[i] += wk.D[i] * wk.ra[i] * wk.xi[i];
            else
                d.lam[i] += wk.D[i] * wk.xi[i];
        }
    }
    for (i64 i = 0; i < m; ++i) {
        if (is_soft_row(qp, cfg, i)) {
            d.sig[i] = wk.rb[i] * wk.Gdz[i] + wk.tt[i];
            d.lsig[i] = (-wk.rc2[i] - v.lsig[i] * d.sig[i]) * wk.isg[i];
        } else {
            d.sig[i] = 0.0;
            d.lsig[i] = 0.0;
        }
        d.s[i] = (-wk.rc1[i] - v.s[i] * d.lam[i]) * wk.ilv[i];
    }
}

// The largest step along dx keeping x >= 0 (rows with mask[i] only when use_mask; numba _max_step).
inline double max_step(const VecD& x, const VecD& dx, const VecI& mask, bool use_mask) {
    double alpha = 1.0e300;
    for (i64 i = 0; i < x.size(); ++i) {
        if (use_mask && !mask[i]) continue;
        if (dx[i] < 0.0) {
            const double a = -x[i] / dx[i];
            if (a < alpha) alpha = a;
        }
    }
    return alpha;
}

// The largest step along d keeping s, lam (and the soft rows' sig, lsig) nonnegative
// (numba _ipm_max_step).
inline double ipm_max_step(const VecI& soft, bool use_soft, const Iterate& v, const Direction& d) {
    double alpha = std::min(max_step(v.s, d.s, soft, false), max_step(v.lam, d.lam, soft, false));
    if (use_soft)
        alpha = std::min(std::min(alpha, max_step(v.sig, d.sig, soft, true)), max_step(v.lsig, d.lsig, soft, true));
    return alpha;
}

// Phase 1, the starting point (numba _ipm_start): solve (P + G'G) z = -q + G'h, shift s and
// lam to at least 1 (init_mode 1: z = 0 instead); false when P + G'G does not factor.
inline bool ipm_start(const Problem& qp, const Settings& cfg, const Iterate& v, IpmArrays& wk, i64 init_mode) {
    const RowOps& ops = qp.ops;
    const VecD& h = qp.h;
    const double rho = cfg.rho, mus = cfg.mus;
    const i64 n = qp.P.rows(), m = ops.m();
    for (i64 i = 0; i < m; ++i) wk.D[i] = 1.0;
    ops_form_normal(qp.P, ops, wk.D, wk.Wg, wk.Vg, wk.M);
    if (!chol(wk.M, n)) return false;
    ops_gemv_t(ops, h, wk.bs, wk.rhs);
    for (i64 a = 0; a < n; ++a) wk.rhs[a] -= qp.q[a];
    chol_solve(wk.M, wk.rhs, v.z, n);
    ops_gemv(ops, v.z, wk.bs, wk.Gz);
    double smin = 1.0e300, lmin = 1.0e300;
    for (i64 i = 0; i < m; ++i) {
        const double r = h[i] - wk.Gz[i];
        if (is_soft_row(qp, cfg, i)) {
            v.sig[i] = std::max(-r, 0.0) + 1.0;
            v.s[i] = r + v.sig[i];
        } else {
            v.sig[i] = 0.0;
            v.s[i] = r;
        }
        v.lam[i] = -r;
        smin = std::min(smin, v.s[i]);
        lmin = std::min(lmin, v.lam[i]);
    }
    if (smin <= 1e-8)
        for (i64 i = 0; i < m; ++i) v.s[i] += 1.0 - smin;
    if (lmin <= 1e-8)
        for (i64 i = 0; i < m; ++i) v.lam[i] += 1.0 - lmin;
    for (i64 i = 0; i < m; ++i)
        v.lsig[i] = is_soft_row(qp, cfg, i) ? std::max(rho + mus * v.sig[i] - v.lam[i], 1.0) : 0.0;
    if (init_mode == 1) {
        for (i64 a = 0; a < n; ++a) v.z[a] = 0.0;
        for (i64 i = 0; i < m; ++i) {
            const double r = h[i];
            if (is_soft_row(qp, cfg, i)) {
                v.sig[i] = std::max(-r, 0.0) + 1.0;
                v.s[i] = std::max(r + v.sig[i], 1.0);
                v.lam[i] = 0.5 * rho;
                v.lsig[i] = 0.5 * rho + mus * v.sig[i];
            } else {
                v.s[i] = std::max(r, 1.0);
                v.lam[i] = 1.0;
            }
        }
    }
    return true;
}

// The residual check of one iteration (numba _ipm_residuals' return tuple).
struct Residuals {
    bool finite;
    double merit, gap, obj;
};

// Phase 2, the KKT residuals at v into wk (rz dual, rp primal, rsg slack prices), the merit
// (largest scaled residual or the gap), the gap and the objective (numba _ipm_residuals).
inline Residuals ipm_residuals(const Problem& qp, const Settings& cfg, const Iterate& v, IpmArrays& wk, double hn,
                               double qn) {
    const MatD& P = qp.P;
    const RowOps& ops = qp.ops;
    const double rho = cfg.rho, mus = cfg.mus;
    const i64 n = P.rows(), m = ops.m();
    ops_gemv(ops, v.z, wk.bs, wk.Gz);
    ops_gemv_t(ops, v.lam, wk.bs, wk.rz);
    double obj = 0.0, dscale = qn;
    for (i64 a = 0; a < n; ++a) {
        double acc = 0.0;
        for (i64 b = 0; b < n; ++b) acc += P(a, b) * v.z[b];
        obj += v.z[a] * (0.5 * acc + qp.q[a]);
        dscale = std::max(std::max(dscale, std::abs(acc)), std::abs(wk.rz[a]));
        wk.rz[a] += acc + qp.q[a];
    }
    double pres = 0.0, sres = 0.0, gap = 0.0;
    for (i64 i = 0; i < m; ++i) {
        wk.rp[i] = wk.Gz[i] + v.s[i] - qp.h[i];
        gap += v.s[i] * v.lam[i];
        if (is_soft_row(qp, cfg, i)) {
            wk.rp[i] -= v.sig[i];
            wk.rsg[i] = rho + mus * v.sig[i] - v.lam[i] - v.lsig[i];
            gap += v.sig[i] * v.lsig[i];
            obj += v.sig[i] * (rho + 0.5 * mus * v.sig[i]);
            sres = std::max(sres, std::abs(wk.rsg[i]));
        }
        pres = std::max(pres, std::abs(wk.rp[i]));
    }
    double dres = 0.0;
    for (i64 a = 0; a < n; ++a) dres = std::max(dres, std::abs(wk.rz[a]));
    const bool finite = std::isfinite(gap) && std::isfinite(pres) && std::isfinite(dres);
    double merit = std::max(pres / (1.0 + hn), dres / (1.0 + dscale));
    merit = std::max(std::max(merit, sres / (1.0 + rho)), gap);
    return {finite, merit, gap, obj};
}

inline std::pair<bool, bool> polish(const Problem& qp, const Settings& cfg, const Iterate& v, const Factor& fac,
                                    i64 rounds, bool early);

// Phase 3, the early polish (numba _ipm_early_polish): a certified polish of `rounds` rounds
// ends the run (true); not retried while the row classification is the one that failed.
inline bool ipm_early_polish(const Problem& qp, const Settings& cfg, const Iterate& v, const Factor& fac,
                             i64 rounds, const VecI& typ_now, const VecI& typ_fail) {
    classify(qp.soft, cfg.use_soft, v.s, v.lam, v.sig, v.lsig, typ_now);
    bool retry = false;
    for (i64 i = 0; i < typ_now.size(); ++i) {
        if (typ_now[i] != typ_fail[i]) {
            retry = true;
            break;
        }
    }
    if (!retry) return false;
    const bool ok = polish(qp, cfg, v, fac, rounds, true).first;
    if (!ok) typ_fail.copy_from(typ_now);
    return ok;
}

// Phase 4, the scaling of the Newton system and the Cholesky factor of P + G' diag(Dt) G in
// wk.M (a tiny diagonal shift and one retry when that fails; numba _ipm_scaling).
inline bool ipm_scaling(const Problem& qp, const Settings& cfg, const Iterate& v, IpmArrays& wk) {
    const i64 n = qp.P.rows();
    const double mus = cfg.mus;
    for (i64 i = 0; i < qp.ops.m(); ++i) {
        wk.isv[i] = 1.0 / v.s[i];
        wk.ilv[i] = 1.0 / v.lam[i];
        wk.D[i] = v.lam[i] * wk.isv[i];
        if (is_soft_row(qp, cfg, i)) {
            wk.isg[i] = 1.0 / v.sig[i];
            const double dsg = v.lsig[i] * wk.isg[i];
            const double ik = 1.0 / (mus + dsg + wk.D[i]);
            wk.ikap[i] = ik;
            wk.ra[i] = (mus + dsg) * ik;
            wk.rb[i] = wk.D[i] * ik;
            wk.Dt[i] = wk.D[i] * wk.ra[i];
        } else {
            wk.Dt[i] = wk.D[i];
        }
    }
    ops_form_normal(qp.P, qp.ops, wk.Dt, wk.Wg, wk.Vg, wk.M);
    if (chol(wk.M, n)) return true;
    ops_form_normal(qp.P, qp.ops, wk.Dt, wk.Wg, wk.Vg, wk.M);
    double dmax = 0.0;
    for (i64 a = 0; a < n; ++a) dmax = std::max(dmax, wk.M(a, a));
    for (i64 a = 0; a < n; ++a) wk.M(a, a) += 1e-12 * dmax;
    return chol(wk.M, n);
}

// Phase 5, Mehrotra's predictor (numba _ipm_predictor): the affine direction wk.da and the
// centring parameter sigma = (gap_affine / gap)^3 clipped to [0, 1], returned.
inline double ipm_predictor(const Problem& qp, const Settings& cfg, const Iterate& v, IpmArrays& wk, double gap) {
    const i64 m = qp.ops.m();
    const Direction& da = wk.da;
    for (i64 i = 0; i < m; ++i) {
        wk.rc1[i] = v.s[i] * v.lam[i];
        wk.rc2[i] = is_soft_row(qp, cfg, i) ? v.sig[i] * v.lsig[i] : 0.0;
    }
    newton(qp, cfg, v, wk, da, 0);
    const double alpha = std::min(1.0, ipm_max_step(qp.soft, cfg.use_soft, v, da));
    double gap_a = 0.0;
    for (i64 i = 0; i < m; ++i) {
        gap_a += (v.s[i] + alpha * da.s[i]) * (v.lam[i] + alpha * da.lam[i]);
        if (is_soft_row(qp, cfg, i)) gap_a += (v.sig[i] + alpha * da.sig[i]) * (v.lsig[i] + alpha * da.lsig[i]);
    }
    double sigma = 0.0;
    if (gap > 0) {
        const double r = gap_a / gap;
        sigma = r * (r * r);
    }
    return std::min(std::max(sigma, 0.0), 1.0);
}

// Phase 6, the corrector (numba _ipm_corrector): the combined direction wk.d (target sigma mu
// plus the second-order term), or the centring direction when that allows a longer step than
// one below SHORT_STEP. Returns the largest feasible step length along wk.d.
inline double ipm_corrector(const Problem& qp, const Settings& cfg, const Iterate& v, IpmArrays& wk, double sigma,
                            double mu) {
    const i64 m = qp.ops.m();
    const Direction &d = wk.d, &da = wk.da;
    for (i64 i = 0; i < m; ++i) {
        wk.rc1[i] = v.s[i] * v.lam[i] + da.s[i] * da.lam[i] - sigma * mu;
        if (is_soft_row(qp, cfg, i)) wk.rc2[i] = v.sig[i] * v.lsig[i] + da.sig[i] * da.lsig[i] - sigma * mu;
    }
    newton(qp, cfg, v, wk, d, N_NEWTON_REFINE);
    double alpha = ipm_max_step(qp.soft, cfg.use_soft, v, d);
    if (alpha < SHORT_STEP) {
        for (i64 i = 0; i < m; ++i) {
            wk.rc1[i] = v.s[i] * v.lam[i] - CENTRING * mu;
            if (is_soft_row(qp, cfg, i)) wk.rc2[i] = v.sig[i] * v.lsig[i] - CENTRING * mu;
        }
        newton(qp, cfg, v, wk, da, N_NEWTON_REFINE);
        const double alpha_c = ipm_max_step(qp.soft, cfg.use_soft, v, da);
        if (alpha_c > alpha) {
            alpha = alpha_c;
            copy_point(d, da);
        }
    }
    return alpha;
}

// Phase 7, the line search (numba _ipm_step): the step eta alpha (at most 1) along wk.d,
// fraction to the boundary eta in [0.99, 0.9999], applied to v.
inline void ipm_step(const Problem& qp, const Settings& cfg, const Iterate& v, const Direction& d, double alpha,
                     double mu, double obj, i64 ms) {
    const i64 m = qp.ops.m();
    const double mm = static_cast<double>(m + ms);
    double eta = std::max(0.99, 1.0 - 10.0 * mu / (1.0 + std::abs(obj) / mm));
    eta = std::min(eta, 0.9999);
    alpha = std::min(1.0, eta * alpha);
    for (i64 a = 0; a < qp.P.rows(); ++a) v.z[a] += alpha * d.z[a];
    for (i64 i = 0; i < m; ++i) {
        v.s[i] += alpha * d.s[i];
        v.lam[i] += alpha * d.lam[i];
        if (is_soft_row(qp, cfg, i)) {
            v.sig[i] += alpha * d.sig[i];
            v.lsig[i] += alpha * d.lsig[i];
        }
    }
}

// The outcome of one interior-point run: IPM_* status, iterations, merit.
struct IpmResult {
    i64 status, it;
    double merit;
};

// Primal-dual interior point (Mehrotra) for  min 1/2 z'Pz + q'z  s.t.  Gz <= h, the soft rows
// with their priced slack when cfg.use_soft (numba _ipm_core): v gets the best iterate.
inline IpmResult ipm_core(const Problem& qp, const Settings& cfg, const Iterate& v, const Factor& fac,
                          i64 init_mode) {
    const i64 n = qp.P.rows(), m = qp.ops.m();
    IpmArrays wk(n, m, qp.ops.basis_size());
    double hn = 0.0, qn = 0.0;
    for (i64 i = 0; i < m; ++i) hn = std::max(hn, std::abs(qp.h[i]));
    for (i64 a = 0; a < n; ++a) qn = std::max(qn, std::abs(qp.q[a]));
    i64 ms = 0;
    if (cfg.use_soft)
        for (i64 i = 0; i < m; ++i)
            if (qp.soft[i]) ms += 1;
    if (!ipm_start(qp, cfg, v, wk, init_mode)) return {IPM_NUMERICAL, 0, 1.0e300};
    OwnedIterate best_v(n, m);
    const Iterate& vB = best_v.v;
    double best = 1.0e300;
    i64 best_it = 0, status = IPM_MAX_ITER;
    const double early_tol = cfg.ipm_par[P_EARLY_TOL], loose_tol = cfg.ipm_par[P_LOOSE_TOL];
    const i64 early_rounds = static_cast<i64>(cfg.ipm_par[P_EARLY_ROUNDS]);
    const i64 stall_iters = static_cast<i64>(cfg.ipm_par[P_STALL_ITERS]);
    Owned<i64> typ_now_buf(m, true), typ_fail_buf(m);
    const VecI typ_now = typ_now_buf.vec(), typ_fail = typ_fail_buf.vec();
    typ_fail.fill(-1);
    i64 it = 0;
    for (i64 k = 0; k < cfg.max_iter + 1; ++k) {
        it = k;
        const Residuals r = ipm_residuals(qp, cfg, v, wk, hn, qn);
        if (!r.finite) {
            status = IPM_NUMERICAL;
            break;
        }
        if (r.merit < best) {
            best = r.merit;
            best_it = it;
            copy_point(vB, v);
        }
        if (r.merit <= cfg.tol) break;
        if (r.merit <= early_tol && ipm_early_polish(qp, cfg, v, fac, early_rounds, typ_now, typ_fail))
            return {IPM_POLISHED, it, r.merit};
        if (it == cfg.max_iter || (best <= loose_tol && it - best_it >= stall_iters)) break;
        if (!cfg.use_soft && it >= 2 && certifies_infeasible(qp.ops, qp.h, qp.zb, v.lam, hn, wk.bs, wk.rhs))
            return {IPM_INFEASIBLE, it, best};
        const double mu = r.gap / static_cast<double>(m + ms);
        if (!ipm_scaling(qp, cfg, v, wk)) {
            status = IPM_NUMERICAL;
            break;
        }
        const double sigma = ipm_predictor(qp, cfg, v, wk, r.gap);
        const double alpha = ipm_corrector(qp, cfg, v, wk, sigma, mu);
        ipm_step(qp, cfg, v, wk.d, alpha, mu, r.obj, ms);
    }
    if (best < 1.0e300) copy_point(v, vB);
    if (best <= cfg.tol)
        status = IPM_CONVERGED;
    else if (best <= loose_tol)
        status = IPM_LOOSE;
    else if (status != IPM_NUMERICAL)
        status = IPM_MAX_ITER;
    return {status, it, best};
}

// The objective at z with the soft rows' penalty; Gz gets the rows G z (numba _soft_objective).
inline double soft_objective(const Problem& qp, const Settings& cfg, const VecD& z, const VecD& Gz) {
    const MatD& P = qp.P;
    const i64 n = P.rows();
    double f = 0.0;
    for (i64 a = 0; a < n; ++a) {
        double acc = 0.0;
        for (i64 b = 0; b < n; ++b) acc += P(a, b) * z[b];
        f += z[a] * (0.5 * acc + qp.q[a]);
    }
    gemv_rows(qp.ops.G, qp.ops.lo, qp.ops.hi, z, Gz);
    if (cfg.use_soft) {
        for (i64 i = 0; i < qp.ops.m(); ++i) {
            if (qp.soft[i]) {
                const double v = Gz[i] - qp.h[i];
                if (v > 0.0) f += v * (cfg.rho + 0.5 * cfg.mus * v);
            }
        }
    }
    return f;
}

// Equality-constrained QP of an active set (numba _eq_solve): rows typ == 1 as equalities,
// typ == 2 as their penalty rho v + mus/2 v^2; zp the solution, nu (per row) the minimum-norm
// multipliers; the factor fac of P used when it exists and no row is at its penalty.
inline bool eq_solve(const Problem& qp, double rho, double mus, const VecI& typ, const VecD& zp, const VecD& nu,
                     const Factor& fac) {
    const MatD& P = qp.P;
    const MatD& G = qp.ops.G;
    const VecI &lo = qp.ops.lo, &hi = qp.ops.hi;
    const i64 n = P.rows(), m = G.rows();
    Owned<double> qe_buf(n);
    const VecD qe = qe_buf.vec();
    qe.copy_from(qp.q);
    i64 k = 0, k2 = 0;
    for (i64 i = 0; i < m; ++i) {
        if (typ[i] == 1)
            k += 1;
        else if (typ[i] == 2)
            k2 += 1;
    }
    Owned<double> pf_buf(n * n);
    MatD Pf = fac.L;
    if (!(k2 == 0 && fac.ok)) {
        Owned<double> d_buf(m, true);
        const VecD d = d_buf.vec();
        for (i64 i = 0; i < m; ++i) {
            if (typ[i] == 2) {
                d[i] = mus;
                const double cc = rho - mus * qp.h[i];
                for (i64 a = lo[i]; a < hi[i]; ++a) qe[a] += cc * G(i, a);
            }
        }
        Pf = pf_buf.mat(n, n);
        form_normal(P, G, lo, hi, d, Pf);
        if (!chol(Pf, n)) return false;
    }
    Owned<i64> aidx_buf(k);
    Owned<double> c_buf(k), nua_buf(k);
    const VecI Aidx = aidx_buf.vec();
    const VecD c = c_buf.vec(), nuA = nua_buf.vec();
    i64 j = 0;
    for (i64 i = 0; i < m; ++i) {
        if (typ[i] == 1) {
            Aidx[j] = i;
            c[j] = qp.h[i];
            j += 1;
        }
    }
    for (i64 a = 0; a < n; ++a) qe[a] = -qe[a];
    if (!range_solve(Pf, G, lo, hi, Aidx, qe, c, zp, nuA, RANGE_REFINE)) return false;
    for (i64 i = 0; i < m; ++i) nu[i] = 0.0;
    for (i64 jj = 0; jj < k; ++jj) nu[Aidx[jj]] = nuA[jj];
    return true;
}

// The flags of one polish update (numba _polish_update's return tuple).
struct PolishUpdate {
    bool finite, feasible, changed;
};

// One active-set update of polish from the rows Gz and multipliers nu of an equality solve
// (numba _polish_update): violated inactive rows in, negative multipliers out, soft rows with
// a multiplier above rho to the penalty, penalty rows no longer violated back (typ in place).
inline PolishUpdate polish_update(const Problem& qp, const Settings& cfg, const VecD& Gz, const VecD& nu,
                                  const VecI& typ, double ptol, double ntol) {
    bool feasible = true, changed = false, finite = true;
    for (i64 i = 0; i < typ.size(); ++i) {
        const double v = Gz[i] - qp.h[i];
        if (!std::isfinite(v)) {
            finite = false;
            break;
        }
        const bool soft = is_soft_row(qp, cfg, i);
        if (typ[i] == 0) {
            if (v > ptol) {
                if (!soft) feasible = false;
                typ[i] = 1;
                changed = true;
            }
        } else if (typ[i] == 1) {
            if (v > ptol && !soft) feasible = false;
            if (nu[i] < -ntol) {
                typ[i] = 0;
                changed = true;
            } else if (soft && nu[i] > cfg.rho + ntol) {
                typ[i] = 2;
                changed = true;
            }
        } else {
            if (v < -ptol) {
                typ[i] = 1;
                changed = true;
            }
        }
    }
    return {finite, feasible, changed};
}

// Interior-point variables consistent with the polished active set typ_best at the polished
// z, multipliers the polish's nu_best (numba _polish_point).
inline void polish_point(const Problem& qp, const Settings& cfg, const Iterate& v, const VecD& nu_best,
                         const VecI& typ_best, const VecD& Gz) {
    const double rho = cfg.rho, mus = cfg.mus;
    gemv_rows(qp.ops.G, qp.ops.lo, qp.ops.hi, v.z, Gz);
    for (i64 i = 0; i < qp.ops.m(); ++i) {
        const double r = Gz[i] - qp.h[i];
        const bool soft = is_soft_row(qp, cfg, i);
        if (typ_best[i] == 1) {
            v.s[i] = 0.0;
            v.lam[i] = std::max(nu_best[i], 0.0);
            if (soft) {
                v.sig[i] = 0.0;
                v.lsig[i] = std::max(rho - v.lam[i], 0.0);
            }
        } else if (typ_best[i] == 2) {
            v.s[i] = 0.0;
            v.sig[i] = std::max(r, 0.0);
            v.lam[i] = rho + mus * v.sig[i];
            v.lsig[i] = 0.0;
        } else {
            v.s[i] = std::max(-r, 1e-300);
            v.lam[i] = 0.0;
            if (soft) {
                v.sig[i] = 0.0;
                v.lsig[i] = rho;
            }
        }
    }
}

// The polish's arrays (numba polish's np.empty / np.zeros), owned.
struct PolishArrays {
    Owned<double> fbuf;
    Owned<i64> ibuf;
    VecD zp, nu, Gz, zbest, nu_best;
    VecI typ, typ_best, typ_prev;
    PolishArrays(i64 n, i64 m) : fbuf(3 * n + 3 * m, true), ibuf(3 * m, true) {
        Cutter<double> c{fbuf.data, 0};
        zp = c.vec(n), nu = c.vec(m), Gz = c.vec(m), zbest = c.vec(n), nu_best = c.vec(m);
        Cutter<i64> ci{ibuf.data, 0};
        typ = ci.vec(m), typ_best = ci.vec(m), typ_prev = ci.vec(m);
    }
};

// Active-set polish of an interior-point iterate (numba polish): a few primal-dual active-set
// rounds from the iterate's active set until it is consistent (certified); otherwise the best
// feasible candidate not worse than the iterate. An early attempt accepts only a certified
// point. Returns (accepted, certified); v is overwritten only when accepted.
inline std::pair<bool, bool> polish(const Problem& qp, const Settings& cfg, const Iterate& v, const Factor& fac,
                                    i64 rounds, bool early) {
    const i64 n = qp.P.rows(), m = qp.ops.m();
    PolishArrays pa(n, m);
    classify(qp.soft, cfg.use_soft, v.s, v.lam, v.sig, v.lsig, pa.typ);
    double hn = 0.0;
    for (i64 i = 0; i < m; ++i) hn = std::max(hn, std::abs(qp.h[i]));
    const double ptol = 1e-10 * (1.0 + hn);
    double f_best = 0.0;
    if (!early) {
        const double f_old = soft_objective(qp, cfg, v.z, pa.Gz);
        f_best = f_old + 1e-12 * (1.0 + std::abs(f_old));
    }
    bool have_best = false, certified = false;
    for (i64 round = 0; round < rounds; ++round) {
        if (early) {
            i64 k = 0;
            for (i64 i = 0; i < m; ++i)
                if (pa.typ[i] == 1) k += 1;
            if (k > n) break;
        }
        if (!eq_solve(qp, cfg.rho, cfg.mus, pa.typ, pa.zp, pa.nu, fac)) break;
        double numax = 0.0;
        for (i64 i = 0; i < m; ++i)
            if (pa.typ[i] == 1) numax = std::max(numax, std::abs(pa.nu[i]));
        const double ntol = 1e-8 * (1.0 + numax);
        gemv_rows(qp.ops.G, qp.ops.lo, qp.ops.hi, pa.zp, pa.Gz);
        pa.typ_prev.copy_from(pa.typ);
        const PolishUpdate up = polish_update(qp, cfg, pa.Gz, pa.nu, pa.typ, ptol, ntol);
        if (!up.finite) break;
        if (up.feasible) {
            // a consistent active set satisfies the KKT conditions: optimal
            bool take;
            if (early) {
                take = !up.changed;
            } else {
                const double f_new = soft_objective(qp, cfg, pa.zp, pa.Gz);
                take = f_new <= f_best || !up.changed;
                if (take) f_best = f_new;
            }
            if (take) {
                pa.zbest.copy_from(pa.zp);
                pa.nu_best.copy_from(pa.nu);
                pa.typ_best.copy_from(pa.typ_prev);
                have_best = true;
                certified = !up.changed;
            }
        }
        if (!up.changed) break;
    }
    if (have_best) {
        v.z.copy_from(pa.zbest);
        polish_point(qp, cfg, v, pa.nu_best, pa.typ_best, pa.Gz);
        return {true, certified};
    }
    return {false, false};
}

// Interior point followed by an active-set polish (numba ipm_solve): (status, iterations);
// IPM_CONVERGED when the merit reached tol, or the loose tolerance with a certified polish
// (or the tight loose tolerance and accepted); IPM_LOOSE only with accept_loose.
inline std::pair<i64, i64> ipm_solve(const Problem& qp, const Settings& cfg, const Iterate& v, const Factor& fac,
                                     bool accept_loose, i64 init_mode) {
    const IpmResult r = ipm_core(qp, cfg, v, fac, init_mode);
    i64 st = r.status;
    if (st == IPM_POLISHED) return {IPM_CONVERGED, r.it};
    if (st == IPM_CONVERGED || st == IPM_LOOSE) {
        const auto pc = polish(qp, cfg, v, fac, static_cast<i64>(cfg.ipm_par[P_POLISH_ROUNDS]), false);
        if (st == IPM_LOOSE) {
            if (pc.first && (pc.second || r.merit <= cfg.ipm_par[P_TIGHT_LOOSE_TOL]))
                st = IPM_CONVERGED;
            else if (!accept_loose)
                st = IPM_MAX_ITER;
        }
    }
    return {st, r.it};
}

}  // namespace cordriver_qp
