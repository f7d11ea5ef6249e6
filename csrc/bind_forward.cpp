// Python bindings of the compiled core's forward entry points (registered by core_module.cpp):
// work_buffers, forward_chunk, forward_batch, inputs_ok, outputs, row_groups. Every array is checked (dtype,
// C order, shape against the buffers' header) before the core reads it; nothing is converted.
#include <array>
#include <string>
#include <vector>

#include "bind_buffers.hpp"
#include "bindings.hpp"
#include "cordriver_qp/assembly.hpp"
#include "cordriver_qp/fallback.hpp"
#include "cordriver_qp/forward.hpp"
#include "cordriver_qp/work.hpp"

using namespace cordriver_qp;
using namespace cordriver_bind;

namespace {

double* ptr(const ArrD& a) { return in(a); }
i64* ptr(const ArrI& a) { return in(a); }
MatD mat(const ArrD& a) { return mat_in(a); }
Ten3D ten3(const ArrD& a) { return ten3_in(a); }

py::tuple work_buffers_py(i64 B, i64 T, i64 D, i64 Kc, i64 mode, double d, const ArrI& si) {
    check_statics(si, nullptr);
    need(B >= 0 && T == si.data()[2] && Kc == si.data()[3] && D >= 2, "work_buffers: sizes do not match si");
    const WorkShape ws = work_shape(B, T, D, Kc, si.data());
    ArrD fw(ws.float_len());
    ArrI iw(ws.int_len());
    init_work_buffers(ws, mode, d, si.data(), fw.mutable_data(), iw.mutable_data());
    return py::make_tuple(fw, iw);
}

// The arrays and scalars of an Inputs tuple (planning._layout.Inputs: x0, uprev, ref, corr, qw, rw,
// nom_x, nom_u, log_weights, d, mode). Its arrays are taken as they are (TypeError unless
// C-contiguous float64), but with `convert_states` the first four are made so where they are not
// (forward_batch's plain call hands over numpy views of the caller's tensors).
struct InputArrays {
    std::array<ArrD, 8> a;
    bool log_weights;
    double d;
    i64 mode;
    std::array<const ArrD*, 8> pointers() const {
        return {&a[0], &a[1], &a[2], &a[3], &a[4], &a[5], &a[6], &a[7]};
    }
};

InputArrays unpack_inputs(const py::tuple& t, bool convert_states) {
    if (t.size() != 11) throw py::value_error("inputs: (x0, uprev, ref, corr, qw, rw, nom_x, nom_u, log_weights, d, mode)");
    static const char* names[8] = {"x0", "uprev", "ref", "corr", "qw", "rw", "nom_x", "nom_u"};
    InputArrays in_arrays;
    for (size_t k = 0; k < 8; ++k)
        in_arrays.a[k] = convert_states && k < 4 ? ArrD::ensure(t[k]) : strict<ArrD>(t[k], names[k]);
    for (size_t k = 0; k < 4; ++k)
        if (!in_arrays.a[k]) throw py::type_error(std::string(names[k]) + ": not convertible to a float64 array");
    in_arrays.log_weights = t[8].cast<bool>();
    in_arrays.d = t[9].cast<double>();
    in_arrays.mode = t[10].cast<i64>();
    return in_arrays;
}

// The layer's inputs as the core reads them, after checking them against the buffers.
Inputs make_inputs(const std::array<const ArrD*, 8>& a, bool log_weights, double d, i64 mode, const WorkShape& ws) {
    const i64 B = ws.B, W = log_weights ? 1 : B;
    need_shape(*a[0], "x0", {B, 4});
    need_shape(*a[1], "uprev", {B, 2});
    need_shape(*a[2], "ref", {B, ws.T, ws.D});
    need_shape(*a[3], "corr", {B, ws.Kc, 5});
    need_shape(*a[4], "qw", {W, 4});
    need_shape(*a[5], "rw", {W, 2});
    need(mode == NOMINAL_CONSTANT || mode == NOMINAL_REFERENCE || mode == NOMINAL_GIVEN, "mode: unknown nominal");
    const bool given = mode == NOMINAL_GIVEN;
    need_shape(*a[6], "nom_x", {given ? B : -1, ws.N + 1, 4});
    need_shape(*a[7], "nom_u", {given ? B : -1, ws.N, 2});
    return Inputs{mat(*a[0]),  mat(*a[1]),  ten3(*a[2]), ten3(*a[3]), mat(*a[4]), mat(*a[5]),
                  ten3(*a[6]), ten3(*a[7]), log_weights, d,           mode};
}

py::tuple forward_chunk_py(const py::tuple& inputs, bool check, const ArrD& sf, const ArrI& si, ArrD& fw, ArrI& iw,
                           i64 b0, i64 b1) {
    const InputArrays ia = unpack_inputs(inputs, false);
    const WorkShape ws = check_solve(sf, si, fw, iw, b0, b1);
    const Inputs inp = make_inputs(ia.pointers(), ia.log_weights, ia.d, ia.mode, ws);
    const Statics st = statics(ptr(sf), ptr(si));
    const Work wk = work_views(fw.mutable_data(), iw.mutable_data());
    i64 code = 0, pending = 0;
    {
        py::gil_scoped_release release;
        code = forward_chunk(inp, check, st, wk, b0, b1, &pending);
    }
    return py::make_tuple(code, pending);
}

i64 inputs_ok_py(const ArrD& x0, const ArrD& uprev, const ArrD& ref, const ArrD& corr, const ArrD& Qw,
                 const ArrD& Rw, double dmax) {
    need_shape(x0, "x0", {-1, -1});
    need_shape(uprev, "uprev", {-1, -1});
    need_shape(ref, "ref", {-1, -1, -1});
    need_shape(corr, "corr", {-1, -1, -1});
    need_shape(Qw, "Qw", {-1, -1});
    need_shape(Rw, "Rw", {-1, -1});
    need(uprev.shape(1) >= 2 && corr.shape(2) >= 5, "uprev, corr: too few columns");
    return inputs_ok(mat(x0), mat(uprev), ten3(ref), ten3(corr), mat(Qw), mat(Rw), dmax);
}

// A view of n doubles (or ints) at p with the given shape, kept alive by base (no copy).
template <class T>
py::array_t<T> view(T* p, std::vector<py::ssize_t> shape, const py::handle& base) {
    return py::array_t<T>(std::move(shape), p, base);
}

// The batch's outputs as views of the buffers, in outputs_py's order after fw, iw themselves.
py::tuple buffers_and_outputs(const WorkShape& ws, const ArrD& fw, const ArrI& iw) {
    const Work w = work_views(const_cast<double*>(fw.data()), const_cast<i64*>(iw.data()));
    const py::ssize_t B = ws.B, N = ws.N, K = ws.K;
    return py::make_tuple(fw, iw, view(w.U.p, {B, N, 2}, fw), view(w.X.p, {B, N, 4}, fw),
                          view(w.traj.p, {B, K, 2}, fw), view(w.roll.p, {B, N, 4}, fw), view(w.status.p, {B}, iw),
                          view(w.iters.p, {B}, iw), view(w.obj.p, {B}, fw), view(w.viol.p, {B}, fw),
                          view(w.dev.p, {B}, fw));
}

py::tuple outputs_py(ArrD& fw, ArrI& iw) {
    const WorkShape ws = check_work(fw, iw);
    const py::tuple all = buffers_and_outputs(ws, fw, iw);
    py::tuple out(all.size() - 2);
    for (size_t i = 2; i < all.size(); ++i) out[i - 2] = all[i];
    return out;
}

// work_buffers, forward_chunk on the whole batch and forward_fallback where samples are left, in
// one call (the layer's single-threaded path: one crossing instead of four); None where the
// check fails, else (fw, iw) and the outputs' views as outputs_py gives them.
py::object forward_batch_py(const py::tuple& inputs, bool check, const ArrD& sf, const ArrI& si) {
    const InputArrays ia = unpack_inputs(inputs, true);
    const ArrD &x0 = ia.a[0], &ref = ia.a[2], &corr = ia.a[3];
    const i64 mode = ia.mode;
    const double d = ia.d;
    check_statics(si, &sf);
    need_shape(ref, "ref", {-1, -1, -1});
    need_shape(corr, "corr", {-1, -1, -1});
    const i64 B = x0.ndim() == 2 ? x0.shape(0) : -1;
    need(B >= 0 && ref.shape(1) == si.data()[2] && corr.shape(1) == si.data()[3] && ref.shape(2) >= 2,
         "forward_batch: sizes do not match si");
    const WorkShape ws = work_shape(B, ref.shape(1), ref.shape(2), corr.shape(1), si.data());
    ArrD fw(ws.float_len());
    ArrI iw(ws.int_len());
    init_work_buffers(ws, mode, d, si.data(), fw.mutable_data(), iw.mutable_data());
    const Inputs inp = make_inputs(ia.pointers(), ia.log_weights, d, mode, ws);
    const Statics st = statics(ptr(sf), ptr(si));
    const Work wk = work_views(fw.mutable_data(), iw.mutable_data());
    i64 code = 0, pending = 0;
    {
        py::gil_scoped_release release;
        code = forward_chunk(inp, check, st, wk, 0, B, &pending);
        if (code == 1 && pending > 0) forward_fallback(st, wk, 0, B);
    }
    if (code != 1) return py::none();
    return buffers_and_outputs(ws, fw, iw);
}

void row_groups_py(i64 N, i64 num_rate, const ArrI& corr_steps, ArrI& grp, ArrI& gt, ArrI& gc, ArrI& gk,
                   ArrI& gb) {
    const i64 Kc = corr_steps.size();
    need(N >= 1 && num_rate >= 0 && corr_steps.ndim() == 1, "row_groups: bad sizes");
    need_shape(grp, "grp", {4 * N + 2 * num_rate + 2 * N + 16 * Kc});
    for (auto* a : {&gt, &gc, &gk, &gb}) need_shape(*a, "gt, gc, gk, gb", {N + Kc});
    auto vec = [](ArrI& a) { return VecI{a.mutable_data(), a.size()}; };
    row_groups(N, num_rate, VecI{ptr(corr_steps), Kc}, vec(grp), vec(gt), vec(gc), vec(gk), vec(gb));
}

void soft_mask_py(i64 N, i64 num_rate, i64 num_corr_rows, ArrI& soft) {
    need(N >= 1 && num_rate >= 0 && num_corr_rows >= 0, "soft_mask_sample: bad sizes");
    need_shape(soft, "soft", {4 * N + 2 * num_rate + 2 * N + num_corr_rows});
    soft_mask_sample(N, num_rate, num_corr_rows, VecI{soft.mutable_data(), soft.size()});
}

// An output array of a tuple: float64, C order, writeable, of length n (no conversion: the
// core writes into the caller's array).
VecD out_vec(const py::handle& h, i64 n, const char* name) {
    if (!ArrD::check_(h)) throw py::type_error(std::string(name) + ": a C-contiguous float64 array is needed");
    auto a = py::reinterpret_borrow<ArrD>(h);
    need_shape(a, name, {n});
    return {a.mutable_data(), n};
}

py::tuple soft_das_py(const ArrD& P, const ArrD& q, const ArrD& G, const ArrD& h, const ArrI& soft,
                      const py::tuple& penalty, const ArrD& Lp, i64 max_steps, const py::tuple& out) {
    need_shape(P, "P", {-1, -1});
    const i64 n = P.shape(0);
    need_shape(P, "P", {n, n});
    need_shape(Lp, "Lp", {n, n});
    need_shape(q, "q", {n});
    need_shape(G, "G", {-1, n});
    const i64 m = G.shape(0);
    need_shape(h, "h", {m});
    need_shape(soft, "soft", {m});
    need(penalty.size() == 2 && out.size() == 5, "penalty: (rho, mus); out: (z, s, lam, sig, lsig)");
    const double rho = penalty[0].cast<double>(), mus = penalty[1].cast<double>();
    const Iterate it{out_vec(out[0], n, "z"), out_vec(out[1], m, "s"), out_vec(out[2], m, "lam"),
                     out_vec(out[3], m, "sig"), out_vec(out[4], m, "lsig")};
    i64 status = 0, steps = 0;
    {
        py::gil_scoped_release release;
        status = soft_dual_active_set(mat(P), VecD{ptr(q), n}, mat(G), VecD{ptr(h), m}, VecI{ptr(soft), m}, rho,
                                      mus, mat(Lp), max_steps, it, &steps);
    }
    return py::make_tuple(status, steps);
}

}  // namespace

