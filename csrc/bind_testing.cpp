// Python bindings of the core's internal kernels, for the tests that check them against their
// references (Clarabel, dense matrix products, the torch twins): thin wrappers named after the
// numba functions they port, on C-contiguous float64 / int64 arrays taken as they are (a wrong
// dtype or layout is a TypeError, a wrong shape or an index out of range a ValueError), the GIL
// released around the compute. Registered by core_module.cpp.
#include <initializer_list>
#include <string>
#include <utility>

#include "bindings.hpp"
#include "cordriver_qp/assembly.hpp"
#include "cordriver_qp/dual.hpp"
#include "cordriver_qp/ipm.hpp"
#include "cordriver_qp/kkt.hpp"
#include "cordriver_qp/linalg.hpp"
#include "cordriver_qp/shared.hpp"
#include "cordriver_qp/work.hpp"

using namespace cordriver_qp;
using namespace cordriver_bind;

namespace {

// Element k of a tuple as an array of A, not converted (TypeError otherwise).
template <class A>
A item(const py::tuple& t, size_t k, const char* name) {
    return strict<A>(t[k], name);
}

// The (square) size of P, checked (n, n) like its factor.
i64 square(const ArrD& P, const char* name) {
    need_shape(P, name, {-1, -1});
    need_shape(P, name, {P.shape(0), P.shape(0)});
    return P.shape(0);
}

// lo, hi (m,) are nonzero column ranges of a G with n columns: 0 <= lo <= hi <= n.
void check_ranges(const ArrI& lo, const ArrI& hi, i64 m, i64 n) {
    need_shape(lo, "lo", {m});
    need_shape(hi, "hi", {m});
    for (i64 i = 0; i < m; ++i) need(0 <= lo.data()[i] && lo.data()[i] <= hi.data()[i] && hi.data()[i] <= n,
                                     "lo, hi: a row range outside G's columns");
}

// The arrays of a numba RowOps tuple (G, lo, hi, Su, grp, coef, gt, gc, gk, gb), kept alive
// by the caller's tuple, and checked so that every index the row operations follow is in range.
struct OpsArrays {
    ArrD G, Su, coef;
    ArrI lo, hi, grp, gt, gc, gk, gb;
    explicit OpsArrays(const py::tuple& t) {
        need(t.size() == 10, "ops: the tuple (G, lo, hi, Su, grp, coef, gt, gc, gk, gb)");
        G = item<ArrD>(t, 0, "G"), lo = item<ArrI>(t, 1, "lo"), hi = item<ArrI>(t, 2, "hi");
        Su = item<ArrD>(t, 3, "Su"), grp = item<ArrI>(t, 4, "grp"), coef = item<ArrD>(t, 5, "coef");
        gt = item<ArrI>(t, 6, "gt"), gc = item<ArrI>(t, 7, "gc"), gk = item<ArrI>(t, 8, "gk");
        gb = item<ArrI>(t, 9, "gb");
        need_shape(G, "G", {-1, -1});
        const i64 m = G.shape(0), n = G.shape(1);
        check_ranges(lo, hi, m, n);
        need_shape(Su, "Su", {-1, 4, n});
        need_shape(grp, "grp", {m});
        need_shape(coef, "coef", {m, 3});
        need_shape(gt, "gt", {-1});
        const i64 ng = gt.shape(0);
        for (const ArrI* a : {&gc, &gk, &gb}) need_shape(*a, "gc, gk, gb", {ng});
        const i64 nbas = basis_size();
        for (i64 i = 0; i < m; ++i) need(grp.data()[i] >= -1 && grp.data()[i] < ng, "grp: a group out of range");
        for (i64 g = 0; g < ng; ++g) {
            const i64 t_ = gt.data()[g], c = gc.data()[g], k = gk.data()[g], b = gb.data()[g];
            need(t_ >= 0 && t_ < Su.shape(0) && c >= 0 && k >= 0 && k <= 3 && c + k <= 4 && b >= 0 && b + k <= nbas,
                 "gt, gc, gk, gb: a group's basis rows out of range");
        }
    }
    i64 basis_size() const {
        i64 nbas = 1;
        for (i64 g = 0; g < gk.shape(0); ++g) nbas += gk.data()[g] > 0 ? gk.data()[g] : 0;
        return nbas;
    }
    RowOps ops() const {
        return RowOps{mat_in(G),    vec_in(lo), vec_in(hi), ten3_in(Su), vec_in(grp), mat_in(coef),
                      vec_in(gt), vec_in(gc), vec_in(gk), vec_in(gb)};
    }
};

bool factor_p_py(const ArrD& P, ArrD& Lp) {
    const i64 n = square(P, "P");
    need_shape(Lp, "Lp", {n, n});
    const MatD L = mat_out(Lp);
    py::gil_scoped_release release;
    return factor_p(mat_in(P), L);
}

void row_ranges_py(const ArrD& G, ArrI& lo, ArrI& hi) {
    need_shape(G, "G", {-1, -1});
    need_shape(lo, "lo", {G.shape(0)});
    need_shape(hi, "hi", {G.shape(0)});
    const VecI l = vec_out(lo), h = vec_out(hi);
    py::gil_scoped_release release;
    row_ranges(mat_in(G), l, h);
}

py::tuple dual_active_set_py(const ArrD& P, const ArrD& q, const ArrD& G, const ArrD& h, const ArrD& zb,
                             const ArrD& Lp, i64 max_steps, ArrD& z, ArrD& s, ArrD& lam) {
    const i64 n = square(P, "P");
    need_shape(Lp, "Lp", {n, n});
    need_shape(q, "q", {n});
    need_shape(zb, "zb", {n});
    need_shape(z, "z", {n});
    need_shape(G, "G", {-1, n});
    const i64 m = G.shape(0);
    need_shape(h, "h", {m});
    need_shape(s, "s", {m});
    need_shape(lam, "lam", {m});
    const VecD zv = vec_out(z), sv = vec_out(s), lv = vec_out(lam);
    i64 status = 0, steps = 0;
    {
        py::gil_scoped_release release;
        Owned<i64> lo(m), hi(m), neg(m);
        neg.vec().fill(-1);
        row_ranges(mat_in(G), lo.vec(), hi.vec());
        const RowOps ops = dense_ops(mat_in(G), lo.vec(), hi.vec(), neg.vec());
        status = dual_active_set(mat_in(P), vec_in(q), ops, vec_in(h), vec_in(zb), mat_in(Lp), max_steps, zv, sv,
                                 lv, &steps);
    }
    return py::make_tuple(status, steps);
}

void ops_gemv_py(const py::tuple& t, const ArrD& z, ArrD& Bz, ArrD& out) {
    const OpsArrays a(t);
    need_shape(z, "z", {a.G.shape(1)});
    need_shape(Bz, "Bz", {a.basis_size()});
    need_shape(out, "out", {a.G.shape(0)});
    const VecD bz = vec_out(Bz), o = vec_out(out);
    py::gil_scoped_release release;
    ops_gemv(a.ops(), vec_in(z), bz, o);
}

void ops_gemv_t_py(const py::tuple& t, const ArrD& y, ArrD& tb, ArrD& out) {
    const OpsArrays a(t);
    need_shape(y, "y", {a.G.shape(0)});
    need_shape(tb, "tb", {a.basis_size()});
    need_shape(out, "out", {a.G.shape(1)});
    const VecD b = vec_out(tb), o = vec_out(out);
    py::gil_scoped_release release;
    ops_gemv_t(a.ops(), vec_in(y), b, o);
}

void ops_form_normal_py(const ArrD& P, const py::tuple& t, const ArrD& d, ArrD& W, ArrD& V, ArrD& M) {
    const OpsArrays a(t);
    const i64 n = a.G.shape(1);
    need_shape(P, "P", {n, n});
    need_shape(d, "d", {a.G.shape(0)});
    need_shape(W, "W", {a.basis_size(), 3});
    need_shape(V, "V", {3, n});
    need_shape(M, "M", {n, n});
    const MatD w = mat_out(W), v = mat_out(V), mo = mat_out(M);
    py::gil_scoped_release release;
    ops_form_normal(mat_in(P), a.ops(), vec_in(d), w, v, mo);
}

// sf, si (pack_statics) and fw, iw (work_buffers) describe one problem whose indices stay in
// range of the buffers, with the row count build_sample writes.
void check_solve(const ArrD& fw, const ArrI& iw, const ArrD& sf, const ArrI& si) {
    need_shape(si, "si", {-1});
    need_shape(sf, "sf", {-1});
    need_shape(iw, "iw", {-1});
    need_shape(fw, "fw", {-1});
    need(si.size() >= STATIC_HEADER && iw.size() >= WORK_HEADER, "si, iw: too short for their headers");
    const i64* s = si.data();
    const i64* w = iw.data();
    for (i64 k = 0; k < STATIC_HEADER; ++k) need(s[k] >= 0, "si: a negative length in its header");
    for (i64 k = 0; k < WORK_HEADER; ++k) need(w[k] >= 0, "iw: a negative size in its header");
    const i64 nf = s[0], ni = s[1], T = s[2], Kc = s[3], m = s[4], n = s[5], ng = s[6], ke = s[7], npar = s[8];
    need(nf == NUM_F && ni == NUM_I && ke >= 1, "si: bad header");
    need(si.size() == STATIC_HEADER + ni + T + Kc + 2 * m + 4 * ng && sf.size() == nf + T + 4 + 8 + n + npar,
         "sf, si: lengths do not match their header");
    const i64 B = w[0], N = w[1], D = w[4], K = w[6];
    need(N >= 1 && n == 2 * N && w[2] == m && w[3] == T && D >= 2 && w[5] == Kc && w[7] == ni,
         "fw, iw: not the buffers of these statics");
    need(iw.size() == int_size(B, m, ni) && fw.size() == float_size(B, N, m, T, D, Kc, K),
         "fw, iw: lengths do not match their header");
    const i64* ipar = w + WORK_HEADER;
    need(ipar[I_N] == N, "iw: ipar's N is not the header's");
    const i64 num_rate = ipar[I_RATE_FIRST] ? N : N - 1;
    need(m == 4 * N + 2 * num_rate + 2 * N + 16 * Kc, "si: the row count is not that of N and Kc");
    const i64* steps = s + STATIC_HEADER + ni;
    for (i64 k = 0; k < T + Kc; ++k)
        need(steps[k] >= 0 && steps[k] <= N, "si: a tracked or corridor step out of range");
}

double build_sample_py(ArrD& fw, ArrI& iw, const ArrD& sf, const ArrI& si, i64 b) {
    check_solve(fw, iw, sf, si);
    need(0 <= b && b < iw.data()[0], "b: not a sample of the batch");
    const Statics st = statics(in(sf), in(si));
    const Work wk = work_views(fw.mutable_data(), iw.mutable_data());
    py::gil_scoped_release release;
    return build_sample(st, wk, b, wk.xbar[b]);
}

void condense_sample_py(const ArrD& xbar, const ArrD& ubar, i64 N, double dt, double L, ArrD& Sx, ArrD& Su,
                        ArrD& w) {
    need(N >= 1, "N: at least one step");
    need_shape(xbar, "xbar", {N + 1, 4});
    need_shape(ubar, "ubar", {N, 2});
    need_shape(Sx, "Sx", {N + 1, 4, 4});
    need_shape(Su, "Su", {N + 1, 4, 2 * N});
    need_shape(w, "w", {N + 1, 4});
    const Ten3D sx = ten3_out(Sx), su = ten3_out(Su);
    const MatD wv = mat_out(w);
    py::gil_scoped_release release;
    condense_sample(mat_in(xbar), mat_in(ubar), N, dt, L, sx, su, wv);
}

void rollout_sample_py(const ArrD& x0, const ArrD& U, i64 N, double dt, double L, ArrD& X) {
    need(N >= 0, "N: a number of steps");
    need_shape(x0, "x0", {4});
    need_shape(U, "U", {2 * N});
    need_shape(X, "X", {N + 1, 4});
    const MatD xv = mat_out(X);
    py::gil_scoped_release release;
    rollout_sample(vec_in(x0), vec_in(U), N, dt, L, xv);
}

void reference_nominal_py(const ArrD& x0, const ArrD& ref, const ArrI& track_steps, i64 N, double dt, double L,
                          double amax, double dmax, ArrD& xbar, ArrD& ubar) {
    need(N >= 1, "N: at least one step");
    need_shape(x0, "x0", {4});
    need_shape(track_steps, "track_steps", {-1});
    need(track_steps.size() >= 1, "track_steps: at least one tracked step");
    need_shape(ref, "ref", {track_steps.size(), -1});
    need(ref.shape(1) >= 2, "ref: at least the two position columns");
    need_shape(xbar, "xbar", {N + 1, 4});
    need_shape(ubar, "ubar", {N, 2});
    const MatD xv = mat_out(xbar), uv = mat_out(ubar);
    py::gil_scoped_release release;
    reference_nominal_sample(vec_in(x0), mat_in(ref), vec_in(track_steps), N, dt, L, amax, dmax, xv, uv);
}

// kkt_backward's arrays, checked: the problem's P, G, lo, hi, soft, the point v, the loss
// gradient g and the outputs.
struct KktArgs {
    MatD P, G;
    VecI lo, hi, soft;
    Iterate v;
    VecD g;
    KktAdjoint out;
};

KktArgs kkt_args(const ArrD& P, const ArrD& G, const ArrI& lo, const ArrI& hi, const ArrI& soft, const py::tuple& v,
                 const ArrD& g, ArrD& dz, ArrD& nu, ArrD& lam_eff) {
    const i64 n = square(P, "P");
    need_shape(G, "G", {-1, n});
    const i64 m = G.shape(0);
    check_ranges(lo, hi, m, n);
    need_shape(soft, "soft", {m});
    need(v.size() == 5, "v: the tuple (z, s, lam, sig, lsig)");
    const ArrD z = item<ArrD>(v, 0, "z"), s = item<ArrD>(v, 1, "s"), lam = item<ArrD>(v, 2, "lam");
    const ArrD sig = item<ArrD>(v, 3, "sig"), lsig = item<ArrD>(v, 4, "lsig");
    need_shape(z, "z", {n});
    for (const ArrD* a : {&s, &lam, &sig, &lsig}) need_shape(*a, "s, lam, sig, lsig", {m});
    need_shape(g, "g", {n});
    need_shape(dz, "dz", {n});
    need_shape(nu, "nu", {m});
    need_shape(lam_eff, "lam_eff", {m});
    const Iterate it{vec_in(z), vec_in(s), vec_in(lam), vec_in(sig), vec_in(lsig)};
    return KktArgs{mat_in(P),  mat_in(G), vec_in(lo), vec_in(hi),
                   vec_in(soft), it,       vec_in(g),  KktAdjoint{vec_out(dz), vec_out(nu), vec_out(lam_eff)}};
}

bool kkt_backward_py(const ArrD& P, const ArrD& G, const ArrI& lo, const ArrI& hi, const ArrI& soft, bool use_soft,
                     double mus, const py::tuple& v, const ArrD& g, ArrD& dz, ArrD& nu, ArrD& lam_eff) {
    const KktArgs a = kkt_args(P, G, lo, hi, soft, v, g, dz, nu, lam_eff);
    py::gil_scoped_release release;
    return kkt_backward(a.P, Factor{MatD{}, false}, a.G, a.lo, a.hi, a.soft, use_soft, mus, a.v, a.g, a.out);
}

// kkt_backward with the factor fac = (L, ok) of P (factor_p), as the layer's backward calls it;
// out = (dz, nu, lam_eff).
bool kkt_backward_factored_py(const py::tuple& fac, const ArrD& P, const ArrD& G, const ArrI& lo, const ArrI& hi,
                              const ArrI& soft, bool use_soft, double mus, const py::tuple& v, const ArrD& g,
                              const py::tuple& out) {
    need(fac.size() == 2 && out.size() == 3, "fac: (L, ok); out: (dz, nu, lam_eff)");
    ArrD dz = item<ArrD>(out, 0, "dz"), nu = item<ArrD>(out, 1, "nu"), lam_eff = item<ArrD>(out, 2, "lam_eff");
    const KktArgs a = kkt_args(P, G, lo, hi, soft, v, g, dz, nu, lam_eff);
    const ArrD L = item<ArrD>(fac, 0, "L");
    need_shape(L, "L", {a.P.rows(), a.P.rows()});
    const Factor f{mat_in(L), fac[1].cast<bool>()};
    py::gil_scoped_release release;
    return kkt_backward(a.P, f, a.G, a.lo, a.hi, a.soft, use_soft, mus, a.v, a.g, a.out);
}

// polish(qp, cfg, v, fac, rounds, early) with the tuples of numba's call on dense rows:
// qp = (P, q, G, h, soft, zb), cfg = (use_soft, rho, mus, tol, max_iter, ipm_par),
// v = (z, s, lam, sig, lsig), fac = (L, ok); soft a 0 / 1 mask. Returns (accepted, certified).
py::tuple polish_py(const py::tuple& qp, const py::tuple& cfg, const py::tuple& v, const py::tuple& fac, i64 rounds,
                    bool early) {
    need(qp.size() == 6 && cfg.size() == 6 && v.size() == 5 && fac.size() == 2,
         "qp: 6 arrays, cfg: 6 settings, v: 5 arrays, fac: (L, ok)");
    const ArrD P = item<ArrD>(qp, 0, "P"), q = item<ArrD>(qp, 1, "q"), G = item<ArrD>(qp, 2, "G");
    const ArrD h = item<ArrD>(qp, 3, "h"), zb = item<ArrD>(qp, 5, "zb");
    const ArrI soft = item<ArrI>(qp, 4, "soft");
    const ArrD par = item<ArrD>(cfg, 5, "ipm_par"), L = item<ArrD>(fac, 0, "L");
    ArrD z = item<ArrD>(v, 0, "z"), s = item<ArrD>(v, 1, "s"), lam = item<ArrD>(v, 2, "lam");
    ArrD sig = item<ArrD>(v, 3, "sig"), lsig = item<ArrD>(v, 4, "lsig");
    const i64 n = square(P, "P");
    need_shape(G, "G", {-1, n});
    const i64 m = G.shape(0);
    for (const ArrD* a : std::initializer_list<const ArrD*>{&q, &zb, &z}) need_shape(*a, "q, zb, z", {n});
    for (const ArrD* a : std::initializer_list<const ArrD*>{&h, &s, &lam, &sig, &lsig})
        need_shape(*a, "h, s, lam, sig, lsig", {m});
    need_shape(soft, "soft", {m});
    need_shape(par, "ipm_par", {NUM_P});
    need_shape(L, "L", {n, n});
    need(rounds >= 0, "rounds: a number of rounds");
    const Settings set{cfg[0].cast<bool>(), cfg[1].cast<double>(), cfg[2].cast<double>(), cfg[3].cast<double>(),
                       cfg[4].cast<i64>(), vec_in(par)};
    const Factor f{mat_in(L), fac[1].cast<bool>()};
    const Iterate it{vec_out(z), vec_out(s), vec_out(lam), vec_out(sig), vec_out(lsig)};
    std::pair<bool, bool> res;
    {
        py::gil_scoped_release release;
        Owned<i64> lo(m), hi(m), neg(m);
        neg.vec().fill(-1);
        row_ranges(mat_in(G), lo.vec(), hi.vec());
        const Problem pr{mat_in(P), vec_in(q), dense_ops(mat_in(G), lo.vec(), hi.vec(), neg.vec()), vec_in(h),
                         vec_in(soft), vec_in(zb)};
        res = polish(pr, set, it, f, rounds, early);
    }
    return py::make_tuple(res.first, res.second);
}

}  // namespace

