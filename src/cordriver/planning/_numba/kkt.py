"""Implicit-KKT backward of the compiled QP backend (active set, minimum-norm adjoint)."""

from __future__ import annotations

import numpy as np
from numba import njit

from cordriver.planning._numba.ipm import RANGE_REFINE, _classify, _range_solve, _range_work
from cordriver.planning._numba.linalg import _chol, _form_normal, _gemv_rows


@njit(cache=True)
def kkt_backward(P, G, lo, hi, soft, use_soft, mus, v, g, dz, nu, lam_eff):
    """Implicit-KKT adjoint at a solution (OptNet), active-set form with minimum-norm adjoint.

    Rows are classified at the final iterate: *violated* (soft row with ``sig > lsig``; locally
    the penalty ``rho*e + mus/2*e^2`` of the excess ``e = G_i z - h_i``), *active* (``s <= lam``) or
    inactive. With ``A`` the active rows and ``P_eff = P + mus * sum_violated g_i g_i'`` this
    solves ``[P_eff G_A'; G_A 0] [dz; nu_A] = [-g; 0]`` by the range-space method
    (:func:`_range_solve`): ``dz`` is unique; when the active rows are linearly dependent
    (LICQ fails) ``nu_A`` is not, and the minimum-norm ``nu_A`` is returned. Violated rows get
    ``nu_i = mus * g_i'dz``.

    The gradients of the loss are then ``dP = (dz z' + z dz')/2``, ``dq = dz``,
    ``dG_i = lam_eff_i dz + nu_i z`` and ``dh_i = -nu_i``.

    ``G, lo, hi``: the dense rows and their nonzero ranges; ``v``: the solution's
    :class:`~cordriver.planning._numba.ipm.Iterate`; ``g (n,)``: the loss gradient w.r.t. ``z``;
    ``dz (n,)``, ``nu, lam_eff (m,)`` are written. False when the system could not be factored.
    (The flat arrays rather than a :class:`~cordriver.planning._numba.ipm.Problem`: a shorter
    first compile of the backward.)
    """
    _z, s, lam, sig, lsig = v
    n = P.shape[0]
    m = G.shape[0]
    typ = np.zeros(m, np.int64)
    _classify(soft, use_soft, s, lam, sig, lsig, typ)
    d = np.zeros(m)
    k = 0
    for i in range(m):
        if typ[i] == 2:
            d[i] = mus
        elif typ[i] == 1:
            k += 1
    Pf = np.empty((n, n))
    _form_normal(P, G, lo, hi, d, Pf)
    if not _chol(Pf, n):
        return False
    Aidx = np.empty(k, np.int64)
    j = 0
    for i in range(m):
        if typ[i] == 1:
            Aidx[j] = i
            j += 1
    r = np.empty(n)
    for a in range(n):
        r[a] = -g[a]
    c = np.zeros(k)
    nuA = np.empty(k)
    if not _range_solve(Pf, G, lo, hi, Aidx, r, c, dz, nuA, _range_work(n, k), RANGE_REFINE):
        return False
    Gdz = np.empty(m)
    _gemv_rows(G, lo, hi, dz, Gdz)
    for i in range(m):
        nu[i] = 0.0
        lam_eff[i] = 0.0
    for jj in range(k):
        nu[Aidx[jj]] = nuA[jj]
        lam_eff[Aidx[jj]] = lam[Aidx[jj]]
    for i in range(m):
        if typ[i] == 2:
            nu[i] = mus * Gdz[i]
            lam_eff[i] = lam[i]
    return True