void bind_forward(py::module_& m) {
    m.def("work_buffers", &work_buffers_py, py::arg("B"), py::arg("T"), py::arg("D"), py::arg("Kc"), py::arg("mode"),
          py::arg("d"), py::arg("si").noconvert(),
          "The buffers (fw, iw) of a solve of B samples (numba drivers.work_buffers): uninitialised but "
          "for the header, the call's ipar with its nominal mode and the state-origin move d.");
    m.def("forward_chunk", &forward_chunk_py, py::arg("inputs"), py::arg("check"), py::arg("sf").noconvert(),
          py::arg("si").noconvert(), py::arg("fw").noconvert(), py::arg("iw").noconvert(), py::arg("b0"),
          py::arg("b1"),
          "The layer's forward on samples [b0, b1) (numba drivers.forward_chunk), without the GIL; inputs: "
          "planning._layout.Inputs. Returns (code, pending), code as inputs_ok (1 without check), pending the "
          "samples left for the fallback.");
    m.def("forward_batch", &forward_batch_py, py::arg("inputs"), py::arg("check"), py::arg("sf").noconvert(),
          py::arg("si").noconvert(),
          "work_buffers, forward_chunk on the whole batch and forward_fallback where it left samples, in one "
          "call without the GIL (inputs: planning._layout.Inputs; its x0, uprev, ref, corr are made C-contiguous "
          "float64 where they are not): None where the check fails, else (fw, iw, controls, states, trajectory, "
          "rollout, status, iters, objective, max_violation, deviation) as outputs gives them.");
    m.def("inputs_ok", &inputs_ok_py, py::arg("x0").noconvert(), py::arg("uprev").noconvert(),
          py::arg("ref").noconvert(), py::arg("corr").noconvert(), py::arg("Qw").noconvert(),
          py::arg("Rw").noconvert(), py::arg("dmax"),
          "Fused input check (numba drivers.inputs_ok) of C-contiguous float64 arrays: 0 bad, 1 good, "
          "2 good but some |uprev[:, 1]| > dmax.");
    m.def("outputs", &outputs_py, py::arg("fw").noconvert(), py::arg("iw").noconvert(),
          "The batch's outputs as views of the buffers (numba drivers._outputs): controls (B, N, 2), states "
          "(B, N, 4), trajectory (B, K, 2), rollout (B, N, 4), status, iters, objective, max_violation, "
          "deviation.");
    m.def("row_groups", &row_groups_py, py::arg("N"), py::arg("num_rate"), py::arg("corr_steps").noconvert(),
          py::arg("grp").noconvert(), py::arg("gt").noconvert(), py::arg("gc").noconvert(),
          py::arg("gk").noconvert(), py::arg("gb").noconvert(),
          "The rows' group structure into grp, gt, gc, gk, gb (numba assembly.row_groups).");
    m.def("soft_mask_sample", &soft_mask_py, py::arg("N"), py::arg("num_rate"), py::arg("num_corr_rows"),
          py::arg("soft").noconvert(),
          "The speed and corridor rows' mask (0 / 1) into soft (numba assembly.soft_mask_sample).");
    m.def("soft_dual_active_set", &soft_das_py, py::arg("P").noconvert(), py::arg("q").noconvert(),
          py::arg("G").noconvert(), py::arg("h").noconvert(), py::arg("soft").noconvert(), py::arg("penalty"),
          py::arg("Lp").noconvert(), py::arg("max_steps"), py::arg("out"),
          "The slack re-solve by the dual active set (numba dual.soft_dual_active_set): soft the 0 / 1 row "
          "mask, penalty (rho, mus), out the (z, s, lam, sig, lsig) arrays written; (status, steps).");
}
