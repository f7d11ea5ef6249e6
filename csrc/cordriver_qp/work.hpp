// The layout shared with the Python side: the parameter-vector indices, the problem's packed
// constant arrays (Statics, from numba drivers.pack_statics' sf / si) and one solve's buffers
// (Work, from drivers.work_buffers' fw / iw; Grads, from the gradient buffer gb). A port of
// the layout code of src/cordriver/planning/_numba/drivers.py (statics, _float_views,
// _int_views, _input_views, grad_views): the same blocks in the same order, so that numba and
// this core read and write the same buffers.
#pragma once

#include "array.hpp"
#include "linalg.hpp"

namespace cordriver_qp {

// indices into the float parameter vector fpar (numba assembly.F_*)
enum : i64 { F_DT, F_L, F_AMAX, F_DMAX, F_RATE, F_VMIN, F_VMAX, F_RHO, F_MUS, F_TOL, F_RW0, F_RW1, F_EPS,
             F_TW0, F_TW1, NUM_F };
// indices into the int parameter vector ipar (numba assembly.I_*)
enum : i64 { I_N, I_RATE_FIRST, I_YAW_MODE, I_MAX_ITER, I_NOMINAL, I_SQP, I_REFINE, I_AS_STEPS, NUM_I };
// indices into the interior point's settings vector ipm_par (numba ipm.P_*)
enum : i64 { P_EARLY_TOL, P_EARLY_ROUNDS, P_POLISH_ROUNDS, P_LOOSE_TOL, P_TIGHT_LOOSE_TOL, P_STALL_ITERS,
             NUM_P };
// nominal modes (numba assembly.NOMINAL_*)
enum : i64 { NOMINAL_CONSTANT = 0, NOMINAL_REFERENCE = 1, NOMINAL_GIVEN = 2 };
// layer status codes: the values of cordriver.planning.status.Status
enum : i64 { ST_SOLVED = 0, ST_SLACK = 1, ST_FAILED = 2 };
constexpr i64 DAS_NOT_RUN = -1;  // das_code of a sample whose hard QP skipped the dual active set
constexpr i64 STAGE_DONE = -1;   // stage of a finished sample; >= 0: the SQP iteration to resume
constexpr i64 STATIC_HEADER = 9;  // si[:9]: the lengths of pack_statics' blocks
constexpr i64 WORK_HEADER = 8;    // iw[:8] = (B, N, m, T, D, Kc, K, len(ipar))

// The problem's constant arrays (numba drivers.Statics): fpar (NUM_F,), ipar (NUM_I,), the
// tracked steps (T,), their weights (T,), the tracked state mask (4,), the corridor steps
// (Kc,), the footprint corners (4, 2), the soft-row mask (m,) (0 / 1), the control box zb (n,),
// the row groups (grp (m,), gt, gc, gk, gb (groups,)), ipm_par (NUM_P,), steps per keyframe.
struct Statics {
    VecD fpar;
    VecI ipar;
    VecI track_steps;
    VecD knot_w;
    VecD track_mask;
    VecI corr_steps;
    MatD corners;
    VecI soft;
    VecD zb;
    VecI grp, gt, gc, gk, gb;
    VecD ipm_par;
    i64 knot_every;
};

inline Statics statics(double* sf, i64* si) {
    const i64 nf = si[0], ni = si[1], T = si[2], Kc = si[3], m = si[4], n = si[5], ng = si[6], ke = si[7],
              npar = si[8];
    Cutter<i64> ci{si, STATIC_HEADER};
    Statics st;
    st.ipar = ci.vec(ni);
    st.track_steps = ci.vec(T);
    st.corr_steps = ci.vec(Kc);
    st.soft = ci.vec(m);
    st.grp = ci.vec(m);
    st.gt = ci.vec(ng);
    st.gc = ci.vec(ng);
    st.gk = ci.vec(ng);
    st.gb = ci.vec(ng);
    Cutter<double> cf{sf, 0};
    st.fpar = cf.vec(nf);
    st.knot_w = cf.vec(T);
    st.track_mask = cf.vec(4);
    st.corners = cf.mat(4, 2);
    st.zb = cf.vec(n);
    st.ipm_par = cf.vec(npar);
    st.knot_every = ke;
    return st;
}

// The arrays of one solve (numba drivers.Work; moved coordinates; see its docstring for the
// meaning of each field). Shapes: B samples, N steps, n = 2N controls, m rows, T tracked
// steps of D reference columns, Kc corridor steps, K keyframes.
struct Work {
    i64 B, N, m, T, D, Kc, K;
    // floats, in buffer order
    MatD x0;      // (B, 4)
    MatD uprev;   // (B, 2)
    Ten3D ref;    // (B, T, D)
    Ten3D corr;   // (B, Kc, 5)
    MatD Qw;      // (B, 4)
    MatD Rw;      // (B, 2)
    Ten3D xbar;   // (B, N+1, 4)
    Ten3D ubar;   // (B, N, 2)
    Ten4D Sx;     // (B, N+1, 4, 4)
    Ten4D Su;     // (B, N+1, 4, n)
    Ten3D w;      // (B, N+1, 4)
    Ten3D Xc;     // (B, N+1, 4)
    Ten3D P;      // (B, n, n)
    MatD q;       // (B, n)
    Ten3D G;      // (B, m, n)
    MatD h;       // (B, m)
    MatD U;       // (B, n)
    MatD s, lam, sig, lsig;  // (B, m) each
    Ten3D coef;   // (B, m, 3)
    Ten3D Lp;     // (B, n, n)
    VecD cnst;    // (B,)  (numba: const)
    MatD off;     // (B, 2)
    Ten3D X;      // (B, N, 4)
    Ten3D traj;   // (B, K, 2)
    Ten3D roll;   // (B, N, 4)
    VecD obj, viol, dev;  // (B,)
    VecD dmove;   // (1,)
    // ints, in buffer order
    VecI ipar;    // (len(ipar),)
    VecI used_soft;  // (B,)
    MatI lo, hi;  // (B, m)
    VecI status, iters, lp_ok, stage, das_code, das_iters, ok;  // (B,)
};

inline Work work_views(double* fw, i64* iw) {
    Work w;
    w.B = iw[0];
    w.N = iw[1];
    w.m = iw[2];
    w.T = iw[3];
    w.D = iw[4];
    w.Kc = iw[5];
    w.K = iw[6];
    const i64 B = w.B, N = w.N, m = w.m, n = 2 * N;
    Cutter<double> c{fw, 0};
    w.x0 = c.mat(B, 4);
    w.uprev = c.mat(B, 2);
    w.ref = c.ten3(B, w.T, w.D);
    w.corr = c.ten3(B, w.Kc, 5);
    w.Qw = c.mat(B, 4);
    w.Rw = c.mat(B, 2);
    w.xbar = c.ten3(B, N + 1, 4);
    w.ubar = c.ten3(B, N, 2);
    w.Sx = c.ten4(B, N + 1, 4, 4);
    w.Su = c.ten4(B, N + 1, 4, n);
    w.w = c.ten3(B, N + 1, 4);
    w.Xc = c.ten3(B, N + 1, 4);
    w.P = c.ten3(B, n, n);
    w.q = c.mat(B, n);
    w.G = c.ten3(B, m, n);
    w.h = c.mat(B, m);
    w.U = c.mat(B, n);
    w.s = c.mat(B, m);
    w.lam = c.mat(B, m);
    w.sig = c.mat(B, m);
    w.lsig = c.mat(B, m);
    w.coef = c.ten3(B, m, 3);
    w.Lp = c.ten3(B, n, n);
    w.cnst = c.vec(B);
    w.off = c.mat(B, 2);
    w.X = c.ten3(B, N, 4);
    w.traj = c.ten3(B, w.K, 2);
    w.roll = c.ten3(B, N, 4);
    w.obj = c.vec(B);
    w.viol = c.vec(B);
    w.dev = c.vec(B);
    w.dmove = c.vec(1);
    Cutter<i64> ci{iw, WORK_HEADER};
    w.ipar = ci.vec(iw[7]);
    w.used_soft = ci.vec(B);
    w.lo = ci.mat(B, m);
    w.hi = ci.mat(B, m);
    w.status = ci.vec(B);
    w.iters = ci.vec(B);
    w.lp_ok = ci.vec(B);
    w.stage = ci.vec(B);
    w.das_code = ci.vec(B);
    w.das_iters = ci.vec(B);
    w.ok = ci.vec(B);
    return w;
}

// Length of the float buffer (numba drivers._float_size).
inline i64 float_size(i64 B, i64 N, i64 m, i64 T, i64 D, i64 Kc, i64 K) {
    const i64 n = 2 * N;
    i64 per = 4 + 2 + T * D + 5 * Kc + 4 + 2 + 4 * (N + 1) + 2 * N + 16 * (N + 1) + 4 * n * (N + 1) + 8 * (N + 1);
    per += 2 * n * n + 2 * n + m * n + 5 * m + 3 * m + 1 + 2 + 8 * N + 2 * K + 3;
    return B * per + 1;
}

// Length of the int buffer for ni int parameters.
inline i64 int_size(i64 B, i64 m, i64 ni) { return WORK_HEADER + ni + 8 * B + 2 * B * m; }

// Gradients of the loss w.r.t. the inputs (numba drivers.Grads; weights per sample, not in
// log form) and w.r.t. the terminal yaw / speed weights Tw (B, 2).
struct Grads {
    MatD x0, uprev;
    Ten3D ref, corr;
    MatD Qw, Rw, Tw;
};

inline Grads grad_views(double* gb, const i64* iw) {
    const i64 B = iw[0], T = iw[3], D = iw[4], Kc = iw[5];
    Cutter<double> c{gb, 0};
    Grads g;
    g.x0 = c.mat(B, 4);
    g.uprev = c.mat(B, 2);
    g.ref = c.ten3(B, T, D);
    g.corr = c.ten3(B, Kc, 5);
    g.Qw = c.mat(B, 4);
    g.Rw = c.mat(B, 2);
    g.Tw = c.mat(B, 2);
    return g;
}

// Length of the gradient buffer (numba drivers.grad_size).
inline i64 grad_size(const i64* iw) { return iw[0] * (14 + iw[3] * iw[4] + 5 * iw[5]); }

// Sample b's rows as the solvers apply them (numba drivers._ops).
inline RowOps sample_ops(const Statics& st, const Work& wk, i64 b) {
    return RowOps{wk.G[b], wk.lo[b], wk.hi[b], wk.Su[b], st.grp, wk.coef[b], st.gt, st.gc, st.gk, st.gb};
}

}  // namespace cordriver_qp
