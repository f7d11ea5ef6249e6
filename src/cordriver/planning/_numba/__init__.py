"""Compiled CPU backend of :class:`~cordriver.planning.qp.CorridorQP` (numba, float64).

One sample at a time: nominal trajectory, affine model, condensation, QP data (``assembly``), a
primal-dual interior-point method with an active-set polish (``ipm``) on the inequality rows
as dense rows or grouped on the shared basis rows of each step (``linalg``), an active-set
implicit-KKT backward with minimum-norm adjoint (``kkt``), the hand-written adjoint of the QP
data with respect to the layer inputs and the batch drivers (``drivers``). Everything works
in float64 on contiguous arrays; ``qp.py`` does the casting. The math mirrors the torch path
in ``_qp_torch.py``; tests check that the two agree.
"""

from __future__ import annotations

from cordriver.planning._numba.assembly import (  # noqa: F401
    F_AMAX,
    F_DMAX,
    F_DT,
    F_EPS,
    F_L,
    F_MUS,
    F_RATE,
    F_RHO,
    F_RW0,
    F_RW1,
    F_TOL,
    F_TW0,
    F_TW1,
    F_VMAX,
    F_VMIN,
    I_MAX_ITER,
    I_N,
    I_NOMINAL,
    I_RATE_FIRST,
    I_REFINE,
    I_SQP,
    I_YAW_MODE,
    MIN_NOMINAL_SPEED,
    MIN_SEGMENT_SPEED,
    NOMINAL_CONSTANT,
    NOMINAL_GIVEN,
    NOMINAL_REFERENCE,
    NUM_F,
    NUM_I,
    _half_plane,
    _step,
    _wrap,
    build_sample,
    condense_sample,
    reference_nominal_sample,
    rollout_sample,
    row_groups,
    soft_mask_sample,
)
from cordriver.planning._numba.drivers import (  # noqa: F401
    ST_FAILED,
    ST_SLACK,
    ST_SOLVED,
    _backward_one,
    _finite2,
    _finite3,
    backward_batch_parallel,
    backward_batch_serial,
    backward_sample,
    forward_batch_parallel,
    forward_batch_serial,
    forward_sample,
    inputs_ok,
    layer_backward,
    layer_forward,
    solve_generic_batch,
)
from cordriver.planning._numba.ipm import (  # noqa: F401
    CENTRING,
    EARLY_POLISH_ROUNDS,
    EARLY_POLISH_TOL,
    IPM_CONVERGED,
    IPM_INFEASIBLE,
    IPM_LOOSE,
    IPM_MAX_ITER,
    IPM_NUMERICAL,
    IPM_POLISHED,
    LOOSE_TOL,
    N_NEWTON_REFINE,
    POLISH_ROUNDS,
    RANGE_REFINE,
    RANGE_REG,
    SHORT_STEP,
    STALL_ITERS,
    TIGHT_LOOSE_TOL,
    _classify,
    _eq_solve,
    _ipm_core,
    _max_step,
    _newton,
    _range_solve,
    _soft_objective,
    factor_p,
    ipm_solve,
    polish,
)
from cordriver.planning._numba.kkt import (  # noqa: F401
    kkt_backward,
)
from cordriver.planning._numba.linalg import (  # noqa: F401
    FM,
    RowOps,
    _bwd_sub,
    _chol,
    _chol_solve,
    _dense_ops,
    _form_normal,
    _fwd_sub,
    _gemv_rows,
    _gemv_t_rows,
    _ops_form_normal,
    _ops_gemv,
    _ops_gemv_t,
    _row_ranges,
)
