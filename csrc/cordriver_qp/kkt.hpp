// Implicit-KKT backward of the compiled QP core (active set, minimum-norm adjoint). A
// line-by-line port of src/cordriver/planning/_numba/kkt.py.
#pragma once

#include <cmath>

#include "array.hpp"
#include "iterate.hpp"
#include "linalg.hpp"
#include "shared.hpp"

namespace cordriver_qp {

// The implicit-KKT adjoint's outputs: dz (n,), nu and lam_eff (m,).
struct KktAdjoint {
    VecD dz, nu, lam_eff;
};

// True when the factor L of fac reproduces P's diagonal, sum_k L(a, k)^2 = P(a, a) up to
// rounding: the stored factor is still that of P (not of a P edited since it was factored).
inline bool factor_matches(const MatD& P, const Factor& fac) {
    if (!fac.ok) return false;
    for (i64 a = 0; a < P.rows(); ++a) {
        double acc = 0.0;
        for (i64 k = 0; k <= a; ++k) acc += fac.L(a, k) * fac.L(a, k);
        if (!(std::abs(acc - P(a, a)) <= 1e-10 * std::abs(P(a, a)))) return false;
    }
    return true;
}

// The implicit-KKT adjoint at a solution v (numba kkt.kkt_backward; see its docstring): rows
// classified at v (violated soft rows get the penalty's curvature mus in P_eff, active rows
// s <= lam enter the equality block), [P_eff G_A'; G_A 0] [dz; nu_A] = [-g; 0] solved by the
// range-space method (minimum-norm nu_A when LICQ fails), violated rows nu_i = mus g_i'dz.
// G, lo, hi: the dense rows and their nonzero ranges; g (n,): the loss gradient w.r.t. z;
// out is written. fac: the factor of P, used as the factor of P_eff when it exists, matches P
// (factor_matches) and no row is violated (P_eff = P: the same bits as factoring it again).
// False when the system could not be factored.
inline bool kkt_backward(const MatD& P, const Factor& fac, const MatD& G, const VecI& lo, const VecI& hi,
                         const VecI& soft, bool use_soft, double mus, const Iterate& v, const VecD& g,
                         const KktAdjoint& out) {
    const VecD &dz = out.dz, &nu = out.nu, &lam_eff = out.lam_eff;
    const i64 n = P.rows();
    const i64 m = G.rows();
    Owned<i64> typ_buf(m, true);
    const VecI typ = typ_buf.vec();
    classify(soft, use_soft, v.s, v.lam, v.sig, v.lsig, typ);
    Owned<double> d_buf(m, true);
    const VecD d = d_buf.vec();
    i64 k = 0, violated = 0;
    for (i64 i = 0; i < m; ++i) {
        if (typ[i] == 2) {
            d[i] = mus;
            violated += 1;
        } else if (typ[i] == 1) {
            k += 1;
        }
    }
    const bool reuse = violated == 0 && factor_matches(P, fac);
    Owned<double> Pf_buf(reuse ? 0 : n * n, true);
    MatD Pf = fac.L;
    if (!reuse) {
        Pf = Pf_buf.mat(n, n);
        form_normal(P, G, lo, hi, d, Pf);
        if (!chol(Pf, n)) return false;
    }
    Owned<i64> Aidx_buf(k);
    const VecI Aidx = Aidx_buf.vec();
    i64 j = 0;
    for (i64 i = 0; i < m; ++i) {
        if (typ[i] == 1) {
            Aidx[j] = i;
            j += 1;
        }
    }
    Owned<double> r_buf(n);
    const VecD r = r_buf.vec();
    for (i64 a = 0; a < n; ++a) r[a] = -g[a];
    Owned<double> c_buf(k, true), nuA_buf(k);
    const VecD c = c_buf.vec(), nuA = nuA_buf.vec();
    if (!range_solve(Pf, G, lo, hi, Aidx, r, c, dz, nuA, RANGE_REFINE)) return false;
    Owned<double> Gdz_buf(m);
    const VecD Gdz = Gdz_buf.vec();
    gemv_rows(G, lo, hi, dz, Gdz);
    for (i64 i = 0; i < m; ++i) {
        nu[i] = 0.0;
        lam_eff[i] = 0.0;
    }
    for (i64 jj = 0; jj < k; ++jj) {
        nu[Aidx[jj]] = nuA[jj];
        lam_eff[Aidx[jj]] = v.lam[Aidx[jj]];
    }
    for (i64 i = 0; i < m; ++i) {
        if (typ[i] == 2) {
            nu[i] = mus * Gdz[i];
            lam_eff[i] = v.lam[i];
        }
    }
    return true;
}

}  // namespace cordriver_qp