void bind_testing(py::module_& m) {
    m.def("factor_p", &factor_p_py, py::arg("P").noconvert(), py::arg("Lp").noconvert(),
          "The lower Cholesky factor of P into Lp (numba factor_p); False if P is not positive definite.");
    m.def("row_ranges", &row_ranges_py, py::arg("G").noconvert(), py::arg("lo").noconvert(),
          py::arg("hi").noconvert(), "Each row's nonzero column range [lo, hi) of G (numba linalg._row_ranges).");
    m.def("dual_active_set", &dual_active_set_py, py::arg("P").noconvert(), py::arg("q").noconvert(),
          py::arg("G").noconvert(), py::arg("h").noconvert(), py::arg("zb").noconvert(), py::arg("Lp").noconvert(),
          py::arg("max_steps"), py::arg("z").noconvert(), py::arg("s").noconvert(), py::arg("lam").noconvert(),
          "min 1/2 z'Pz + q'z s.t. Gz <= h by the dual active set on dense rows (numba dual.dual_active_set "
          "with _dense_ops(G)); Lp the factor of P, zb the box of the infeasibility certificate; "
          "(status, steps), status a DAS_* code; z, s, lam written.");
    m.def("ops_gemv", &ops_gemv_py, py::arg("ops"), py::arg("z").noconvert(), py::arg("Bz").noconvert(),
          py::arg("out").noconvert(),
          "out = G z through the grouped rows (numba linalg._ops_gemv); ops the tuple (G, lo, hi, Su, grp, coef, "
          "gt, gc, gk, gb), Bz scratch of the basis size 1 + sum(gk).");
    m.def("ops_gemv_t", &ops_gemv_t_py, py::arg("ops"), py::arg("y").noconvert(), py::arg("tb").noconvert(),
          py::arg("out").noconvert(), "out = G' y through the grouped rows (numba linalg._ops_gemv_t).");
    m.def("ops_form_normal", &ops_form_normal_py, py::arg("P").noconvert(), py::arg("ops"),
          py::arg("d").noconvert(), py::arg("W").noconvert(), py::arg("V").noconvert(), py::arg("M").noconvert(),
          "The lower triangle of P + G' diag(d) G into M through the grouped rows (numba "
          "linalg._ops_form_normal); W (basis size, 3), V (3, n) scratch.");
    m.def("build_sample", &build_sample_py, py::arg("fw").noconvert(), py::arg("iw").noconvert(),
          py::arg("sf").noconvert(), py::arg("si").noconvert(), py::arg("b"),
          "Sample b's QP data (Xc, P, q, G, h, coef) about its model and nominal xbar[b] in a solve's buffers "
          "(numba assembly.build_sample); returns the objective constant.");
    m.def("condense_sample", &condense_sample_py, py::arg("xbar").noconvert(), py::arg("ubar").noconvert(),
          py::arg("N"), py::arg("dt"), py::arg("L"), py::arg("Sx").noconvert(), py::arg("Su").noconvert(),
          py::arg("w").noconvert(),
          "The model linearized about (xbar, ubar) and condensed, X_t = Sx[t] x0 + Su[t] U + w[t] (numba "
          "assembly.condense_sample).");
    m.def("rollout_sample", &rollout_sample_py, py::arg("x0").noconvert(), py::arg("U").noconvert(), py::arg("N"),
          py::arg("dt"), py::arg("L"), py::arg("X").noconvert(),
          "The exact bicycle rollout of controls U (2N,) from x0 into X (N + 1, 4) (numba assembly.rollout_sample).");
    m.def("reference_nominal_sample", &reference_nominal_py, py::arg("x0").noconvert(), py::arg("ref").noconvert(),
          py::arg("track_steps").noconvert(), py::arg("N"), py::arg("dt"), py::arg("L"), py::arg("amax"),
          py::arg("dmax"), py::arg("xbar").noconvert(), py::arg("ubar").noconvert(),
          "The nominal along the reference into xbar (N + 1, 4), ubar (N, 2) (numba "
          "assembly.reference_nominal_sample).");
    m.def("kkt_backward", &kkt_backward_py, py::arg("P").noconvert(), py::arg("G").noconvert(),
          py::arg("lo").noconvert(), py::arg("hi").noconvert(), py::arg("soft").noconvert(), py::arg("use_soft"),
          py::arg("mus"), py::arg("v"), py::arg("g").noconvert(), py::arg("dz").noconvert(),
          py::arg("nu").noconvert(), py::arg("lam_eff").noconvert(),
          "The implicit-KKT adjoint at the solution v = (z, s, lam, sig, lsig) (numba kkt.kkt_backward): dz, "
          "nu, lam_eff written for the loss gradient g; soft a 0 / 1 mask; False if the system failed.");
    m.def("kkt_backward_factored", &kkt_backward_factored_py, py::arg("fac"), py::arg("P").noconvert(),
          py::arg("G").noconvert(), py::arg("lo").noconvert(), py::arg("hi").noconvert(), py::arg("soft").noconvert(),
          py::arg("use_soft"), py::arg("mus"), py::arg("v"), py::arg("g").noconvert(), py::arg("out"),
          "kkt_backward with the factor fac = (L, ok) of P (factor_p), as the layer's backward calls it: L stands "
          "for the factor of P_eff when ok and no soft row is violated; out = (dz, nu, lam_eff) written.");
    m.def("polish", &polish_py, py::arg("qp"), py::arg("cfg"), py::arg("v"), py::arg("fac"),
          py::arg("rounds") = POLISH_ROUNDS, py::arg("early") = false,
          "The active-set polish of the iterate v on dense rows (numba ipm.polish): qp = (P, q, G, h, soft, zb), "
          "cfg = (use_soft, rho, mus, tol, max_iter, ipm_par), v = (z, s, lam, sig, lsig), fac = (L, ok) "
          "(factor_p); (accepted, certified), v overwritten when accepted.");
}
