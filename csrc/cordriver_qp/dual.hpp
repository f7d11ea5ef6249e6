// Dual active-set method (Goldfarb-Idnani) for the hard QP, and the slack re-solve written
// out as a plain QP for it: a line-by-line port of src/cordriver/planning/_numba/dual.py
// (same loops, same order; see its docstring for the method). Started from the tested bench
// prototype bench/cpp_prototype/dual.cpp, on the core's views and RowOps.
#pragma once

#include <algorithm>
#include <cmath>
#include <limits>

#include "array.hpp"
#include "iterate.hpp"
#include "linalg.hpp"
#include "shared.hpp"

namespace cordriver_qp {

// results of dual_active_set (numba dual.DAS_*)
enum : i64 { DAS_OPTIMAL = 0, DAS_INFEASIBLE = 1, DAS_FAILED = 2, DAS_DEGENERATE = 3 };

constexpr double DEPENDENT_TOL = 1e-24;     // |d2|^2 <= this * |d|^2: the new row depends on the active rows
constexpr double FEAS_TOL = 1e-11;          // rows count as violated above this * (1 + |h|_inf)
constexpr double ACCEPT_FEAS_TOL = 1e-10;   // a result is accepted up to this violation * (1 + |h|_inf)
constexpr double STATIONARITY_TOL = 1e-9;   // ... and this stationarity residual, relative to the gradient
constexpr i64 REFINE_STEPS = 1;             // Newton refinement steps of the final KKT system
constexpr double ACTIVE_TOL = 1e-9;         // an inactive row with slack below this * (1 + |h|_inf) is active too
constexpr i64 NONFINITE = -2;               // most_violated's answer when a row's violation is not finite

// The method's factorization and active set (numba dual._Factors): JT (n, n) = J' (row j is
// column j of J), R (n, n) the upper triangle of J' N_A, act (n,) the active rows in order,
// inA (m,) 0 / 1, u (n + 1,) their multipliers (the last: the row being added).
struct DasFactors {
    MatD JT, R;
    VecI act, inA;
    VecD u;
};

// Work vectors of one solve (numba dual._Scratch): bs the basis products, d (n,) J' n_p, r (n,)
// the dual direction, zd (n,) the primal direction, Gz (m,) G z.
struct DasScratch {
    VecD bs, d, r, zd, Gz;
};

// The memory of one solve: the factors, the scratch and the row scales ginv (m,).
struct DasStore {
    Owned<double> JT_, R_, u_, bs_, d_, r_, zd_, Gz_, ginv_;
    Owned<i64> act_, inA_;
    i64 n;
    DasStore(i64 n_, i64 m, i64 nbas)
        : JT_(n_ * n_, true), R_(n_ * n_, true), u_(n_ + 1, true), bs_(nbas), d_(n_), r_(n_), zd_(n_), Gz_(m),
          ginv_(m), act_(n_), inA_(m, true), n(n_) {}
    DasFactors factors() const { return {JT_.mat(n, n), R_.mat(n, n), act_.vec(), inA_.vec(), u_.vec()}; }
    DasScratch scratch() const { return {bs_.vec(), d_.vec(), r_.vec(), zd_.vec(), Gz_.vec()}; }
};

// sqrt(a^2 + b^2) for a Givens rotation: the plain formula where a^2 + b^2 can neither
// overflow nor lose precision to underflow, std::hypot elsewhere (glibc's hypot, correct to
// < 1 ulp, took 5-7 % of a B = 1 solve; the two differ by an ulp at most).
inline double givens_norm(double a, double b) {
    const double big = std::max(std::abs(a), std::abs(b));
    if (big > 1e-150 && big < 1e150) return std::sqrt(a * a + b * b);
    return std::hypot(a, b);
}

// JT[i], JT[j] = c JT[i] + s JT[j], -s JT[i] + c JT[j] (numba dual._rotate_rows).
inline void rotate_rows(const MatD& JT, i64 i, i64 j, double c, double s) {
    for (i64 a = 0; a < JT.cols(); ++a) {
        const double x = JT(i, a), y = JT(j, a);
        JT(i, a) = c * x + s * y;
        JT(j, a) = -s * x + c * y;
    }
}

// Remove the k-th active row, restoring R's triangle by rotations; the new count (numba dual._drop).
inline i64 das_drop(i64 k, i64 nact, const DasFactors& F) {
    const MatD& R = F.R;
    F.inA[F.act[k]] = 0;
    for (i64 j = k; j < nact - 1; ++j) F.act[j] = F.act[j + 1];
    for (i64 j = k; j < nact; ++j) F.u[j] = F.u[j + 1];
    for (i64 col = k; col < nact - 1; ++col)
        for (i64 row = 0; row < col + 2; ++row) R(row, col) = R(row, col + 1);
    for (i64 j = k; j < nact - 1; ++j) {
        const double a = R(j, j), b = R(j + 1, j);
        const double hyp = givens_norm(a, b);
        if (hyp == 0.0) continue;
        const double c = a / hyp, s = b / hyp;
        for (i64 col = j; col < nact - 1; ++col) {
            const double x = R(j, col), y = R(j + 1, col);
            R(j, col) = c * x + s * y;
            R(j + 1, col) = -s * x + c * y;
        }
        R(j + 1, j) = 0.0;
        rotate_rows(F.JT, j, j + 1, c, s);
    }
    for (i64 row = 0; row < nact; ++row) R(row, nact - 1) = 0.0;
    return nact - 1;
}

// 1 / |L^-1 G_i'| per row into out (0 for a zero row): from P^-1 over the row's range for a
// dense row, through the group's k x k matrix S_g P^-1 S_g' for a grouped one (numba
// dual._row_scales).
inline void row_scales(const RowOps& ops, const MatD& Pinv, const VecD& out) {
    const i64 n = Pinv.rows(), m = ops.m(), ng = ops.num_groups();
    Owned<double> Mg_(ng * 9, true), V_(n);
    const Ten3D Mg = Mg_.ten3(ng, 3, 3);
    const VecD V = V_.vec();
    for (i64 g = 0; g < ng; ++g) {
        const i64 t = ops.gt[g], c0 = ops.gc[g], kg = ops.gk[g];
        const i64 span = std::min<i64>(2 * t, n);
        for (i64 k1 = 0; k1 < kg; ++k1) {
            for (i64 a = 0; a < span; ++a) V[a] = 0.0;
            for (i64 b = 0; b < span; ++b) {
                const double sb = ops.Su(t, c0 + k1, b);
                for (i64 a = 0; a < span; ++a) V[a] += sb * Pinv(b, a);
            }
            for (i64 k2 = 0; k2 <= k1; ++k2) {
                double acc = 0.0;
                for (i64 a = 0; a < span; ++a) acc += V[a] * ops.Su(t, c0 + k2, a);
                Mg(g, k1, k2) = acc;
                Mg(g, k2, k1) = acc;
            }
        }
    }
    for (i64 i = 0; i < m; ++i) {
        const i64 g = ops.grp[i];
        double acc = 0.0;
        if (g < 0) {
            for (i64 a = ops.lo[i]; a < ops.hi[i]; ++a) {
                const double ga = ops.G(i, a);
                for (i64 b = ops.lo[i]; b < ops.hi[i]; ++b) acc += ga * Pinv(a, b) * ops.G(i, b);
            }
        } else {
            const i64 kg = ops.gk[g];
            for (i64 k1 = 0; k1 < kg; ++k1)
                for (i64 k2 = 0; k2 < kg; ++k2) acc += ops.coef(i, k1) * Mg(g, k1, k2) * ops.coef(i, k2);
        }
        out[i] = acc > 0.0 ? 1.0 / std::sqrt(acc) : 0.0;
    }
}

// The unconstrained minimum z = -P^-1 q, J' = L^-1 with nothing active and the rows' scales
// into ginv (numba dual._start; F's R, inA, u come zeroed from DasStore).
inline void das_start(const VecD& q, const RowOps& ops, const MatD& Lp, const DasFactors& F, const VecD& ginv,
                      const VecD& z) {
    const MatD& JT = F.JT;
    const i64 n = JT.rows();
    for (i64 i = 0; i < n; ++i) {
        JT(i, i) = 1.0;
        for (i64 k = 0; k < i; ++k) {
            const double lik = Lp(i, k);
            for (i64 a = 0; a <= k; ++a) JT(i, a) -= lik * JT(k, a);
        }
        const double inv = 1.0 / Lp(i, i);
        for (i64 a = 0; a <= i; ++a) JT(i, a) *= inv;
    }
    // P^-1 = JT' JT (lower triangle)
    Owned<double> Pinv_(n * n, true);
    const MatD Pinv = Pinv_.mat(n, n);
    for (i64 j = 0; j < n; ++j)
        for (i64 a = 0; a <= j; ++a) {
            const double ja = JT(j, a);
            for (i64 b = 0; b <= a; ++b) Pinv(a, b) += ja * JT(j, b);
        }
    for (i64 a = 0; a < n; ++a)
        for (i64 b = 0; b < a; ++b) Pinv(b, a) = Pinv(a, b);
    z.fill(0.0);
    rows_dot<false>(Pinv, q.p, 0, n, z.p);
    for (i64 a = 0; a < n; ++a) z[a] = -z[a];
    row_scales(ops, Pinv, ginv);
}

// The inactive row violated most in the metric of P^-1 (-1: none above ftol, NONFINITE: a
// violation is not finite); leaves G z in sc.Gz (numba dual._most_violated).
inline i64 most_violated(const RowOps& ops, const VecD& h, const VecD& z, const VecI& inA, const VecD& ginv,
                         double ftol, const DasScratch& sc) {
    ops_gemv(ops, z, sc.bs, sc.Gz);
    i64 p = -1;
    double worst = 0.0;
    for (i64 i = 0; i < h.size(); ++i) {
        const double v = sc.Gz[i] - h[i];
        if (!std::isfinite(v)) return NONFINITE;
        if (v > ftol && !inA[i]) {
            const double s = v * ginv[i];
            if (s > worst) {
                worst = s;
                p = i;
            }
        }
    }
    return p;
}

// The directions of adding row p (numba dual._directions' results).
struct DasDirections {
    double dn, d2, t1;
    i64 kdrop;
};

// d = J' n_p (n_p = -G_p') and the dual direction r = R^-1 d[:nact]; |d|^2, |d[nact:]|^2, the
// longest dual step t1 before an active multiplier reaches zero and that row's place (-1:
// none) (numba dual._directions).
inline DasDirections das_directions(const RowOps& ops, i64 p, const DasFactors& F, const DasScratch& sc,
                                    i64 nact) {
    const MatD &JT = F.JT, &R = F.R;
    const VecD &u = F.u, &d = sc.d, &r = sc.r;
    const i64 n = JT.rows();
    d.fill(0.0);
    rows_dot<true>(JT, &ops.G(p, 0), ops.lo[p], ops.hi[p], d.p);  // d[j] = -sum_a JT(j, a) G(p, a)
    double dn = 0.0;
    for (i64 j = 0; j < n; ++j) dn += d[j] * d[j];
    double d2 = 0.0;
    for (i64 j = nact; j < n; ++j) d2 += d[j] * d[j];
    for (i64 i = nact - 1; i >= 0; --i) {
        double acc = d[i];
        for (i64 k = i + 1; k < nact; ++k) acc -= R(i, k) * r[k];
        r[i] = acc / R(i, i);
    }
    double t1 = std::numeric_limits<double>::infinity();
    i64 kdrop = -1;
    for (i64 j = 0; j < nact; ++j) {
        if (r[j] > 0.0) {
            const double tj = std::max(u[j], 0.0) / r[j];
            if (tj < t1) {
                t1 = tj;
                kdrop = j;
            }
        }
    }
    return {dn, d2, t1, kdrop};
}

// The rows and their data as the method reads them (numba dual_active_set's P, q, ops, h, zb).
struct DasProblem {
    const MatD& P;
    const VecD& q;
    const RowOps& ops;
    const VecD& h;
    const VecD& zb;
};

// Row p depends on the active rows with n_p = N_A r, r <= 0: l (1 on p, -r on the active
// rows) has G'l = 0; true when it certifies Gz <= h empty (numba dual._dependent_infeasible).
inline bool dependent_infeasible(const DasProblem& pr, double hn, i64 p, const DasFactors& F, const DasScratch& sc,
                                 i64 nact) {
    Owned<double> lrow_(pr.h.size(), true);
    const VecD lrow = lrow_.vec();
    lrow[p] = 1.0;
    for (i64 j = 0; j < nact; ++j) lrow[F.act[j]] = std::max(-sc.r[j], 0.0);
    return certifies_infeasible(pr.ops, pr.h, pr.zb, lrow, hn, sc.bs, sc.d);
}

// Move t along the primal direction zd = J[:, nact:] d[nact:] and the dual one (numba dual._step).
inline void das_step(const DasFactors& F, const DasScratch& sc, i64 nact, double t, const VecD& z) {
    const MatD& JT = F.JT;
    const i64 n = JT.rows();
    for (i64 a = 0; a < n; ++a) sc.zd[a] = 0.0;
    for (i64 j = nact; j < n; ++j) {
        const double dj = sc.d[j];
        for (i64 a = 0; a < n; ++a) sc.zd[a] += dj * JT(j, a);
    }
    for (i64 a = 0; a < n; ++a) z[a] += t * sc.zd[a];
    for (i64 j = 0; j < nact; ++j) F.u[j] -= t * sc.r[j];
    F.u[nact] += t;
}

// Add row p: rotate d[nact + 1:] into d[nact] (turning J), then R gains the column
// d[:nact + 1]; the new count (numba dual._add).
inline i64 das_add(const DasFactors& F, const VecD& d, i64 p, i64 nact) {
    for (i64 j = F.JT.rows() - 1; j > nact; --j) {
        const double a = d[j - 1], b = d[j];
        if (b == 0.0) continue;
        const double hyp = givens_norm(a, b);
        const double c = a / hyp, sn = b / hyp;
        d[j - 1] = hyp;
        d[j] = 0.0;
        rotate_rows(F.JT, j - 1, j, c, sn);
    }
    for (i64 i = 0; i <= nact; ++i) F.R(i, nact) = d[i];
    F.act[nact] = p;
    F.inA[p] = 1;
    return nact + 1;
}

// One Newton step on the KKT system of the final active set, solved with the method's own
// factors (numba dual._refine).
inline void das_refine(const DasProblem& pr, const DasFactors& F, const DasScratch& sc, i64 nact, const VecD& z) {
    const MatD &JT = F.JT, &R = F.R, &P = pr.P;
    const VecD &bs = sc.bs, &Gz = sc.Gz, &y = sc.d, &w = sc.r;
    const i64 n = P.rows(), m = pr.h.size();
    Owned<double> lamv_(m, true), rd_(n);
    const VecD lamv = lamv_.vec(), rd = rd_.vec();
    for (i64 j = 0; j < nact; ++j) lamv[F.act[j]] = F.u[j];
    ops_gemv_t(pr.ops, lamv, bs, rd);
    for (i64 a = 0; a < n; ++a) rd[a] += pr.q[a];
    rows_dot<false>(P, z.p, 0, n, rd.p);  // rd = G_A' u + q + P z
    ops_gemv(pr.ops, z, bs, Gz);
    // w = J' r_d
    w.fill(0.0);
    rows_dot<false>(JT, rd.p, 0, n, w.p);
    // R' y1 = r_p = G_A z - h_A (R' lower triangular; N' = -G_A)
    for (i64 i = 0; i < nact; ++i) {
        double acc = Gz[F.act[i]] - pr.h[F.act[i]];
        for (i64 k = 0; k < i; ++k) acc -= R(k, i) * y[k];
        y[i] = acc / R(i, i);
    }
    for (i64 j = nact; j < n; ++j) y[j] = -w[j];
    // du = R^-1 (y1 + w1), written into w[:nact]
    for (i64 i = nact - 1; i >= 0; --i) {
        double acc = y[i] + w[i];
        for (i64 k = i + 1; k < nact; ++k) acc -= R(i, k) * w[k];
        w[i] = acc / R(i, i);
    }
    for (i64 j = 0; j < nact; ++j) F.u[j] += w[j];
    for (i64 j = 0; j < n; ++j) {
        const double yj = y[j];
        for (i64 a = 0; a < n; ++a) z[a] += yj * JT(j, a);
    }
}

// Verify the final point (feasible, stationary) and write s, lam; DAS_DEGENERATE when rows
// outside the active set have zero slack as well (they get s = 0, lam = 0 for the caller's
// polish) (numba dual._accept).
inline i64 das_accept(const DasProblem& pr, double hn, const DasFactors& F, const DasScratch& sc, i64 nact,
                      const VecD& z, const VecD& s, const VecD& lam) {
    const MatD& P = pr.P;
    const VecD& h = pr.h;
    const i64 n = P.rows(), m = h.size();
    for (i64 i = 0; i < m; ++i) lam[i] = 0.0;
    for (i64 j = 0; j < nact; ++j) lam[F.act[j]] = std::max(F.u[j], 0.0);
    ops_gemv(pr.ops, z, sc.bs, sc.Gz);
    const double ptol = ACCEPT_FEAS_TOL * (1.0 + hn);
    for (i64 i = 0; i < m; ++i) {
        const double v = sc.Gz[i] - h[i];
        if (!(v <= ptol)) return DAS_FAILED;
    }
    Owned<double> grad_(n), pz_(n, true);
    const VecD grad = grad_.vec(), pz = pz_.vec();
    ops_gemv_t(pr.ops, lam, sc.bs, grad);
    rows_dot<false>(P, z.p, 0, n, pz.p);
    double res = 0.0, scale = 0.0;
    for (i64 a = 0; a < n; ++a) {
        const double acc = pz[a];
        scale = std::max({scale, std::abs(acc), std::abs(pr.q[a]), std::abs(grad[a])});
        res = std::max(res, std::abs(acc + pr.q[a] + grad[a]));
    }
    if (!(res <= STATIONARITY_TOL * (1.0 + scale))) return DAS_FAILED;
    const double atol = ACTIVE_TOL * (1.0 + hn);
    i64 status = DAS_OPTIMAL;
    for (i64 i = 0; i < m; ++i) {
        if (F.inA[i]) {
            s[i] = 0.0;
        } else {
            const double sl = h[i] - sc.Gz[i];
            if (sl <= atol) {
                s[i] = 0.0;
                status = DAS_DEGENERATE;
            } else {
                s[i] = sl;
            }
        }
    }
    return status;
}

// The add-a-row phase of the method (the inner loop of numba dual_active_set): moves z and
// the multipliers until row p is active, dropping rows whose multiplier reaches zero.
// Returns -1 when p was added (nact updated), else the DAS_* code to return.
inline i64 das_add_row(const DasProblem& pr, double hn, i64 p, const DasFactors& F, const DasScratch& sc,
                       i64 max_steps, const VecD& z, i64& nact, i64& steps) {
    double sp = pr.h[p] - sc.Gz[p];  // slack of the row being added (negative)
    F.u[nact] = 0.0;
    while (true) {
        steps += 1;
        if (steps > max_steps) return DAS_FAILED;
        const DasDirections dir = das_directions(pr.ops, p, F, sc, nact);
        if (dir.d2 <= DEPENDENT_TOL * dir.dn) {
            if (dir.kdrop < 0) {
                if (dependent_infeasible(pr, hn, p, F, sc, nact)) return DAS_INFEASIBLE;
                return DAS_FAILED;
            }
            for (i64 j = 0; j < nact; ++j) F.u[j] -= dir.t1 * sc.r[j];
            F.u[nact] += dir.t1;
            nact = das_drop(dir.kdrop, nact, F);
            continue;
        }
        const double t2 = -sp / dir.d2;  // the full step, that makes row p active
        das_step(F, sc, nact, std::min(dir.t1, t2), z);
        if (t2 <= dir.t1) {
            nact = das_add(F, sc.d, p, nact);
            return -1;
        }
        nact = das_drop(dir.kdrop, nact, F);
        double acc = pr.h[p];
        for (i64 a = pr.ops.lo[p]; a < pr.ops.hi[p]; ++a) acc -= pr.ops.G(p, a) * z[a];
        sp = acc;
    }
}

// Solve min 1/2 z'Pz + q'z s.t. Gz <= h by the dual active-set method (numba
// dual.dual_active_set); Lp: the lower Cholesky factor of P. Returns the DAS_* status and the
// steps taken in *steps_out; on DAS_OPTIMAL / DAS_DEGENERATE z is the solution and s, lam the
// slacks and multipliers in the interior point's convention, otherwise undefined.
inline i64 dual_active_set(const MatD& P, const VecD& q, const RowOps& ops, const VecD& h, const VecD& zb,
                           const MatD& Lp, i64 max_steps, const VecD& z, const VecD& s, const VecD& lam,
                           i64* steps_out) {
    double hn = 0.0;
    for (i64 i = 0; i < h.size(); ++i) hn = std::max(hn, std::abs(h[i]));
    const double ftol = FEAS_TOL * (1.0 + hn);
    const DasStore store(P.rows(), h.size(), ops.basis_size());
    const DasFactors F = store.factors();
    const DasScratch sc = store.scratch();
    const VecD ginv = store.ginv_.vec();
    das_start(q, ops, Lp, F, ginv, z);
    const DasProblem pr{P, q, ops, h, zb};
    i64 nact = 0, steps = 0;
    while (true) {
        const i64 p = most_violated(ops, h, z, F.inA, ginv, ftol, sc);
        if (p == NONFINITE) {
            *steps_out = steps;
            return DAS_FAILED;
        }
        if (p < 0) break;
        const i64 code = das_add_row(pr, hn, p, F, sc, max_steps, z, nact, steps);
        if (code >= 0) {
            *steps_out = steps;
            return code;
        }
    }
    for (i64 k = 0; k < REFINE_STEPS; ++k) das_refine(pr, F, sc, nact, z);
    *steps_out = steps;
    return das_accept(pr, hn, F, sc, nact, z, s, lam);
}

// The explicit form of the slack re-solve, the plain QP in [z, sigma] (numba
// soft_dual_active_set's Pt, qt, Lt, Gt, ht; one sigma_j per soft row i_j).
struct SoftQP {
    i64 n, m, k;
    Owned<i64> idx_;
    Owned<double> Pt_, Lt_, qt_, Gt_, ht_;
    SoftQP(i64 n_, i64 m_, i64 k_)
        : n(n_), m(m_), k(k_), idx_(k_), Pt_((n_ + k_) * (n_ + k_), true), Lt_((n_ + k_) * (n_ + k_), true),
          qt_(n_ + k_), Gt_((m_ + k_) * (n_ + k_), true), ht_(m_ + k_, true) {}
    MatD Pt() const { return Pt_.mat(n + k, n + k); }
    MatD Lt() const { return Lt_.mat(n + k, n + k); }
    MatD Gt() const { return Gt_.mat(m + k, n + k); }
};

// Fill the explicit slack QP of (P, q, G, h, soft) with penalty rho sigma + mus/2 sigma^2
// (the set-up of numba soft_dual_active_set).
inline void fill_soft_qp(const SoftQP& sq, const MatD& P, const VecD& q, const MatD& G, const VecD& h,
                         const MatD& Lp, double rho, double mus) {
    const i64 n = sq.n, m = sq.m, k = sq.k;
    const MatD Pt = sq.Pt(), Lt = sq.Lt(), Gt = sq.Gt();
    const VecD qt = sq.qt_.vec(), ht = sq.ht_.vec();
    const VecI idx = sq.idx_.vec();
    for (i64 a = 0; a < n; ++a) {
        qt[a] = q[a];
        for (i64 b = 0; b < n; ++b) {
            Pt(a, b) = P(a, b);
            Lt(a, b) = Lp(a, b);
        }
    }
    const double rs = std::sqrt(mus);
    for (i64 j = 0; j < k; ++j) {
        Pt(n + j, n + j) = mus;
        Lt(n + j, n + j) = rs;
        qt[n + j] = rho;
    }
    for (i64 i = 0; i < m; ++i) {
        for (i64 a = 0; a < n; ++a) Gt(i, a) = G(i, a);
        ht[i] = h[i];
    }
    for (i64 j = 0; j < k; ++j) {
        Gt(idx[j], n + j) = -1.0;
        Gt(m + j, n + j) = -1.0;
    }
}

// The slack re-solve by the dual active-set method (numba dual.soft_dual_active_set): the
// explicit QP in [z, sigma] solved exactly, its answer handed over in the interior point's
// convention (s, lam per row, sig, lsig per soft row) into out. soft: the soft-row mask (0 / 1);
// Lp: the lower Cholesky factor of P. Returns DAS_OPTIMAL or DAS_DEGENERATE with out written,
// else DAS_FAILED (nothing written); the steps in *steps_out.
inline i64 soft_dual_active_set(const MatD& P, const VecD& q, const MatD& G, const VecD& h, const VecI& soft,
                                double rho, double mus, const MatD& Lp, i64 max_steps, const Iterate& out,
                                i64* steps_out) {
    const i64 n = P.rows(), m = G.rows();
    i64 k = 0;
    for (i64 i = 0; i < soft.size(); ++i) k += soft[i] != 0;
    const SoftQP sq(n, m, k);
    const VecI idx = sq.idx_.vec();
    for (i64 i = 0, j = 0; i < soft.size(); ++i)
        if (soft[i] != 0) idx[j++] = i;
    fill_soft_qp(sq, P, q, G, h, Lp, rho, mus);
    const i64 nt = n + k, mt = m + k;
    Owned<i64> lo_(mt), hi_(mt), neg_(mt);
    const VecI lo = lo_.vec(), hi = hi_.vec(), neg = neg_.vec();
    neg.fill(-1);
    const MatD Gt = sq.Gt();
    row_ranges(Gt, lo, hi);
    Owned<double> zt_(nt), st_(mt), lt_(mt), zb_(nt);
    const VecD zt = zt_.vec(), stv = st_.vec(), lt = lt_.vec(), zb = zb_.vec();
    zb.fill(std::numeric_limits<double>::infinity());
    const i64 status = dual_active_set(sq.Pt(), sq.qt_.vec(), dense_ops(Gt, lo, hi, neg), sq.ht_.vec(), zb, sq.Lt(),
                                       max_steps, zt, stv, lt, steps_out);
    if (status != DAS_OPTIMAL && status != DAS_DEGENERATE) return DAS_FAILED;
    for (i64 a = 0; a < n; ++a) out.z[a] = zt[a];
    for (i64 i = 0; i < m; ++i) {
        out.s[i] = stv[i];
        out.lam[i] = lt[i];
        out.sig[i] = 0.0;
        out.lsig[i] = 0.0;
    }
    for (i64 j = 0; j < k; ++j) {
        const i64 i = idx[j];
        if (stv[m + j] > 0.0)  // the bound sigma >= 0 is inactive: a violated soft row
            out.sig[i] = zt[n + j];
        else
            out.lsig[i] = lt[m + j];
    }
    return status;
}

}  // namespace cordriver_qp
