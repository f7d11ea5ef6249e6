// Small dense linear algebra of the compiled QP core, and the inequality rows as the solvers
// apply them (RowOps: dense rows and rows grouped on shared basis rows). A line-by-line port
// of src/cordriver/planning/_numba/linalg.py (same loops, same order).
#pragma once

#include <algorithm>
#include <cmath>

#include "array.hpp"

namespace cordriver_qp {

// In-place lower Cholesky of the lower triangle of M (n, n); false if not positive definite.
inline bool chol(const MatD& M, i64 n) {
    for (i64 j = 0; j < n; ++j) {
        double d = M(j, j);
        for (i64 k = 0; k < j; ++k) d -= M(j, k) * M(j, k);
        if (!(d > 0.0) || !std::isfinite(d)) return false;
        d = std::sqrt(d);
        M(j, j) = d;
        const double inv = 1.0 / d;
        for (i64 i = j + 1; i < n; ++i) {
            double acc = M(i, j);
            for (i64 k = 0; k < j; ++k) acc -= M(i, k) * M(j, k);
            M(i, j) = acc * inv;
        }
    }
    return true;
}

// Solve L L' x = b (x may alias b).
inline void chol_solve(const MatD& Lf, const VecD& b, const VecD& x, i64 n) {
    for (i64 i = 0; i < n; ++i) {
        double acc = b[i];
        for (i64 k = 0; k < i; ++k) acc -= Lf(i, k) * x[k];
        x[i] = acc / Lf(i, i);
    }
    for (i64 i = n - 1; i >= 0; --i) {
        double acc = x[i];
        for (i64 k = i + 1; k < n; ++k) acc -= Lf(k, i) * x[k];
        x[i] = acc / Lf(i, i);
    }
}

// out[j] (its value on entry the start of the sum) plus (or, with Sub, minus) the products
// M(j, a) x[a] for a in [a0, a1), for every row j of M: four rows' sums side by side, each
// in its own order (a ascending), so the bits are those of one row at a time while the
// independent sums fill the pipeline (a single sum waits on the adder's latency).
template <bool Sub>
inline void rows_dot(const MatD& M, const double* x, i64 a0, i64 a1, double* out) {
    const i64 rows = M.rows(), ld = M.cols();
    i64 j = 0;
    for (; j + 4 <= rows; j += 4) {
        const double *m0 = M.p + j * ld, *m1 = m0 + ld, *m2 = m1 + ld, *m3 = m2 + ld;
        double c0 = out[j], c1 = out[j + 1], c2 = out[j + 2], c3 = out[j + 3];
        for (i64 a = a0; a < a1; ++a) {
            const double xa = x[a];
            if (Sub) {
                c0 -= m0[a] * xa, c1 -= m1[a] * xa, c2 -= m2[a] * xa, c3 -= m3[a] * xa;
            } else {
                c0 += m0[a] * xa, c1 += m1[a] * xa, c2 += m2[a] * xa, c3 += m3[a] * xa;
            }
        }
        out[j] = c0, out[j + 1] = c1, out[j + 2] = c2, out[j + 3] = c3;
    }
    for (; j < rows; ++j) {
        const double* mj = M.p + j * ld;
        double c = out[j];
        for (i64 a = a0; a < a1; ++a) {
            if (Sub)
                c -= mj[a] * x[a];
            else
                c += mj[a] * x[a];
        }
        out[j] = c;
    }
}

// Solve L x = b where b[:start] == 0 (x may alias b).
inline void fwd_sub(const MatD& Lf, const VecD& b, const VecD& x, i64 n, i64 start = 0) {
    for (i64 i = 0; i < start; ++i) x[i] = 0.0;
    for (i64 i = start; i < n; ++i) {
        double acc = b[i];
        for (i64 k = start; k < i; ++k) acc -= Lf(i, k) * x[k];
        x[i] = acc / Lf(i, i);
    }
}

// Solve L' x = b (x may alias b).
inline void bwd_sub(const MatD& Lf, const VecD& b, const VecD& x, i64 n) {
    for (i64 i = n - 1; i >= 0; --i) {
        double acc = b[i];
        for (i64 k = i + 1; k < n; ++k) acc -= Lf(k, i) * x[k];
        x[i] = acc / Lf(i, i);
    }
}

// Each row's nonzero column range [lo, hi) of G (m, n).
inline void row_ranges(const MatD& G, const VecI& lo, const VecI& hi) {
    const i64 m = G.rows(), n = G.cols();
    for (i64 i = 0; i < m; ++i) {
        i64 a = 0;
        while (a < n && G(i, a) == 0.0) ++a;
        i64 b = n;
        while (b > a && G(i, b - 1) == 0.0) --b;
        lo[i] = a;
        hi[i] = b;
    }
}

// out = G z over the rows' nonzero ranges.
inline void gemv_rows(const MatD& G, const VecI& lo, const VecI& hi, const VecD& z, const VecD& out) {
    for (i64 i = 0; i < G.rows(); ++i) {
        double acc = 0.0;
        for (i64 a = lo[i]; a < hi[i]; ++a) acc += G(i, a) * z[a];
        out[i] = acc;
    }
}

// out = G' y over the rows' nonzero ranges.
inline void gemv_t_rows(const MatD& G, const VecI& lo, const VecI& hi, const VecD& y, const VecD& out) {
    out.fill(0.0);
    for (i64 i = 0; i < G.rows(); ++i) {
        const double yi = y[i];
        if (yi != 0.0)
            for (i64 a = lo[i]; a < hi[i]; ++a) out[a] += G(i, a) * yi;
    }
}

// Lower triangle of P + G' diag(d) G.
inline void form_normal(const MatD& P, const MatD& G, const VecI& lo, const VecI& hi, const VecD& d,
                        const MatD& M) {
    const i64 n = P.rows();
    for (i64 a = 0; a < n; ++a)
        for (i64 b = 0; b <= a; ++b) M(a, b) = P(a, b);
    for (i64 i = 0; i < G.rows(); ++i) {
        const double di = d[i];
        if (di == 0.0) continue;
        for (i64 a = lo[i]; a < hi[i]; ++a) {
            const double ga = di * G(i, a);
            for (i64 b = lo[i]; b <= a; ++b) M(a, b) += ga * G(i, b);
        }
    }
}

// The inequality rows G z <= h as the solvers apply them (numba linalg.RowOps).
//
// Rows of a group share a few basis rows of the condensed dynamics: group g stands for the
// basis rows Su[gt[g], gc[g] + k, :2 gt[g]], k < gk[g], and its row i is coef[i, :gk[g]] times
// them. Rows with grp[i] < 0 are applied from the dense G (lo, hi: each row's nonzero range).
// Shapes: G (m, n); lo, hi, grp (m,); Su (N + 1, 4, n); coef (m, 3); gt, gc, gk, gb (groups,).
struct RowOps {
    MatD G;
    VecI lo, hi;
    Ten3D Su;
    VecI grp;
    MatD coef;
    VecI gt, gc, gk, gb;
    i64 m() const { return G.rows(); }
    i64 n() const { return G.cols(); }
    i64 num_groups() const { return gt.size(); }
    // size of the basis scratch of gemv / gemv_t (at least 1)
    i64 basis_size() const {
        i64 nbas = 1;
        for (i64 g = 0; g < gk.size(); ++g) nbas += gk[g];
        return nbas;
    }
};

// Dense-only RowOps of G (numba _dense_ops): every row applied from G. `neg` must hold m
// entries of -1 (the group index of a dense row); no groups.
inline RowOps dense_ops(const MatD& G, const VecI& lo, const VecI& hi, const VecI& neg) {
    return RowOps{G, lo, hi, Ten3D{nullptr, 0, 4, G.cols()}, neg, MatD{nullptr, G.rows(), 3},
                  VecI{}, VecI{}, VecI{}, VecI{}};
}

// The basis products Bz[gb[g] + k] = Su[gt[g], gc[g] + k, :span] z[:span] of every group; a
// group's (at most 3) sums run side by side, each in its own order, for the pipeline.
inline void ops_basis(const RowOps& ops, const VecD& z, const VecD& Bz) {
    const i64 n1 = ops.Su.n1, n2 = ops.Su.n2;
    for (i64 g = 0; g < ops.num_groups(); ++g) {
        const i64 t = ops.gt[g], c0 = ops.gc[g], base = ops.gb[g], kg = ops.gk[g];
        const i64 span = std::min<i64>(2 * t, z.size());
        const double* s0 = ops.Su.p + (t * n1 + c0) * n2;
        if (kg == 3) {
            double a0 = 0.0, a1 = 0.0, a2 = 0.0;
            for (i64 a = 0; a < span; ++a) {
                const double za = z[a];
                a0 += s0[a] * za;
                a1 += s0[n2 + a] * za;
                a2 += s0[2 * n2 + a] * za;
            }
            Bz[base] = a0, Bz[base + 1] = a1, Bz[base + 2] = a2;
            continue;
        }
        for (i64 k = 0; k < kg; ++k) {
            double acc = 0.0;
            for (i64 a = 0; a < span; ++a) acc += s0[k * n2 + a] * z[a];
            Bz[base + k] = acc;
        }
    }
}

// out = G z; Bz is scratch of the basis size.
inline void ops_gemv(const RowOps& ops, const VecD& z, const VecD& Bz, const VecD& out) {
    ops_basis(ops, z, Bz);
    for (i64 i = 0; i < ops.m(); ++i) {
        const i64 g = ops.grp[i];
        double acc = 0.0;
        if (g < 0) {
            for (i64 a = ops.lo[i]; a < ops.hi[i]; ++a) acc += ops.G(i, a) * z[a];
        } else {
            // a group has at most 3 basis rows (coef (m, 3))
            const double* c = ops.coef.p + 3 * i;
            const double* bz = Bz.p + ops.gb[g];
            const i64 kg = ops.gk[g];
            if (kg > 0) acc += c[0] * bz[0];
            if (kg > 1) acc += c[1] * bz[1];
            if (kg > 2) acc += c[2] * bz[2];
        }
        out[i] = acc;
    }
}

// out = G' y; tb is scratch of the basis size.
inline void ops_gemv_t(const RowOps& ops, const VecD& y, const VecD& tb, const VecD& out) {
    out.fill(0.0);
    tb.fill(0.0);
    for (i64 i = 0; i < ops.m(); ++i) {
        const double yi = y[i];
        if (yi == 0.0) continue;
        const i64 g = ops.grp[i];
        if (g < 0) {
            for (i64 a = ops.lo[i]; a < ops.hi[i]; ++a) out[a] += ops.G(i, a) * yi;
        } else {
            const i64 base = ops.gb[g];
            for (i64 k = 0; k < ops.gk[g]; ++k) tb[base + k] += ops.coef(i, k) * yi;
        }
    }
    for (i64 g = 0; g < ops.num_groups(); ++g) {
        const i64 t = ops.gt[g], c0 = ops.gc[g], base = ops.gb[g];
        const i64 span = std::min<i64>(2 * t, out.size());
        for (i64 k = 0; k < ops.gk[g]; ++k) {
            const double v = tb[base + k];
            if (v != 0.0)
                for (i64 a = 0; a < span; ++a) out[a] += ops.Su(t, c0 + k, a) * v;
        }
    }
}

// Lower triangle of P + G' diag(d) G; W (nbas, 3), V (3, n) scratch.
inline void ops_form_normal(const MatD& P, const RowOps& ops, const VecD& d, const MatD& W, const MatD& V,
                            const MatD& M) {
    const i64 n = P.rows();
    for (i64 a = 0; a < n; ++a)
        for (i64 b = 0; b <= a; ++b) M(a, b) = P(a, b);
    W.fill(0.0);
    for (i64 i = 0; i < ops.m(); ++i) {
        const double di = d[i];
        if (di == 0.0) continue;
        const i64 g = ops.grp[i];
        if (g < 0) {
            for (i64 a = ops.lo[i]; a < ops.hi[i]; ++a) {
                const double ga = di * ops.G(i, a);
                for (i64 b = ops.lo[i]; b <= a; ++b) M(a, b) += ga * ops.G(i, b);
            }
        } else {
            const i64 base = ops.gb[g];
            for (i64 k1 = 0; k1 < ops.gk[g]; ++k1) {
                const double c1 = di * ops.coef(i, k1);
                for (i64 k2 = 0; k2 <= k1; ++k2) W(base + k1, k2) += c1 * ops.coef(i, k2);
            }
        }
    }
    for (i64 g = 0; g < ops.num_groups(); ++g) {
        const i64 t = ops.gt[g], c0 = ops.gc[g], base = ops.gb[g], kg = ops.gk[g];
        const i64 span = std::min<i64>(2 * t, n);
        // V = W_g S_g (W_g symmetric, lower part stored), then M += S_g' V
        for (i64 k = 0; k < kg; ++k)
            for (i64 a = 0; a < span; ++a) {
                double acc = 0.0;
                for (i64 k2 = 0; k2 < kg; ++k2) {
                    const double w = k2 <= k ? W(base + k, k2) : W(base + k2, k);
                    acc += w * ops.Su(t, c0 + k2, a);
                }
                V(k, a) = acc;
            }
        for (i64 a = 0; a < span; ++a)
            for (i64 k = 0; k < kg; ++k) {
                const double ska = ops.Su(t, c0 + k, a);
                if (ska != 0.0)
                    for (i64 b = 0; b <= a; ++b) M(a, b) += ska * V(k, b);
            }
    }
}

}  // namespace cordriver_qp
