// The checks every entry point over a solve's buffers runs before it reads them: the packed
// statics (si, sf) are a consistent pack_statics pair whose indices stay in range, the buffers
// (fw, iw) a solve's, both of the same problem, and [b0, b1) a chunk of the batch. Shared by the
// forward, fallback and backward bindings (a ValueError naming what is wrong).
#pragma once

#include "bindings.hpp"
#include "cordriver_qp/forward.hpp"
#include "cordriver_qp/work.hpp"

namespace cordriver_bind {

using namespace cordriver_qp;

// si (and sf, when given) form a consistent pack_statics pair whose indices stay in range.
inline void check_statics(const ArrI& si, const ArrD* sf) {
    need(si.ndim() == 1 && si.size() >= STATIC_HEADER, "si: a 1-D array with the statics header");
    const i64* s = si.data();
    const i64 nf = s[0], ni = s[1], T = s[2], Kc = s[3], m = s[4], n = s[5], ng = s[6], ke = s[7], npar = s[8];
    need(nf == NUM_F && ni == NUM_I && T >= 0 && Kc >= 0 && m >= 0 && n >= 0 && ng >= 0 && ke >= 1 && npar == NUM_P,
         "si: bad header");
    need(si.size() == STATIC_HEADER + ni + T + Kc + 2 * m + 4 * ng, "si: length does not match its header");
    if (sf != nullptr)
        need(sf->ndim() == 1 && sf->size() == nf + T + 4 + 8 + n + npar, "sf: length does not match si");
    const i64 N = s[STATIC_HEADER + I_N];
    need(N >= 1 && n == 2 * N && N % ke == 0, "si: N, n and knot_every disagree");
    const i64* tr = s + STATIC_HEADER + ni;
    for (i64 k = 0; k < T + Kc; ++k) need(tr[k] >= 0 && tr[k] <= N, "si: a tracked or corridor step out of range");
    const i64* grp = tr + T + Kc + m;
    const i64 *gt = grp + m, *gc = gt + ng, *gk = gc + ng, *gb = gk + ng;
    i64 nbas = 1;
    for (i64 g = 0; g < ng; ++g) nbas += gk[g] < 0 ? 0 : gk[g];
    for (i64 i = 0; i < m; ++i) need(grp[i] >= -1 && grp[i] < ng, "si: a row group out of range");
    for (i64 g = 0; g < ng; ++g)
        need(gt[g] >= 0 && gt[g] <= N && gc[g] >= 0 && gk[g] >= 0 && gk[g] <= 3 && gc[g] + gk[g] <= 4 && gb[g] >= 0 &&
                 gb[g] + gk[g] <= nbas,
             "si: a group's basis rows out of range");
}

// fw, iw are a solve's buffers (header consistent, lengths right); returns the header.
inline WorkShape check_work(const ArrD& fw, const ArrI& iw) {
    need(fw.ndim() == 1 && iw.ndim() == 1 && iw.size() >= WORK_HEADER, "fw, iw: 1-D buffers with a header");
    const i64* h = iw.data();
    const WorkShape ws{h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7]};
    need(ws.B >= 0 && ws.N >= 1 && ws.m >= 0 && ws.T >= 0 && ws.D >= 0 && ws.Kc >= 0 && ws.K >= 0 && ws.ni >= NUM_I &&
             ws.D >= 2,
         "iw: bad header");
    need(fw.size() == ws.float_len() && iw.size() == ws.int_len(), "fw, iw: lengths do not match the header");
    need(h[WORK_HEADER + I_N] == ws.N, "iw: ipar's N is not the header's");
    return ws;
}

// The statics and the buffers describe the same problem.
inline void check_match(const ArrI& si, const WorkShape& ws) {
    const i64* s = si.data();
    const i64 N = s[STATIC_HEADER + I_N];
    need(N == ws.N && s[4] == ws.m && s[2] == ws.T && s[3] == ws.Kc && N / s[7] == ws.K && s[1] == ws.ni,
         "sf, si and fw, iw: different problems");
}

// All of the above, and 0 <= b0 <= b1 <= B; returns the buffers' shape.
inline WorkShape check_solve(const ArrD& sf, const ArrI& si, const ArrD& fw, const ArrI& iw, i64 b0, i64 b1) {
    check_statics(si, &sf);
    const WorkShape ws = check_work(fw, iw);
    check_match(si, ws);
    need(0 <= b0 && b0 <= b1 && b1 <= ws.B, "b0, b1: not a chunk of the batch");
    return ws;
}

}  // namespace cordriver_bind
