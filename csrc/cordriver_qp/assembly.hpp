// Nominal trajectory, affine model, condensation and QP data of one corridor-QP sample: a
// line-by-line port of src/cordriver/planning/_numba/assembly.py (same loops, same order).
#pragma once

#include <algorithm>
#include <cmath>

#include "array.hpp"
#include "work.hpp"

namespace cordriver_qp {

constexpr double MIN_NOMINAL_SPEED = 1.0;  // numba assembly.MIN_NOMINAL_SPEED
constexpr double MIN_SEGMENT_SPEED = 0.1;  // numba assembly.MIN_SEGMENT_SPEED

// Group structure of the rows (numba row_groups): control and steering-rate rows dense, the
// two speed rows of step t one group on v_t, the 16 corner rows of a corridor step one group
// on (px, py, yaw).
inline void row_groups(i64 N, i64 num_rate, const VecI& corr_steps, const VecI& grp, const VecI& gt,
                       const VecI& gc, const VecI& gk, const VecI& gb) {
    grp.fill(-1);
    i64 r = 4 * N + 2 * num_rate;
    for (int bound = 0; bound < 2; ++bound)  // speed max rows, then speed min rows
        for (i64 t = 1; t <= N; ++t) grp[r++] = t - 1;
    for (i64 t = 1; t <= N; ++t) {
        gt[t - 1] = t;
        gc[t - 1] = 3;
        gk[t - 1] = 1;
    }
    for (i64 k = 0; k < corr_steps.size(); ++k) {
        const i64 g = N + k;
        gt[g] = corr_steps[k];
        gc[g] = 0;
        gk[g] = 3;
        for (int j = 0; j < 16; ++j) grp[r++] = g;
    }
    i64 acc = 0;
    for (i64 g = 0; g < gt.size(); ++g) {
        gb[g] = acc;
        acc += gk[g];
    }
}

// One step of the kinematic bicycle from x (4) under u (2) into out (numba _step).
inline void bicycle_step(const double* x, const double* u, double dt, double L, double* out) {
    const double px = x[0], py = x[1], yaw = x[2], v = x[3];
    out[0] = px + dt * v * std::cos(yaw);
    out[1] = py + dt * v * std::sin(yaw);
    out[2] = yaw + dt * v * std::tan(u[1]) / L;
    out[3] = v + dt * u[0];
}

// Exact rollout into X (N + 1, 4) of controls U (2N,) (numba rollout_sample).
inline void rollout_sample(const VecD& x0, const VecD& U, i64 N, double dt, double L, const MatD& X) {
    for (i64 j = 0; j < 4; ++j) X(0, j) = x0[j];
    for (i64 t = 0; t < N; ++t) bicycle_step(X[t].p, U.p + 2 * t, dt, L, X[t + 1].p);
}

// The angle a wrapped to (-pi, pi] (numba _wrap).
inline double wrap_angle(double a) { return std::atan2(std::sin(a), std::cos(a)); }

// The nominal along the reference (numba reference_nominal_sample, the twin of
// planning.dynamics.reference_nominal): positions interpolated between x0 and the tracked
// points, yaw and speed from the segments, controls from their differences (clipped).
inline void reference_nominal_sample(const VecD& x0, const MatD& ref, const VecI& track_steps, i64 N, double dt,
                                     double L, double amax, double dmax, const MatD& xbar, const MatD& ubar) {
    const i64 T = track_steps.size();
    Owned<double> pos_(2 * (N + 1)), speed_(N), yaw_(N);
    const MatD pos = pos_.mat(N + 1, 2);
    const VecD seg_speed = speed_.vec(), seg_yaw = yaw_.vec();
    for (i64 t = 0; t <= N; ++t) {
        // anchors: (0, x0) then (track_steps[k], ref[k])
        i64 k = 0;
        while (k < T && track_steps[k] <= t) ++k;
        k = std::min(k + 1, T);  // index in the anchor list (0: x0, i >= 1: track_steps[i - 1]); 1..T
        double t0, p0x, p0y;
        if (k == 1) {
            t0 = 0.0;
            p0x = x0[0];
            p0y = x0[1];
        } else {
            t0 = static_cast<double>(track_steps[k - 2]);
            p0x = ref(k - 2, 0);
            p0y = ref(k - 2, 1);
        }
        const double t1 = static_cast<double>(track_steps[k - 1]), p1x = ref(k - 1, 0), p1y = ref(k - 1, 1);
        double frac = (static_cast<double>(t) - t0) / (t1 - t0);
        frac = std::min(std::max(frac, 0.0), 1.0);
        pos(t, 0) = p0x * (1 - frac) + p1x * frac;
        pos(t, 1) = p0y * (1 - frac) + p1y * frac;
    }
    for (i64 t = 0; t < N; ++t) {
        const double dx = pos(t + 1, 0) - pos(t, 0);
        const double dy = pos(t + 1, 1) - pos(t, 1);
        seg_speed[t] = std::sqrt(dx * dx + dy * dy) / dt;
        seg_yaw[t] = std::atan2(dy, dx);
    }
    for (i64 j = 0; j < 4; ++j) xbar(0, j) = x0[j];
    for (i64 t = 1; t <= N; ++t) {
        const i64 k = std::min(t, N - 1);
        const double prev = xbar(t - 1, 2);
        if (seg_speed[k] > MIN_SEGMENT_SPEED)
            xbar(t, 2) = prev + wrap_angle(seg_yaw[k] - prev);
        else
            xbar(t, 2) = prev;
        xbar(t, 0) = pos(t, 0);
        xbar(t, 1) = pos(t, 1);
        xbar(t, 3) = seg_speed[k];
    }
    for (i64 t = 0; t < N; ++t) {
        const double a = (xbar(t + 1, 3) - xbar(t, 3)) / dt;
        ubar(t, 0) = std::min(std::max(a, -amax), amax);
        const double rate = (xbar(t + 1, 2) - xbar(t, 2)) / dt;
        const double st = std::atan(L * rate / std::max(xbar(t, 3), MIN_NOMINAL_SPEED));
        ubar(t, 1) = std::min(std::max(st, -dmax), dmax);
    }
}

// The Jacobians A (4, 4), B (4, 2) of one step at (xbar_t, ubar_t) (part of numba
// condense_sample).
inline void step_jacobians(const VecD& xt, const VecD& ut, double dt, double L, const MatD& A, const MatD& Bm) {
    const double yaw = xt[2], v = xt[3];
    const double st = ut[1];
    const double cy = std::cos(yaw), sy = std::sin(yaw);
    A.fill(0.0);
    for (i64 i = 0; i < 4; ++i) A(i, i) = 1.0;
    A(0, 2) = -dt * v * sy;
    A(0, 3) = dt * cy;
    A(1, 2) = dt * v * cy;
    A(1, 3) = dt * sy;
    A(2, 3) = dt * std::tan(st) / L;
    Bm.fill(0.0);
    const double cs = std::cos(st);
    Bm(2, 1) = dt * v / (L * (cs * cs));
    Bm(3, 0) = dt;
}

// Linearize about the nominal and condense (numba condense_sample):
// X_t = Sx[t] x0 + Su[t] U + w[t] for t = 0..N.
inline void condense_sample(const MatD& xbar, const MatD& ubar, i64 N, double dt, double L, const Ten3D& Sx,
                            const Ten3D& Su, const MatD& w) {
    const i64 n = 2 * N;
    double a_[16], b_[8], c[4], f[4];
    const MatD A{a_, 4, 4}, Bm{b_, 4, 2};
    Owned<double> tmp_(4 * n);
    const MatD tmp = tmp_.mat(4, n);
    Sx[0].fill(0.0);
    for (i64 i = 0; i < 4; ++i) Sx(0, i, i) = 1.0;
    Su[0].fill(0.0);
    w[0].fill(0.0);
    for (i64 t = 0; t < N; ++t) {
        step_jacobians(xbar[t], ubar[t], dt, L, A, Bm);
        bicycle_step(xbar[t].p, ubar[t].p, dt, L, f);
        for (i64 i = 0; i < 4; ++i) {
            double acc = f[i];
            for (i64 j = 0; j < 4; ++j) acc -= A(i, j) * xbar(t, j);
            for (i64 j = 0; j < 2; ++j) acc -= Bm(i, j) * ubar(t, j);
            c[i] = acc;
        }
        // next blocks
        for (i64 i = 0; i < 4; ++i) {
            for (i64 j = 0; j < 4; ++j) {
                double acc = 0.0;
                for (i64 k = 0; k < 4; ++k) acc += A(i, k) * Sx(t, k, j);
                Sx(t + 1, i, j) = acc;
            }
            double acc = c[i];
            for (i64 k = 0; k < 4; ++k) acc += A(i, k) * w(t, k);
            w(t + 1, i) = acc;
            for (i64 j = 0; j < 2 * t; ++j) {
                double a2 = 0.0;
                for (i64 k = 0; k < 4; ++k) a2 += A(i, k) * Su(t, k, j);
                tmp(i, j) = a2;
            }
        }
        for (i64 i = 0; i < 4; ++i) {
            for (i64 j = 0; j < n; ++j) Su(t + 1, i, j) = j < 2 * t ? tmp(i, j) : 0.0;
            Su(t + 1, i, 2 * t) = Bm(i, 0);
            Su(t + 1, i, 2 * t + 1) = Bm(i, 1);
        }
    }
}

// Half-plane j of a rectangle (numba _half_plane): outward normal (nx, ny), offset b and the
// normal's derivative (dnx, dny) in the rectangle's yaw.
struct HalfPlane {
    double nx, ny, b, dnx, dny;
};

inline HalfPlane half_plane(const VecD& rect, i64 j) {
    const double cx = rect[0], cy = rect[1], psi = rect[2], ln = rect[3], wd = rect[4];
    const double c = std::cos(psi), s = std::sin(psi);
    double nx, ny, dnx, dny, half;
    if (j == 0) {
        nx = c, ny = s, dnx = -s, dny = c, half = 0.5 * ln;
    } else if (j == 1) {
        nx = -c, ny = -s, dnx = s, dny = -c, half = 0.5 * ln;
    } else if (j == 2) {
        nx = -s, ny = c, dnx = -c, dny = -s, half = 0.5 * wd;
    } else {
        nx = s, ny = -c, dnx = c, dny = s, half = 0.5 * wd;
    }
    return {nx, ny, nx * cx + ny * cy + half, dnx, dny};
}

// Adds the tracking cost sum_k w_k sum_c Q_c (X_{t_k,c} - ref_{k,c})^2 to P, q (zeroed
// before); returns its constant (numba _tracking_cost).
inline double tracking_cost(const MatD& Xc, const MatD& ref, const VecD& Qw, const Ten3D& Su,
                            const VecI& track_steps, const VecD& knot_w, const VecD& track_mask, const MatD& P,
                            const VecD& q) {
    double cnst = 0.0;
    const i64 D = ref.cols();
    for (i64 k = 0; k < track_steps.size(); ++k) {
        const i64 t = track_steps[k];
        for (i64 c = 0; c < 4; ++c) {
            if (track_mask[c] == 0.0 || c >= D) continue;
            const double wgt = knot_w[k] * Qw[c];
            const double e0 = Xc(t, c) - ref(k, c);
            cnst += wgt * e0 * e0;
            for (i64 a = 0; a < 2 * t; ++a) {
                const double ma = 2.0 * wgt * Su(t, c, a);
                if (ma != 0.0) {
                    q[a] += ma * e0;
                    for (i64 b = 0; b < 2 * t; ++b) P(a, b) += ma * Su(t, c, b);
                }
            }
        }
    }
    return cnst;
}

// Adds the terminal yaw / speed terms (target 0), u' R u and the control-rate cost (u_{-1} =
// uprev) to P, q and their constant to cnst, which it returns (numba _terminal_and_control_cost).
inline double terminal_and_control_cost(double cnst, const MatD& Xc, const VecD& uprev, const VecD& Rw,
                                        const Ten3D& Su, const VecD& fpar, i64 N, const MatD& P, const VecD& q) {
    const i64 n = 2 * N;
    for (i64 j = 0; j < 2; ++j) {
        const double wgt = fpar[F_TW0 + j];
        if (wgt == 0.0) continue;
        const double e0 = Xc(N, 2 + j);
        cnst += wgt * e0 * e0;
        for (i64 a = 0; a < n; ++a) {
            const double ma = 2.0 * wgt * Su(N, 2 + j, a);
            if (ma != 0.0) {
                q[a] += ma * e0;
                for (i64 b = 0; b < n; ++b) P(a, b) += ma * Su(N, 2 + j, b);
            }
        }
    }
    for (i64 t = 0; t < N; ++t) {
        P(2 * t, 2 * t) += 2.0 * Rw[0];
        P(2 * t + 1, 2 * t + 1) += 2.0 * Rw[1];
    }
    for (i64 j = 0; j < 2; ++j) {
        const double rw = fpar[F_RW0 + j];
        if (rw == 0.0) continue;
        for (i64 t = 0; t < N; ++t) {
            const i64 a = 2 * t + j;
            P(a, a) += 2.0 * rw;
            if (t > 0) {
                P(a - 2, a - 2) += 2.0 * rw;
                P(a, a - 2) -= 2.0 * rw;
                P(a - 2, a) -= 2.0 * rw;
            }
        }
        q[j] -= 2.0 * rw * uprev[j];
        cnst += rw * uprev[j] * uprev[j];
    }
    return cnst;
}

// The control box, steering-rate and speed rows (qp.row_layout order) into G, h (zeroed
// before); returns the first corridor row (numba _box_and_speed_rows).
inline i64 box_and_speed_rows(const MatD& Xc, const VecD& uprev, const Ten3D& Su, const VecD& fpar,
                              const VecI& ipar, const MatD& G, const VecD& h, const MatD& coef) {
    const i64 N = ipar[I_N];
    const i64 n = 2 * N;
    i64 r = 0;
    const double amax = fpar[F_AMAX], dmax = fpar[F_DMAX];
    const double sgns[2] = {1.0, -1.0};
    for (int s = 0; s < 2; ++s) {  // accel max, accel min
        for (i64 t = 0; t < N; ++t) {
            G(r + t, 2 * t) = sgns[s];
            h[r + t] = amax;
        }
        r += N;
    }
    for (int s = 0; s < 2; ++s) {  // steer max, steer min
        for (i64 t = 0; t < N; ++t) {
            G(r + t, 2 * t + 1) = sgns[s];
            h[r + t] = dmax;
        }
        r += N;
    }
    const double dr = fpar[F_RATE] * fpar[F_DT];
    const i64 t_first = ipar[I_RATE_FIRST] ? 0 : 1;
    for (const double sgn : sgns) {
        for (i64 t = t_first; t < N; ++t) {
            G(r, 2 * t + 1) = sgn;
            if (t == 0) {
                h[r] = dr + sgn * uprev[1];
            } else {
                G(r, 2 * t - 1) = -sgn;
                h[r] = dr;
            }
            ++r;
        }
    }
    const double vmin = fpar[F_VMIN], vmax = fpar[F_VMAX];
    for (i64 t = 1; t <= N; ++t) {
        for (i64 a = 0; a < n; ++a) G(r, a) = Su(t, 3, a);
        h[r] = vmax - Xc(t, 3);
        coef(r, 0) = 1.0;
        ++r;
    }
    for (i64 t = 1; t <= N; ++t) {
        for (i64 a = 0; a < n; ++a) G(r, a) = -Su(t, 3, a);
        h[r] = -vmin + Xc(t, 3);
        coef(r, 0) = -1.0;
        ++r;
    }
    return r;
}

// The footprint and corridor of the corridor rows (arguments of numba _corridor_rows).
struct CorridorGeometry {
    const Ten3D& Su;
    const MatD& corr;
    i64 yaw_mode;
    const VecI& corr_steps;
    const MatD& corners;
};

// The corridor rows (knot, corner, half-plane) from row r on: each footprint corner (rotation
// linearized at the nominal yaw, or at 0 with yaw_mode 1) inside each half-plane (numba
// _corridor_rows).
inline void corridor_rows(i64 r, const MatD& Xc, const MatD& xbar, const CorridorGeometry& geo, const MatD& G,
                          const VecD& h, const MatD& coef) {
    const Ten3D& Su = geo.Su;
    for (i64 k = 0; k < geo.corr_steps.size(); ++k) {
        const i64 t = geo.corr_steps[k];
        const double th = geo.yaw_mode == 0 ? xbar(t, 2) : 0.0;
        const double ct = std::cos(th), st = std::sin(th);
        HalfPlane hps[4];  // the rectangle's four sides, once per step (not once per corner)
        for (i64 j = 0; j < 4; ++j) hps[j] = half_plane(geo.corr[k], j);
        for (i64 cc = 0; cc < 4; ++cc) {
            const double lx = geo.corners(cc, 0), ly = geo.corners(cc, 1);
            const double rcx = ct * lx - st * ly, rcy = st * lx + ct * ly;   // R c
            const double dcx = -st * lx - ct * ly, dcy = ct * lx - st * ly;  // R' c
            const double ptx = Xc(t, 0) + rcx + dcx * (Xc(t, 2) - th);
            const double pty = Xc(t, 1) + rcy + dcy * (Xc(t, 2) - th);
            for (i64 j = 0; j < 4; ++j) {
                const HalfPlane& hp = hps[j];
                const double nd = hp.nx * dcx + hp.ny * dcy;
                for (i64 a = 0; a < 2 * t; ++a) G(r, a) = hp.nx * Su(t, 0, a) + hp.ny * Su(t, 1, a) + nd * Su(t, 2, a);
                h[r] = hp.b - hp.nx * ptx - hp.ny * pty;
                coef(r, 0) = hp.nx;
                coef(r, 1) = hp.ny;
                coef(r, 2) = nd;
                ++r;
            }
        }
    }
}

// QP data of sample b about its condensed model and nominal xbar: Xc, P, q, G, h, coef;
// returns the objective constant (numba build_sample; row order as qp.row_layout).
inline double build_sample(const Statics& st, const Work& wk, i64 b, const MatD& xbar) {
    const VecI& ipar = wk.ipar;
    const VecD& fpar = st.fpar;
    const i64 N = ipar[I_N];
    const VecD x0 = wk.x0[b];
    const Ten3D Sx = wk.Sx[b], Su = wk.Su[b];
    const MatD w = wk.w[b], Xc = wk.Xc[b];
    const MatD P = wk.P[b], G = wk.G[b], coef = wk.coef[b];
    const VecD q = wk.q[b], h = wk.h[b];
    for (i64 t = 0; t <= N; ++t)
        for (i64 i = 0; i < 4; ++i) {
            double acc = w(t, i);
            for (i64 j = 0; j < 4; ++j) acc += Sx(t, i, j) * x0[j];
            Xc(t, i) = acc;
        }
    P.fill(0.0);
    q.fill(0.0);
    double cnst = tracking_cost(Xc, wk.ref[b], wk.Qw[b], Su, st.track_steps, st.knot_w, st.track_mask, P, q);
    cnst = terminal_and_control_cost(cnst, Xc, wk.uprev[b], wk.Rw[b], Su, fpar, N, P, q);
    G.fill(0.0);
    const i64 r = box_and_speed_rows(Xc, wk.uprev[b], Su, fpar, ipar, G, h, coef);
    const MatD corr = wk.corr[b];
    corridor_rows(r, Xc, xbar, CorridorGeometry{Su, corr, ipar[I_YAW_MODE], st.corr_steps, st.corners}, G, h,
                  coef);
    return cnst;
}

// The soft-row mask (0 / 1): the speed and corridor rows (numba soft_mask_sample).
inline void soft_mask_sample(i64 N, i64 num_rate, i64 num_corr_rows, const VecI& soft) {
    soft.fill(0);
    const i64 r0 = 4 * N + 2 * num_rate;
    for (i64 i = r0; i < r0 + 2 * N + num_corr_rows; ++i) soft[i] = 1;
}

}  // namespace cordriver_qp
