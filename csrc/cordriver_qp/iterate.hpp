// A primal-dual point of the corridor QP (numba ipm.Iterate), shared by the solvers that
// write one: the dual active set's slack re-solve and the interior point.
#pragma once

#include "array.hpp"

namespace cordriver_qp {

// Each (m,) but z (n,): the controls, the rows' slacks and multipliers, the soft rows' slacks
// sig and their multipliers lsig.
struct Iterate {
    VecD z, s, lam, sig, lsig;
};

}  // namespace cordriver_qp
