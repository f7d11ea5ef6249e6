// Bench prototype (issue 25): a C++17 port of the dual active-set method of
// src/cordriver/planning/_numba/dual.py (dual_active_set, _refine, _accept, _drop,
// _rotate_rows, _row_scales), with ipm.certifies_infeasible and the dense-row operations of
// linalg.RowOps (_ops_gemv / _ops_gemv_t on rows with nonzero column ranges lo, hi).
// Rows are dense (applied over their nonzero column ranges lo, hi) or, with das_batch_grouped,
// grouped on the basis rows of the condensed dynamics as the layer applies them (RowOps: group g
// stands for Su[gt[g], gc[g] + k, :2 gt[g]], k < gk[g], and its row i is coef[i, :gk[g]] times
// them). Written from the numba source; the loops and their order follow it line by line so
// that the two can be compared step for step. Not part of the package.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <vector>

namespace {

constexpr int64_t DAS_OPTIMAL = 0;
constexpr int64_t DAS_INFEASIBLE = 1;
constexpr int64_t DAS_FAILED = 2;
constexpr int64_t DAS_DEGENERATE = 3;
constexpr double DEPENDENT_TOL = 1e-24;
constexpr double FEAS_TOL = 1e-11;
constexpr double ACCEPT_FEAS_TOL = 1e-10;
constexpr double STATIONARITY_TOL = 1e-9;
constexpr int REFINE_STEPS = 1;
constexpr double ACTIVE_TOL = 1e-9;

// The row groups, shared by the batch (ng = 0: all rows dense).
struct Groups {
    int64_t ng = 0;
    const int64_t *grp = nullptr, *gt = nullptr, *gc = nullptr, *gk = nullptr, *gb = nullptr;
    int64_t basis_size() const {
        int64_t nbas = 1;
        for (int64_t g = 0; g < ng; ++g) nbas += gk[g];
        return nbas;
    }
};

// One sample's problem: row-major P (n, n), G (m, n), Lp (n, n) (lower Cholesky factor of P);
// with groups, Su (T, 4, n) and coef (m, 3).
struct Problem {
    int64_t n, m;
    const double *P, *q, *G, *h, *zb, *Lp;
    const int64_t *lo, *hi;
    Groups gr;
    const double *Su = nullptr, *coef = nullptr;
    double Pm(int64_t a, int64_t b) const { return P[a * n + b]; }
    double Gm(int64_t i, int64_t a) const { return G[i * n + a]; }
    double S(int64_t t, int64_t c, int64_t a) const { return Su[(t * 4 + c) * n + a]; }
    bool grouped(int64_t i) const { return gr.ng > 0 && gr.grp[i] >= 0; }
};

// out = G z; Bz: scratch of the basis size
void gemv(const Problem& p, const double* z, double* Bz, double* out) {
    for (int64_t g = 0; g < p.gr.ng; ++g) {
        const int64_t t = p.gr.gt[g], c0 = p.gr.gc[g], base = p.gr.gb[g];
        const int64_t span = std::min(2 * t, p.n);
        for (int64_t k = 0; k < p.gr.gk[g]; ++k) {
            double acc = 0.0;
            for (int64_t a = 0; a < span; ++a) acc += p.S(t, c0 + k, a) * z[a];
            Bz[base + k] = acc;
        }
    }
    for (int64_t i = 0; i < p.m; ++i) {
        double acc = 0.0;
        if (!p.grouped(i)) {
            for (int64_t a = p.lo[i]; a < p.hi[i]; ++a) acc += p.Gm(i, a) * z[a];
        } else {
            const int64_t g = p.gr.grp[i], base = p.gr.gb[g];
            for (int64_t k = 0; k < p.gr.gk[g]; ++k) acc += p.coef[i * 3 + k] * Bz[base + k];
        }
        out[i] = acc;
    }
}

// out = G' y; tb: scratch of the basis size
void gemv_t(const Problem& p, const double* y, double* tb, double* out) {
    std::fill(out, out + p.n, 0.0);
    std::fill(tb, tb + p.gr.basis_size(), 0.0);
    for (int64_t i = 0; i < p.m; ++i) {
        const double yi = y[i];
        if (yi == 0.0) continue;
        if (!p.grouped(i)) {
            for (int64_t a = p.lo[i]; a < p.hi[i]; ++a) out[a] += p.Gm(i, a) * yi;
        } else {
            const int64_t g = p.gr.grp[i], base = p.gr.gb[g];
            for (int64_t k = 0; k < p.gr.gk[g]; ++k) tb[base + k] += p.coef[i * 3 + k] * yi;
        }
    }
    for (int64_t g = 0; g < p.gr.ng; ++g) {
        const int64_t t = p.gr.gt[g], c0 = p.gr.gc[g], base = p.gr.gb[g];
        const int64_t span = std::min(2 * t, p.n);
        for (int64_t k = 0; k < p.gr.gk[g]; ++k) {
            const double v = tb[base + k];
            if (v != 0.0)
                for (int64_t a = 0; a < span; ++a) out[a] += p.S(t, c0 + k, a) * v;
        }
    }
}

// Scratch of one solve, sized once per batch and reused across samples.
struct Work {
    int64_t n, m;
    std::vector<double> JT, Pinv, R, ginv, d, u, r, zd, Gz, lrow, lamv, rd, grad, bs, Mg, V;
    std::vector<int64_t> act;
    std::vector<char> inA;
    Work(int64_t n_, int64_t m_, const Groups& gr)
        : n(n_), m(m_), JT(n_ * n_), Pinv(n_ * n_), R(n_ * n_), ginv(m_), d(n_), u(n_ + 1), r(n_),
          zd(n_), Gz(m_), lrow(m_), lamv(m_), rd(n_), grad(n_), bs(gr.basis_size()), Mg(gr.ng * 9), V(n_),
          act(n_), inA(m_) {}
    double& jt(int64_t i, int64_t a) { return JT[i * n + a]; }
    double& rr(int64_t i, int64_t j) { return R[i * n + j]; }
};

bool certifies_infeasible(const Problem& p, const double* l, double hn, double* bs, double* work) {
    double lsum = 0.0, hl = 0.0;
    for (int64_t i = 0; i < p.m; ++i) {
        lsum += l[i];
        hl += p.h[i] * l[i];
    }
    gemv_t(p, l, bs, work);
    double cert = hl;
    for (int64_t a = 0; a < p.n; ++a) cert += std::abs(work[a]) * p.zb[a];
    return cert < -1e-9 * lsum * (1.0 + hn);
}

// JT[i], JT[j] = c JT[i] + s JT[j], -s JT[i] + c JT[j]
void rotate_rows(Work& w, int64_t i, int64_t j, double c, double s) {
    for (int64_t a = 0; a < w.n; ++a) {
        const double x = w.jt(i, a), y = w.jt(j, a);
        w.jt(i, a) = c * x + s * y;
        w.jt(j, a) = -s * x + c * y;
    }
}

// Remove the k-th active row; returns the new count.
int64_t drop(Work& w, int64_t k, int64_t nact) {
    w.inA[w.act[k]] = 0;
    for (int64_t j = k; j < nact - 1; ++j) w.act[j] = w.act[j + 1];
    for (int64_t j = k; j < nact; ++j) w.u[j] = w.u[j + 1];
    for (int64_t col = k; col < nact - 1; ++col)
        for (int64_t row = 0; row < col + 2; ++row) w.rr(row, col) = w.rr(row, col + 1);
    for (int64_t j = k; j < nact - 1; ++j) {
        const double a = w.rr(j, j), b = w.rr(j + 1, j);
        const double hyp = std::hypot(a, b);
        if (hyp == 0.0) continue;
        const double c = a / hyp, s = b / hyp;
        for (int64_t col = j; col < nact - 1; ++col) {
            const double x = w.rr(j, col), y = w.rr(j + 1, col);
            w.rr(j, col) = c * x + s * y;
            w.rr(j + 1, col) = -s * x + c * y;
        }
        w.rr(j + 1, j) = 0.0;
        rotate_rows(w, j, j + 1, c, s);
    }
    for (int64_t row = 0; row < nact; ++row) w.rr(row, nact - 1) = 0.0;
    return nact - 1;
}

// 1 / |L^-1 G_i'| per row (0 for a zero row): from P^-1 over the row's range for a dense row,
// through the group's k x k matrix S_g P^-1 S_g' for a grouped one.
void row_scales(const Problem& p, Work& w) {
    const int64_t n = p.n;
    for (int64_t g = 0; g < p.gr.ng; ++g) {
        const int64_t t = p.gr.gt[g], c0 = p.gr.gc[g], kg = p.gr.gk[g];
        const int64_t span = std::min(2 * t, n);
        for (int64_t k1 = 0; k1 < kg; ++k1) {
            std::fill(w.V.begin(), w.V.begin() + span, 0.0);
            for (int64_t b = 0; b < span; ++b) {
                const double sb = p.S(t, c0 + k1, b);
                for (int64_t a = 0; a < span; ++a) w.V[a] += sb * w.Pinv[b * n + a];
            }
            for (int64_t k2 = 0; k2 <= k1; ++k2) {
                double acc = 0.0;
                for (int64_t a = 0; a < span; ++a) acc += w.V[a] * p.S(t, c0 + k2, a);
                w.Mg[g * 9 + k1 * 3 + k2] = acc;
                w.Mg[g * 9 + k2 * 3 + k1] = acc;
            }
        }
    }
    for (int64_t i = 0; i < p.m; ++i) {
        double acc = 0.0;
        if (!p.grouped(i)) {
            for (int64_t a = p.lo[i]; a < p.hi[i]; ++a) {
                const double ga = p.Gm(i, a);
                for (int64_t b = p.lo[i]; b < p.hi[i]; ++b) acc += ga * w.Pinv[a * n + b] * p.Gm(i, b);
            }
        } else {
            const int64_t g = p.gr.grp[i], kg = p.gr.gk[g];
            for (int64_t k1 = 0; k1 < kg; ++k1)
                for (int64_t k2 = 0; k2 < kg; ++k2)
                    acc += p.coef[i * 3 + k1] * w.Mg[g * 9 + k1 * 3 + k2] * p.coef[i * 3 + k2];
        }
        w.ginv[i] = acc > 0.0 ? 1.0 / std::sqrt(acc) : 0.0;
    }
}

// One Newton step on the KKT system of the final active set (y = d, v = r as scratch).
void refine(const Problem& p, Work& w, int64_t nact, double* z) {
    const int64_t n = p.n;
    double* y = w.d.data();
    double* v = w.r.data();
    std::fill(w.lamv.begin(), w.lamv.end(), 0.0);
    for (int64_t j = 0; j < nact; ++j) w.lamv[w.act[j]] = w.u[j];
    gemv_t(p, w.lamv.data(), w.bs.data(), w.rd.data());
    for (int64_t a = 0; a < n; ++a) {
        double acc = w.rd[a] + p.q[a];
        for (int64_t b = 0; b < n; ++b) acc += p.Pm(a, b) * z[b];
        w.rd[a] = acc;
    }
    gemv(p, z, w.bs.data(), w.Gz.data());
    for (int64_t j = 0; j < n; ++j) {
        double acc = 0.0;
        for (int64_t a = 0; a < n; ++a) acc += w.jt(j, a) * w.rd[a];
        v[j] = acc;
    }
    for (int64_t i = 0; i < nact; ++i) {
        double acc = w.Gz[w.act[i]] - p.h[w.act[i]];
        for (int64_t k = 0; k < i; ++k) acc -= w.rr(k, i) * y[k];
        y[i] = acc / w.rr(i, i);
    }
    for (int64_t j = nact; j < n; ++j) y[j] = -v[j];
    for (int64_t i = nact - 1; i >= 0; --i) {
        double acc = y[i] + v[i];
        for (int64_t k = i + 1; k < nact; ++k) acc -= w.rr(i, k) * v[k];
        v[i] = acc / w.rr(i, i);
    }
    for (int64_t j = 0; j < nact; ++j) w.u[j] += v[j];
    for (int64_t j = 0; j < n; ++j) {
        const double yj = y[j];
        for (int64_t a = 0; a < n; ++a) z[a] += yj * w.jt(j, a);
    }
}

// Verify the final point and write s, lam.
int64_t accept(const Problem& p, Work& w, double hn, int64_t nact, const double* z, double* s, double* lam) {
    const int64_t n = p.n, m = p.m;
    std::fill(lam, lam + m, 0.0);
    for (int64_t j = 0; j < nact; ++j) lam[w.act[j]] = std::max(w.u[j], 0.0);
    gemv(p, z, w.bs.data(), w.Gz.data());
    const double ptol = ACCEPT_FEAS_TOL * (1.0 + hn);
    for (int64_t i = 0; i < m; ++i)
        if (!(w.Gz[i] - p.h[i] <= ptol)) return DAS_FAILED;
    gemv_t(p, lam, w.bs.data(), w.grad.data());
    double res = 0.0, scale = 0.0;
    for (int64_t a = 0; a < n; ++a) {
        double acc = 0.0;
        for (int64_t b = 0; b < n; ++b) acc += p.Pm(a, b) * z[b];
        scale = std::max({scale, std::abs(acc), std::abs(p.q[a]), std::abs(w.grad[a])});
        res = std::max(res, std::abs(acc + p.q[a] + w.grad[a]));
    }
    if (!(res <= STATIONARITY_TOL * (1.0 + scale))) return DAS_FAILED;
    const double atol = ACTIVE_TOL * (1.0 + hn);
    int64_t status = DAS_OPTIMAL;
    for (int64_t i = 0; i < m; ++i) {
        if (w.inA[i]) {
            s[i] = 0.0;
        } else {
            const double sl = p.h[i] - w.Gz[i];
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

// min 1/2 z'Pz + q'z s.t. Gz <= h; returns the status, *steps the steps taken.
int64_t dual_active_set(const Problem& p, Work& w, int64_t max_steps, double* z, double* s, double* lam,
                        int64_t* steps_out) {
    const int64_t n = p.n, m = p.m;
    double hn = 0.0;
    for (int64_t i = 0; i < m; ++i) hn = std::max(hn, std::abs(p.h[i]));
    const double ftol = FEAS_TOL * (1.0 + hn);
    // JT = J' = L^-1
    std::fill(w.JT.begin(), w.JT.end(), 0.0);
    for (int64_t i = 0; i < n; ++i) {
        w.jt(i, i) = 1.0;
        for (int64_t k = 0; k < i; ++k) {
            const double lik = p.Lp[i * n + k];
            for (int64_t a = 0; a <= k; ++a) w.jt(i, a) -= lik * w.jt(k, a);
        }
        const double inv = 1.0 / p.Lp[i * n + i];
        for (int64_t a = 0; a <= i; ++a) w.jt(i, a) *= inv;
    }
    // P^-1 = JT' JT, z = -P^-1 q, the row scales
    std::fill(w.Pinv.begin(), w.Pinv.end(), 0.0);
    for (int64_t j = 0; j < n; ++j)
        for (int64_t a = 0; a <= j; ++a) {
            const double ja = w.jt(j, a);
            for (int64_t b = 0; b <= a; ++b) w.Pinv[a * n + b] += ja * w.jt(j, b);
        }
    for (int64_t a = 0; a < n; ++a)
        for (int64_t b = 0; b < a; ++b) w.Pinv[b * n + a] = w.Pinv[a * n + b];
    for (int64_t a = 0; a < n; ++a) {
        double acc = 0.0;
        for (int64_t b = 0; b < n; ++b) acc += w.Pinv[a * n + b] * p.q[b];
        z[a] = -acc;
    }
    row_scales(p, w);
    std::fill(w.R.begin(), w.R.end(), 0.0);
    std::fill(w.inA.begin(), w.inA.end(), 0);
    std::fill(w.u.begin(), w.u.end(), 0.0);
    double* d = w.d.data();
    double* r = w.r.data();
    int64_t nact = 0, steps = 0;
    *steps_out = 0;
    while (true) {
        gemv(p, z, w.bs.data(), w.Gz.data());
        int64_t pr = -1;
        double worst = 0.0;
        for (int64_t i = 0; i < m; ++i) {
            const double v = w.Gz[i] - p.h[i];
            if (!std::isfinite(v)) {
                *steps_out = steps;
                return DAS_FAILED;
            }
            if (v > ftol && !w.inA[i]) {
                const double sc = v * w.ginv[i];
                if (sc > worst) {
                    worst = sc;
                    pr = i;
                }
            }
        }
        if (pr < 0) break;
        double sp = p.h[pr] - w.Gz[pr];
        w.u[nact] = 0.0;
        while (true) {
            steps += 1;
            *steps_out = steps;
            if (steps > max_steps) return DAS_FAILED;
            // d = J' n_p with n_p = -G_p
            double dn = 0.0;
            for (int64_t j = 0; j < n; ++j) {
                double acc = 0.0;
                for (int64_t a = p.lo[pr]; a < p.hi[pr]; ++a) acc -= w.jt(j, a) * p.Gm(pr, a);
                d[j] = acc;
                dn += acc * acc;
            }
            double d2 = 0.0;
            for (int64_t j = nact; j < n; ++j) d2 += d[j] * d[j];
            // r = R^-1 d[:nact]
            for (int64_t i = nact - 1; i >= 0; --i) {
                double acc = d[i];
                for (int64_t k = i + 1; k < nact; ++k) acc -= w.rr(i, k) * r[k];
                r[i] = acc / w.rr(i, i);
            }
            double t1 = std::numeric_limits<double>::infinity();
            int64_t kdrop = -1;
            for (int64_t j = 0; j < nact; ++j) {
                if (r[j] > 0.0) {
                    const double tj = std::max(w.u[j], 0.0) / r[j];
                    if (tj < t1) {
                        t1 = tj;
                        kdrop = j;
                    }
                }
            }
            if (d2 <= DEPENDENT_TOL * dn) {
                if (kdrop < 0) {
                    std::fill(w.lrow.begin(), w.lrow.end(), 0.0);
                    w.lrow[pr] = 1.0;
                    for (int64_t j = 0; j < nact; ++j) w.lrow[w.act[j]] = std::max(-r[j], 0.0);
                    if (certifies_infeasible(p, w.lrow.data(), hn, w.bs.data(), d)) return DAS_INFEASIBLE;
                    return DAS_FAILED;
                }
                for (int64_t j = 0; j < nact; ++j) w.u[j] -= t1 * r[j];
                w.u[nact] += t1;
                nact = drop(w, kdrop, nact);
                continue;
            }
            // zd = J[:, nact:] d[nact:], full step t2
            std::fill(w.zd.begin(), w.zd.end(), 0.0);
            for (int64_t j = nact; j < n; ++j) {
                const double dj = d[j];
                for (int64_t a = 0; a < n; ++a) w.zd[a] += dj * w.jt(j, a);
            }
            const double t2 = -sp / d2;
            const double t = std::min(t1, t2);
            for (int64_t a = 0; a < n; ++a) z[a] += t * w.zd[a];
            for (int64_t j = 0; j < nact; ++j) w.u[j] -= t * r[j];
            w.u[nact] += t;
            if (t2 <= t1) {
                for (int64_t j = n - 1; j > nact; --j) {
                    const double a = d[j - 1], b = d[j];
                    if (b == 0.0) continue;
                    const double hyp = std::hypot(a, b);
                    const double c = a / hyp, sn = b / hyp;
                    d[j - 1] = hyp;
                    d[j] = 0.0;
                    rotate_rows(w, j - 1, j, c, sn);
                }
                for (int64_t i = 0; i <= nact; ++i) w.rr(i, nact) = d[i];
                w.act[nact] = pr;
                w.inA[pr] = 1;
                nact += 1;
                break;
            }
            nact = drop(w, kdrop, nact);
            double acc = p.h[pr];
            for (int64_t a = p.lo[pr]; a < p.hi[pr]; ++a) acc -= p.Gm(pr, a) * z[a];
            sp = acc;
        }
    }
    for (int k = 0; k < REFINE_STEPS; ++k) refine(p, w, nact, z);
    return accept(p, w, hn, nact, z, s, lam);
}

void run_batch(int64_t B, int64_t n, int64_t m, const double* P, const double* q, const double* G, const double* h,
               const int64_t* lo, const int64_t* hi, const double* zb, const double* Lp, int64_t max_steps,
               double* z, double* s, double* lam, int64_t* status, int64_t* steps, const Groups& gr,
               const double* Su, int64_t T, const double* coef) {
    Work w(n, m, gr);
    for (int64_t b = 0; b < B; ++b) {
        Problem p{n, m, P + b * n * n, q + b * n, G + b * m * n, h + b * m, zb + b * n, Lp + b * n * n,
                  lo + b * m, hi + b * m, gr};
        if (gr.ng > 0) {
            p.Su = Su + b * T * 4 * n;
            p.coef = coef + b * m * 3;
        }
        status[b] = dual_active_set(p, w, max_steps, z + b * n, s + b * m, lam + b * m, steps + b);
    }
}

}  // namespace

// The batch entry points: B problems of the same size (n variables, m rows), each array
// C-contiguous with the batch first; dense rows. Returns 0.
extern "C" int64_t das_batch(int64_t B, int64_t n, int64_t m, const double* P, const double* q, const double* G,
                             const double* h, const int64_t* lo, const int64_t* hi, const double* zb,
                             const double* Lp, int64_t max_steps, double* z, double* s, double* lam,
                             int64_t* status, int64_t* steps) {
    run_batch(B, n, m, P, q, G, h, lo, hi, zb, Lp, max_steps, z, s, lam, status, steps, Groups{}, nullptr, 0,
              nullptr);
    return 0;
}

// The same with the rows grouped as the layer applies them: per sample Su (B, T, 4, n) and
// coef (B, m, 3); the groups grp (m), gt, gc, gk, gb (ng) shared by the batch.
extern "C" int64_t das_batch_grouped(int64_t B, int64_t n, int64_t m, const double* P, const double* q,
                                     const double* G, const double* h, const int64_t* lo, const int64_t* hi,
                                     const double* zb, const double* Lp, int64_t max_steps, double* z, double* s,
                                     double* lam, int64_t* status, int64_t* steps, int64_t T, const double* Su,
                                     const double* coef, int64_t ng, const int64_t* grp, const int64_t* gt,
                                     const int64_t* gc, const int64_t* gk, const int64_t* gb) {
    const Groups gr{ng, grp, gt, gc, gk, gb};
    run_batch(B, n, m, P, q, G, h, lo, hi, zb, Lp, max_steps, z, s, lam, status, steps, gr, Su, T, coef);
    return 0;
}
