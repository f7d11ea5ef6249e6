// The pieces of the interior point's module that the dual active set, the polish and the
// backward all use: the factor of P, the infeasibility certificate, the active-set
// classification and the range-space solve of an equality-constrained QP. Ports of
// src/cordriver/planning/_numba/ipm.py's factor_p, certifies_infeasible, _classify and
// _range_solve (same loops, same order).
#pragma once

#include <algorithm>
#include <cmath>
#include <vector>

#include "array.hpp"
#include "linalg.hpp"

namespace cordriver_qp {

constexpr double RANGE_REG = 1e-9;  // diagonal shift of the dual Schur complement, relative to its largest entry
constexpr i64 RANGE_REFINE = 6;     // refinement steps of the dual solve (at most)

// The lower Cholesky factor L (n, n) of P (factor_p) and whether it exists (numba ipm.Factor).
struct Factor {
    MatD L;
    bool ok;
};

// Lower Cholesky factor of P into Lp; false if P is not positive definite (numba factor_p).
inline bool factor_p(const MatD& P, const MatD& Lp) {
    const i64 n = P.rows();
    for (i64 a = 0; a < n; ++a)
        for (i64 b = 0; b <= a; ++b) Lp(a, b) = P(a, b);
    return chol(Lp, n);
}

// True when the multipliers l >= 0 prove G z <= h empty on the box |z| <= zb:
// h'l + sum_j |G'l|_j zb_j < -1e-9 sum(l) (1 + hn). bs: basis scratch, work: scratch (n,)
// (numba certifies_infeasible).
inline bool certifies_infeasible(const RowOps& ops, const VecD& h, const VecD& zb, const VecD& l, double hn,
                                 const VecD& bs, const VecD& work) {
    double lsum = 0.0, hl = 0.0;
    for (i64 i = 0; i < h.size(); ++i) {
        lsum += l[i];
        hl += h[i] * l[i];
    }
    ops_gemv_t(ops, l, bs, work);
    double cert = hl;
    for (i64 a = 0; a < zb.size(); ++a) cert += std::abs(work[a]) * zb[a];
    return cert < -1e-9 * lsum * (1.0 + hn);
}

// typ[i]: 0 inactive, 1 active, 2 violated soft row, at the final iterate (numba _classify).
inline void classify(const VecI& soft, bool use_soft, const VecD& s, const VecD& lam, const VecD& sig,
                     const VecD& lsig, const VecI& typ) {
    for (i64 i = 0; i < s.size(); ++i) {
        if (use_soft && soft[i] && sig[i] > lsig[i])
            typ[i] = 2;
        else if (s[i] <= lam[i])
            typ[i] = 1;
        else
            typ[i] = 0;
    }
}

// Columns [j0, j0 + B) of W replaced by L^-1 W (Pf = L lower), their B sums side by side in
// registers, each in the order of fwd_sub; rows before p0 are zero in these columns and stay so.
template <int B>
inline void fwd_sub_block(const MatD& Pf, const MatD& W, i64 j0, i64 p0) {
    const i64 n = Pf.rows();
    for (i64 i = p0; i < n; ++i) {
        double acc[B];
#pragma GCC unroll 8
        for (int b = 0; b < B; ++b) acc[b] = W(i, j0 + b);
        for (i64 p = p0; p < i; ++p) {
            const double lip = Pf(i, p);
            const double* wp = &W(p, j0);
#pragma GCC unroll 8
            for (int b = 0; b < B; ++b) acc[b] -= lip * wp[b];
        }
        const double inv = 1.0 / Pf(i, i);
#pragma GCC unroll 8
        for (int b = 0; b < B; ++b) W(i, j0 + b) = acc[b] * inv;
    }
}

// Columns [j0, j0 + B) of W: the first row any of them is nonzero in, from the rows' ranges.
inline i64 first_nonzero_row(const VecI& lo, const VecI& Aidx, i64 j0, i64 B) {
    i64 p0 = lo[Aidx[j0]];
    for (i64 j = j0 + 1; j < j0 + B; ++j) p0 = std::min(p0, lo[Aidx[j]]);
    return p0;
}

// The range-space dual system of range_solve: W = L^-1 G_A' (n, k) and S = W'W (k, k).
inline void range_schur(const MatD& Pf, const MatD& G, const VecI& lo, const VecI& hi, const VecI& Aidx,
                        const MatD& W, const MatD& S) {
    const i64 n = Pf.rows(), k = Aidx.size();
    W.fill(0.0);
    for (i64 j = 0; j < k; ++j) {
        const i64 i = Aidx[j];
        for (i64 a = lo[i]; a < hi[i]; ++a) W(a, j) = G(i, a);
    }
    // forward substitution, the right-hand sides in blocks of 8, 4, 2, 1 columns
    i64 j0 = 0;
    for (; j0 + 8 <= k; j0 += 8) fwd_sub_block<8>(Pf, W, j0, std::min(n, first_nonzero_row(lo, Aidx, j0, 8)));
    if (j0 + 4 <= k) fwd_sub_block<4>(Pf, W, j0, std::min(n, first_nonzero_row(lo, Aidx, j0, 4))), j0 += 4;
    if (j0 + 2 <= k) fwd_sub_block<2>(Pf, W, j0, std::min(n, first_nonzero_row(lo, Aidx, j0, 2))), j0 += 2;
    if (j0 < k) fwd_sub_block<1>(Pf, W, j0, std::min(n, first_nonzero_row(lo, Aidx, j0, 1)));
    S.fill(0.0);
    for (i64 a = 0; a < n; ++a)
        for (i64 j = 0; j < k; ++j) {
            const double waj = W(a, j);
            for (i64 l = 0; l <= j; ++l) S(j, l) += waj * W(a, l);
        }
    for (i64 j = 0; j < k; ++j)
        for (i64 l = 0; l < j; ++l) S(l, j) = S(j, l);
}

// Solve [P G_A'; G_A 0] [z; nu] = [r; c] by the range-space method (G_A: rows Aidx of G, nonzero
// on lo:hi; Pf the lower Cholesky factor of P). The dual Schur complement S = G_A P^-1 G_A' is
// solved with a tiny diagonal shift and refined (at most n_refine steps, fewer once a step is at
// rounding level), which converges to the minimum-norm nu; z is unique. False if S cannot be
// factored (numba _range_solve; its RangeWork scratch is allocated here).
inline bool range_solve(const MatD& Pf, const MatD& G, const VecI& lo, const VecI& hi, const VecI& Aidx,
                        const VecD& r, const VecD& c, const VecD& z, const VecD& nu, i64 n_refine) {
    const i64 n = Pf.rows(), k = Aidx.size();
    std::vector<double> ybuf(n);
    const VecD y{ybuf.data(), n};
    fwd_sub(Pf, r, y, n);  // y = L^-1 r
    if (k == 0) {
        bwd_sub(Pf, y, z, n);
        return true;
    }
    std::vector<double> wbuf(n * k), sbuf(k * k), sfbuf(k * k), tbuf(k), dbuf(k);
    const MatD W{wbuf.data(), n, k}, S{sbuf.data(), k, k}, Sf{sfbuf.data(), k, k};
    const VecD t{tbuf.data(), k}, dnu{dbuf.data(), k};
    range_schur(Pf, G, lo, hi, Aidx, W, S);
    double dmax = 0.0;
    for (i64 j = 0; j < k; ++j) dmax = std::max(dmax, S(j, j));
    Sf.copy_from(S);
    for (i64 j = 0; j < k; ++j) Sf(j, j) += RANGE_REG * dmax + 1e-300;
    if (!chol(Sf, k)) return false;
    // rhs of the dual system: G_A P^-1 r - c = W'y - c
    for (i64 j = 0; j < k; ++j) t[j] = -c[j];
    for (i64 a = 0; a < n; ++a) {
        const double ya = y[a];
        for (i64 j = 0; j < k; ++j) t[j] += W(a, j) * ya;
    }
    for (i64 j = 0; j < k; ++j) nu[j] = 0.0;
    for (i64 it = 0; it < n_refine; ++it) {
        for (i64 j = 0; j < k; ++j) {
            double acc = t[j];
            for (i64 l = 0; l < k; ++l) acc -= S(j, l) * nu[l];
            dnu[j] = acc;
        }
        chol_solve(Sf, dnu, dnu, k);
        double dn = 0.0, nn = 0.0;
        for (i64 j = 0; j < k; ++j) {
            nu[j] += dnu[j];
            dn = std::max(dn, std::abs(dnu[j]));
            nn = std::max(nn, std::abs(nu[j]));
        }
        if (dn <= 1e-15 * nn) break;
    }
    // z = P^-1 (r - G_A' nu) = L^-T (y - W nu)
    for (i64 a = 0; a < n; ++a) {
        double acc = y[a];
        for (i64 j = 0; j < k; ++j) acc -= W(a, j) * nu[j];
        z[a] = acc;
    }
    bwd_sub(Pf, z, z, n);
    return true;
}

}  // namespace cordriver_qp
