// The layer's compiled backward over a chunk [b0, b1) of the batch: one solved sample's
// adjoint through the QP data to the layer inputs, the batch loop, the log-weights' gradients.
// A line-by-line port of src/cordriver/planning/_numba/drivers.py (_corridor_adjoint,
// backward_sample, backward_chunk, _log_weight_grads, log_weight_grads).
#pragma once

#include <cmath>

#include "array.hpp"
#include "assembly.hpp"
#include "iterate.hpp"
#include "kkt.hpp"
#include "work.hpp"

namespace cordriver_qp {

// Sample b's solution arrays as an Iterate (numba drivers._iterate).
inline Iterate sample_iterate(const Work& wk, i64 b) { return {wk.U[b], wk.s[b], wk.lam[b], wk.sig[b], wk.lsig[b]}; }

// The corridor rows' share of sample b's adjoint, rows from r on: gradients to the rectangles
// gcorr (Kc, 5) and to the affine states gXc (N+1, 4) (numba drivers._corridor_adjoint).
inline void corridor_adjoint(const Statics& st, const Work& wk, i64 b, const VecD& dz, const VecD& nu,
                             const VecD& lam_eff, i64 r, const MatD& gXc, const MatD& gcorr) {
    const VecD U = wk.U[b];
    const Ten3D Su = wk.Su[b];
    const MatD Xc = wk.Xc[b], xbar = wk.xbar[b], corr = wk.corr[b], corners = st.corners;
    const i64 yaw_mode = wk.ipar[I_YAW_MODE];
    for (i64 k = 0; k < st.corr_steps.size(); ++k) {
        const i64 t = st.corr_steps[k];
        const double th = yaw_mode == 0 ? xbar(t, 2) : 0.0;
        const double ct = std::cos(th), stt = std::sin(th);
        double sz0 = 0.0, sz1 = 0.0, sz2 = 0.0, sd0 = 0.0, sd1 = 0.0, sd2 = 0.0;
        for (i64 a = 0; a < 2 * t; ++a) {
            sz0 += Su(t, 0, a) * U[a];
            sz1 += Su(t, 1, a) * U[a];
            sz2 += Su(t, 2, a) * U[a];
            sd0 += Su(t, 0, a) * dz[a];
            sd1 += Su(t, 1, a) * dz[a];
            sd2 += Su(t, 2, a) * dz[a];
        }
        const VecD rect = corr[k];
        HalfPlane hps[4];  // the rectangle's four sides, once per step (not once per corner)
        for (i64 j = 0; j < 4; ++j) hps[j] = half_plane(rect, j);
        for (i64 cc = 0; cc < 4; ++cc) {
            const double lx = corners(cc, 0), ly = corners(cc, 1);
            const double rcx = ct * lx - stt * ly, rcy = stt * lx + ct * ly;
            const double dcx = -stt * lx - ct * ly, dcy = ct * lx - stt * ly;
            const double ptx = Xc(t, 0) + rcx + dcx * (Xc(t, 2) - th);
            const double pty = Xc(t, 1) + rcy + dcy * (Xc(t, 2) - th);
            // E z and E dz, E = Su[0:2] + (R'c) Su[2]
            const double ezx = sz0 + dcx * sz2, ezy = sz1 + dcy * sz2;
            const double edx = sd0 + dcx * sd2, edy = sd1 + dcy * sd2;
            for (i64 j = 0; j < 4; ++j) {
                const HalfPlane& hp = hps[j];
                const double gamma = -nu[r];
                if (gamma != 0.0 || lam_eff[r] != 0.0) {
                    const double le = lam_eff[r];
                    const double gnx = le * edx + nu[r] * ezx - gamma * ptx;
                    const double gny = le * edy + nu[r] * ezy - gamma * pty;
                    gcorr(k, 0) += gamma * hp.nx;
                    gcorr(k, 1) += gamma * hp.ny;
                    gcorr(k, 2) += (gnx + gamma * rect[0]) * hp.dnx + (gny + gamma * rect[1]) * hp.dny;
                    if (j < 2)
                        gcorr(k, 3) += 0.5 * gamma;
                    else
                        gcorr(k, 4) += 0.5 * gamma;
                    gXc(t, 0) += -gamma * hp.nx;
                    gXc(t, 1) += -gamma * hp.ny;
                    gXc(t, 2) += -gamma * (hp.nx * dcx + hp.ny * dcy);
                }
                r += 1;
            }
        }
    }
}

// The cost terms' share of sample b's adjoint (the first part of numba
// drivers.backward_sample after the KKT solve): tracking, terminal and control weights.
inline void cost_adjoint(const Statics& st, const Work& wk, i64 b, const VecD& dz, const MatD& gXc,
                         const Grads& gr) {
    const i64 N = wk.ipar[I_N];
    const i64 n = 2 * N;
    const VecD fp = st.fpar;
    const VecD U = wk.U[b];
    const Ten3D Su = wk.Su[b];
    const MatD Xc = wk.Xc[b], ref = wk.ref[b];
    const VecD gQ = gr.Qw[b], gR = gr.Rw[b], guprev = gr.uprev[b];
    const MatD gref = gr.ref[b];
    // tracking cost
    const i64 D = ref.cols();
    for (i64 k = 0; k < st.track_steps.size(); ++k) {
        const i64 t = st.track_steps[k];
        for (i64 c = 0; c < 4; ++c) {
            if (st.track_mask[c] == 0.0 || c >= D) continue;
            const double wgt = st.knot_w[k] * wk.Qw(b, c);
            double md = 0.0, mz = 0.0;
            for (i64 a = 0; a < 2 * t; ++a) {
                md += Su(t, c, a) * dz[a];
                mz += Su(t, c, a) * U[a];
            }
            const double e0 = Xc(t, c) - ref(k, c);
            gQ[c] += st.knot_w[k] * 2.0 * md * (mz + e0);
            gref(k, c) += -2.0 * wgt * md;
            gXc(t, c) += 2.0 * wgt * md;
        }
    }
    for (i64 j = 0; j < 2; ++j) {
        const double wgt = fp[F_TW0 + j];
        if (wgt != 0.0) {
            double md = 0.0, mz = 0.0;
            for (i64 a = 0; a < n; ++a) {
                md += Su(N, 2 + j, a) * dz[a];
                mz += Su(N, 2 + j, a) * U[a];
            }
            gXc(N, 2 + j) += 2.0 * wgt * md;
            // the weight's own gradient, as Q's above (target 0: e0 = Xc)
            gr.Tw(b, j) += 2.0 * md * (mz + Xc(N, 2 + j));
        }
    }
    for (i64 t = 0; t < N; ++t) {
        gR[0] += 2.0 * dz[2 * t] * U[2 * t];
        gR[1] += 2.0 * dz[2 * t + 1] * U[2 * t + 1];
    }
    for (i64 j = 0; j < 2; ++j) {
        const double rw = fp[F_RW0 + j];
        if (rw != 0.0) guprev[j] += -2.0 * rw * dz[j];
    }
}

// Adjoint of solved sample b (numba drivers.backward_sample): gradients of the loss w.r.t. the
// layer inputs, added to the rows b of gr; false when the KKT system could not be factored.
// gU (2N,) and gX (N, 4): the output gradients (controls, linear-model states of steps 1..N).
// The linearization point is held fixed (see docs/qp.md).
inline bool backward_sample(const Statics& st, const Work& wk, i64 b, const VecD& gU, const MatD& gX,
                            const Grads& gr) {
    const i64 N = wk.ipar[I_N];
    const i64 n = 2 * N;
    const Ten3D Su = wk.Su[b];
    const i64 m = wk.G.n1;
    Owned<double> g_buf(n), gXc_buf((N + 1) * 4, true), dz_buf(n, true), nu_buf(m, true), le_buf(m, true);
    const VecD g = g_buf.vec(), dz = dz_buf.vec(), nu = nu_buf.vec(), lam_eff = le_buf.vec();
    const MatD gXc = gXc_buf.mat(N + 1, 4);
    for (i64 a = 0; a < n; ++a) g[a] = gU[a];
    for (i64 t = 1; t < N + 1; ++t) {
        for (i64 i = 0; i < 4; ++i) {
            const double gi = gX(t - 1, i);
            if (gi != 0.0) {
                gXc(t, i) += gi;
                for (i64 a = 0; a < 2 * t; ++a) g[a] += Su(t, i, a) * gi;
            }
        }
    }
    const Factor fac{wk.Lp[b], wk.lp_ok[b] != 0};
    const bool ok = kkt_backward(wk.P[b], fac, wk.G[b], wk.lo[b], wk.hi[b], st.soft, wk.used_soft[b] != 0,
                                 st.fpar[F_MUS], sample_iterate(wk, b), g, KktAdjoint{dz, nu, lam_eff});
    if (!ok) return false;
    cost_adjoint(st, wk, b, dz, gXc, gr);
    const VecD guprev = gr.uprev[b];
    // rows: dh_i = -nu_i
    i64 r = 4 * N;
    const i64 t_first = wk.ipar[I_RATE_FIRST] ? 0 : 1;
    const i64 num_rate = N - t_first;
    if (t_first == 0) guprev[1] += -nu[r] + nu[r + num_rate];
    r += 2 * num_rate;
    for (i64 t = 1; t < N + 1; ++t) {
        gXc(t, 3) += nu[r];  // h = vmax - Xc  -> dL/dXc = -dh = nu
        r += 1;
    }
    for (i64 t = 1; t < N + 1; ++t) {
        gXc(t, 3) -= nu[r];
        r += 1;
    }
    corridor_adjoint(st, wk, b, dz, nu, lam_eff, r, gXc, gr.corr[b]);
    const Ten3D Sx = wk.Sx[b];
    for (i64 t = 0; t < N + 1; ++t) {
        for (i64 j = 0; j < 4; ++j) {
            double acc = 0.0;
            for (i64 i = 0; i < 4; ++i) acc += Sx(t, i, j) * gXc(t, i);
            gr.x0(b, j) += acc;
        }
    }
    return true;
}

// Rows b of every gradient field set to 0.
inline void zero_sample_grads(const Grads& gr, i64 b) {
    gr.x0[b].fill(0.0);
    gr.uprev[b].fill(0.0);
    gr.ref[b].fill(0.0);
    gr.corr[b].fill(0.0);
    gr.Qw[b].fill(0.0);
    gr.Rw[b].fill(0.0);
    gr.Tw[b].fill(0.0);
}

// Adjoint of the forward on samples [b0, b1) from the gradients of its three outputs g_traj
// (B, K, 2), g_controls (B, N, 2), g_states (B, N, 4) into the gradient buffer gb (grad_views;
// ok in the work buffers) (numba drivers.backward_chunk, less its log-weight step: see
// log_weight_grads). A failed sample's gradient is only that of the move back from the state
// origin; one whose KKT system could not be factored gets 0. Returns all_ok for the chunk.
inline bool backward_chunk(const Ten3D& g_traj, const Ten3D& g_controls, const Ten3D& g_states, double* sf,
                           i64* si, double* fw, i64* iw, double* gb, i64 b0, i64 b1) {
    const Statics st = statics(sf, si);
    const Work wk = work_views(fw, iw);
    const Grads gr = grad_views(gb, iw);
    const i64 N = wk.ipar[I_N];
    const double d = wk.dmove[0];
    const i64 ke = st.knot_every;
    Owned<double> gU_buf(2 * N), gX_buf(N * 4);
    const VecD gU = gU_buf.vec();
    const MatD gX = gX_buf.mat(N, 4);
    bool all_ok = true;
    for (i64 b = b0; b < b1; ++b) {
        zero_sample_grads(gr, b);
        wk.ok[b] = 1;
        for (i64 t = 0; t < N; ++t) {
            gU[2 * t] = g_controls(b, t, 0);
            gU[2 * t + 1] = g_controls(b, t, 1);
            for (i64 j = 0; j < 4; ++j) gX(t, j) = g_states(b, t, j);
        }
        for (i64 k = 0; k < g_traj.n1; ++k)
            for (i64 j = 0; j < 2; ++j) gX((k + 1) * ke - 1, j) += g_traj(b, k, j);
        if (wk.status[b] != ST_FAILED && !backward_sample(st, wk, b, gU, gX, gr)) {
            all_ok = false;
            wk.ok[b] = 0;
            zero_sample_grads(gr, b);
        }
        if (d != 0.0) {
            // x0 and the reference were moved by o(yaw0), the states back by -o
            double gox = gr.x0(b, 0);
            double goy = gr.x0(b, 1);
            for (i64 k = 0; k < gr.ref.n1; ++k) {
                gox += gr.ref(b, k, 0);
                goy += gr.ref(b, k, 1);
            }
            for (i64 t = 0; t < N; ++t) {
                gox -= gX(t, 0);
                goy -= gX(t, 1);
            }
            const double yaw = wk.x0(b, 2);
            gr.x0(b, 2) += d * (goy * std::cos(yaw) - gox * std::sin(yaw));
        }
    }
    return all_ok;
}

// Per-sample weight gradients gQ (B, 4), gR (B, 2) as gradients of the layer's log-weights,
// written to gq (1, 4), grw (1, 2) (numba drivers._log_weight_grads).
inline void log_weight_grads(const MatD& gQ, const MatD& gR, const Work& wk, const MatD& gq, const MatD& grw) {
    gq.fill(0.0);
    grw.fill(0.0);
    for (i64 b = 0; b < gQ.rows(); ++b) {
        for (i64 j = 0; j < 4; ++j) gq(0, j) += gQ(b, j) * wk.Qw(b, j);
        for (i64 j = 0; j < 2; ++j) grw(0, j) += gR(b, j) * wk.Rw(b, j);
    }
}

}  // namespace cordriver_qp
