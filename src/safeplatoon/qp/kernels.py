r"""Numba kernels of the batched QP solver: Goldfarb-Idnani forward, KKT adjoint backward.

Every kernel works on float64 C-contiguous arrays.  Batched arguments carry a leading batch
axis; ``Q`` and ``G`` may carry a batch axis of length 1, meaning "shared by all instances"
(the kernels index them with ``b if Q.shape[0] > 1 else 0``; nothing is broadcast in memory).

Problem of one instance (``nz`` variables, ``nc`` constraints)::

    minimise  1/2 w'Q w + p'w   subject to   g_j'w <= h_j,  j = 1..nc

``Q`` is used through its symmetric part ``(Q + Q')/2``, factorised as ``L L'`` (Cholesky; a
diagonal ``Q`` is detected and takes the square-root shortcut).

Forward: the dual active-set method of Goldfarb & Idnani (1983)
-----------------------------------------------------------------
Write each constraint as ``n_j'w >= b_j`` with normal ``n_j = -g_j`` and ``b_j = -h_j``, slack
``s_j(w) = h_j - g_j'w`` and multiplier ``u_j >= 0``; stationarity reads ``Qw + p = N u`` where
the columns of ``N`` are the normals of the working (active) set ``A``, ``|A| = q``.

The method keeps the pair ``(w, u)`` dual feasible (stationary, ``u >= 0``) and primal feasible
for the constraints in ``A``, starting from the unconstrained minimum ``w = -Q^{-1} p``,
``A = {}``.  It stores ``J = L^{-T} P`` (``P`` orthogonal) and an upper-triangular ``R`` with

    J' N = [R; 0],   so   J J' = Q^{-1},   N'Q^{-1}N = R'R,   J = [J1 J2]  (q | nz-q columns).

Step 1: pick the most violated constraint ``c`` (largest ``(g_c'w - h_c)/|g_c|`` above the
tolerance ``tol * (|h_c| + |g_c|_1 xscale)``, ``xscale`` the largest ``|w|_inf`` of the
iterates so far, the scale of the rounding error in ``g_c'w``).  None: ``w`` is optimal.

Step 2: with ``d = J' n_c`` the primal direction is ``z = J2 d2`` (the Q-metric projection of
``n_c`` on the null space of the active normals, ``N'z = 0``, ``n_c'z = |d2|^2``) and the dual
direction is ``r = R^{-1} d1``; moving by ``t >= 0``

    w(t) = w + t z,   u_A(t) = u_A - t r,   u_c(t) = u_c + t

keeps ``Q w(t) + p = N u_A(t) + u_c(t) n_c`` (because ``Q z = n_c - N r``).  The full step
``t2 = -s_c(w)/|d2|^2`` makes ``c`` tight; the partial step ``t1 = min_{r_i>0} u_i / r_i`` is
where an active multiplier reaches zero.  If ``t2 <= t1`` take it and add ``c`` to ``A``
(Givens rotations zero ``d[q+1:]``, ``d[:q+1]`` becomes the new column of ``R``); otherwise
step ``t1`` and drop the blocking constraint (delete its column of ``R``, restore the triangle
with Givens rotations applied to the rows of ``R`` and the columns of ``J``), then repeat step 2
for the same ``c``.  When ``n_c`` depends linearly on the active normals (``|d2| <= dep_tol |d|``)
only the dual step exists; when additionally no ``r_i > 0`` there is no ``t`` at all, which
proves the constraints ``A + {c}`` inconsistent: the instance is *infeasible*.

Each step increases the dual objective (strictly, unless it is a degenerate zero step) and
no working set repeats, so the method ends after finitely many iterations (adds and drops),
with an exact (to rounding) solution: the final ``w`` makes its active constraints tight by
construction.  ``max_iter`` only guards against cycling caused by rounding on pathological
data.  Cost per iteration: ``O(nc nz + nz^2)``.

Exact to rounding *relative to the iterates*: on badly scaled data (an unconstrained minimum
``|Q^{-1}p|`` many orders above ``|h|/|G|`` and the solution) that rounding swamps ``h``.  So
every solution is checked at the end: its KKT residuals relative to the size of their own
terms (:func:`_kkt_residuals`) must be below ``kkt_tol``, or the status is INACCURATE.

Backward: implicit differentiation of the KKT conditions
---------------------------------------------------------
See :func:`qp_backward`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

OPTIMAL = 0
INFEASIBLE = 1
MAX_ITER = 2
NOT_CONVEX = 3
ROUNDING_MARGIN = 1e-9
"""Relative violation below which a row is taken as satisfied at the point where the method
would otherwise declare infeasibility (a degenerate vertex, where rounding makes a tight
dependent row look violated)."""
BAD_INPUT = 4  # internal: non-finite data, turned into a ValueError by the caller
INACCURATE = 5
"""The method ended, but the scaled KKT residual of its point exceeds ``kkt_tol``."""

_JIT = {"cache": True, "error_model": "numpy"}


@njit(**_JIT)
def _cholesky(Q: np.ndarray, L: np.ndarray) -> tuple[bool, bool]:
    """``L L' = (Q + Q')/2`` into the lower triangle of ``L``; returns ``(is_pd, is_diagonal)``.

    A diagonal symmetric part is detected exactly and factorised by square roots.  A pivot
    below ``1e-14`` times the largest diagonal entry (or not finite) means "not positive
    definite".
    """
    n = Q.shape[0]
    diag = True
    dmax = 0.0
    for i in range(n):
        if Q[i, i] > dmax:
            dmax = Q[i, i]
        for j in range(i):
            if Q[i, j] + Q[j, i] != 0.0:
                diag = False
    for i in range(n):
        for j in range(n):
            L[i, j] = 0.0
    floor = 1e-14 * dmax
    if not dmax > 0.0 or not np.isfinite(dmax):
        return False, diag
    if diag:
        for i in range(n):
            qi = Q[i, i]
            if not qi > floor:
                return False, diag
            L[i, i] = np.sqrt(qi)
        return True, diag
    for j in range(n):
        s = Q[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > floor:
            return False, diag
        ljj = np.sqrt(s)
        L[j, j] = ljj
        for i in range(j + 1, n):
            s = 0.5 * (Q[i, j] + Q[j, i])
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / ljj
    return True, diag


@njit(**_JIT)
def _lower_solve(L: np.ndarray, rhs: np.ndarray, out: np.ndarray) -> None:
    """``out = L^{-1} rhs`` (forward substitution, ``L`` lower triangular)."""
    n = L.shape[0]
    for i in range(n):
        s = rhs[i]
        for k in range(i):
            s -= L[i, k] * out[k]
        out[i] = s / L[i, i]


@njit(**_JIT)
def _upper_t_solve(L: np.ndarray, rhs: np.ndarray, out: np.ndarray) -> None:
    """``out = L^{-T} rhs`` (back substitution with ``L'``)."""
    n = L.shape[0]
    for i in range(n - 1, -1, -1):
        s = rhs[i]
        for k in range(i + 1, n):
            s -= L[k, i] * out[k]
        out[i] = s / L[i, i]


@njit(**_JIT)
def _upper_solve(
    U: np.ndarray,
    rhs: np.ndarray,
    n: int,
    out: np.ndarray,
    diag: np.ndarray | None,
    cutoff: float | None,
) -> float:
    """``out[:n] = U^{-1} rhs[:n]`` for the leading ``n x n`` upper triangle of ``U``; returns
    ``max_i |out_i|``.

    Back substitution, reading only the strict upper triangle of ``U`` and the diagonal
    ``diag[:n]`` (``None``: ``U``'s own diagonal).  With a ``cutoff``, a pivot of modulus not
    above it gives ``out_i = 0`` (the least-squares convention for a rank-deficient column).
    The forward pass solves ``R r = d1`` with it, the backward pass ``R_W b = (Q_W' v~)[:m]``.
    """
    omax = 0.0
    for i in range(n - 1, -1, -1):
        s = rhs[i]
        for m in range(i + 1, n):
            s -= U[i, m] * out[m]
        di = U[i, i] if diag is None else diag[i]
        if cutoff is None:
            out[i] = s / di
        else:
            out[i] = s / di if abs(di) > cutoff else 0.0
        if abs(out[i]) > omax:
            omax = abs(out[i])
    return omax


@njit(**_JIT)
def _row_dot(Gb: np.ndarray, j: int, x: np.ndarray) -> float:
    """``g_j'x``, summed in index order."""
    s = 0.0
    for k in range(x.shape[0]):
        s += Gb[j, k] * x[k]
    return s


@njit(**_JIT)
def _all_finite(Qb: np.ndarray, pb: np.ndarray, Gb: np.ndarray, hb: np.ndarray) -> bool:
    """``Q``, ``p``, ``G`` finite and ``h`` neither NaN nor ``-inf`` (``+inf`` switches a row off).

    No early exit: the branch-free loops vectorise, and finite data (the common case) reads
    everything anyway."""
    nz = pb.shape[0]
    finite = True
    for k in range(nz):
        if not np.isfinite(pb[k]):
            finite = False
        for m in range(nz):
            if not np.isfinite(Qb[k, m]):
                finite = False
    for j in range(hb.shape[0]):
        if np.isnan(hb[j]) or hb[j] == -np.inf:
            finite = False
        for k in range(nz):
            if not np.isfinite(Gb[j, k]):
                finite = False
    return finite


@njit(**_JIT)
def _start(
    L: np.ndarray, diag: bool, pb: np.ndarray, J: np.ndarray, R: np.ndarray, d: np.ndarray,
    xb: np.ndarray,
) -> None:
    """Empty working set: ``J = L^{-T}``, ``R = 0`` and the unconstrained minimum
    ``x = -J J' p`` (``d`` is left holding ``J'p``)."""
    nz = pb.shape[0]
    for k in range(nz):
        for i in range(nz):
            J[k, i] = 0.0
            R[k, i] = 0.0
    if diag:
        for i in range(nz):
            J[i, i] = 1.0 / L[i, i]
    else:
        for i in range(nz):
            # column i of L^{-1} (forward substitution with e_i), stored as row i of J
            for k in range(i, nz):
                s = 1.0 if k == i else 0.0
                for m in range(i, k):
                    s -= L[k, m] * J[i, m]
                J[i, k] = s / L[k, k]
    for i in range(nz):
        s = 0.0
        for k in range(nz):
            s += J[k, i] * pb[k]
        d[i] = s
    for k in range(nz):
        s = 0.0
        for i in range(nz):
            s += J[k, i] * d[i]
        xb[k] = -s


@njit(**_JIT)
def _init_rows(Gb: np.ndarray, gnorm: np.ndarray, g1: np.ndarray, active: np.ndarray) -> None:
    """``gnorm_j = |g_j|_2`` (violations are compared in this metric), ``g1_j = |g_j|_1`` (the
    rounding scale of ``g_j'x``) and ``active_j = False`` (empty working set)."""
    for j in range(Gb.shape[0]):
        s = 0.0
        s1 = 0.0
        for k in range(Gb.shape[1]):
            s += Gb[j, k] * Gb[j, k]
            s1 += abs(Gb[j, k])
        gnorm[j] = np.sqrt(s)
        g1[j] = s1
        active[j] = False


NONE_VIOLATED = -1
""":func:`_most_violated`: every inactive row holds (to ``tol``): the iterate is optimal."""
ZERO_ROW_VIOLATED = -2
""":func:`_most_violated`: a violated row ``0'w <= h_j`` (``h_j < 0``): no ``w`` satisfies it."""


@njit(**_JIT)
def _most_violated(
    Gb: np.ndarray, hb: np.ndarray, xb: np.ndarray, active: np.ndarray, gnorm: np.ndarray,
    g1: np.ndarray, tol: float, xscale: float,
) -> int:
    """Step 1: the inactive row with the largest ``(g_j'x - h_j) / |g_j|`` among those violated
    beyond ``tol * (|h_j| + |g_j|_1 xscale)``, or :data:`NONE_VIOLATED` /
    :data:`ZERO_ROW_VIOLATED` (the first violated zero row met, in row order)."""
    best = NONE_VIOLATED
    bestv = 0.0
    for j in range(hb.shape[0]):
        if active[j]:
            continue
        viol = _row_dot(Gb, j, xb) - hb[j]
        if viol > tol * (abs(hb[j]) + g1[j] * xscale):
            if gnorm[j] == 0.0:
                return ZERO_ROW_VIOLATED
            sc = viol / gnorm[j]
            if sc > bestv:
                bestv = sc
                best = j
    return best


@njit(**_JIT)
def _directions(
    J: np.ndarray, R: np.ndarray, Gb: np.ndarray, c: int, q: int, d: np.ndarray, r: np.ndarray
) -> tuple[float, float, float]:
    """Step 2's directions for row ``c``: ``d = J' n_c`` (``n_c = -g_c``) and the dual direction
    ``r = R^{-1} d[:q]``.  Returns ``(|d|^2, |d[q:]|^2, max_i |r_i|)``."""
    nz = d.shape[0]
    dn2 = 0.0
    d2n2 = 0.0
    for i in range(nz):
        s = 0.0
        for k in range(nz):
            s -= J[k, i] * Gb[c, k]
        d[i] = s
        dn2 += s * s
        if i >= q:
            d2n2 += s * s
    rmax = _upper_solve(R, d, q, r, None, None)
    return dn2, d2n2, rmax


@njit(**_JIT)
def _primal_direction(J: np.ndarray, d: np.ndarray, q: int, z: np.ndarray) -> None:
    """``z = J2 d2`` (columns ``q:`` of ``J``): the Q-metric projection of ``n_c`` on the null
    space of the active normals."""
    nz = d.shape[0]
    for k in range(nz):
        s = 0.0
        for i in range(q, nz):
            s += J[k, i] * d[i]
        z[k] = s


@njit(**_JIT)
def _ratio_test(u: np.ndarray, r: np.ndarray, q: int, rmax: float) -> tuple[float, int]:
    """Partial step ``t1 = min_{r_i > 0} u_i / r_i`` (``r_i`` above ``1e-14 max|r|``) and the
    blocking working-set position (``-1``, ``t1 = inf`` when none)."""
    t1 = np.inf
    kdrop = -1
    for i in range(q):
        if r[i] > 1e-14 * rmax:
            ratio = u[i] / r[i]
            if ratio < t1:
                t1 = ratio
                kdrop = i
    return t1, kdrop


@njit(**_JIT)
def _add_constraint(J: np.ndarray, R: np.ndarray, d: np.ndarray, q: int) -> None:
    """Append the candidate (``d = J' n_c``) as working-set position ``q``: Givens rotations on
    the columns of ``J2`` rotate ``d[q:]`` onto ``d[q]`` (``J1`` and ``R`` are untouched), then
    ``d[:q+1]`` is ``R``'s new column."""
    nz = d.shape[0]
    for i in range(nz - 1, q, -1):
        bi = d[i]
        if bi == 0.0:
            continue
        ai = d[i - 1]
        rho = np.hypot(ai, bi)
        cs = ai / rho
        sn = bi / rho
        d[i - 1] = rho
        d[i] = 0.0
        for row in range(nz):
            ja = J[row, i - 1]
            jb = J[row, i]
            J[row, i - 1] = cs * ja + sn * jb
            J[row, i] = -sn * ja + cs * jb
    for row in range(q + 1):
        R[row, q] = d[row]


@njit(**_JIT)
def _drop_constraint(
    J: np.ndarray, R: np.ndarray, act: np.ndarray, u: np.ndarray, active: np.ndarray,
    kdrop: int, q: int,
) -> None:
    """Remove working-set position ``kdrop`` of ``q``: delete its column of ``R`` (and its entry
    of ``act`` / ``u``), shift the others left and restore the triangle with Givens rotations on
    the rows of ``R`` and the columns of ``J`` (``J' N = [R; 0]`` is preserved)."""
    nz = J.shape[0]
    active[act[kdrop]] = False
    for i in range(kdrop, q - 1):
        act[i] = act[i + 1]
        u[i] = u[i + 1]
        for row in range(q):
            R[row, i] = R[row, i + 1]
    for row in range(q):
        R[row, q - 1] = 0.0
    for i in range(kdrop, q - 1):
        ai = R[i, i]
        bi = R[i + 1, i]
        if bi == 0.0:
            continue
        rho = np.hypot(ai, bi)
        cs = ai / rho
        sn = bi / rho
        for col in range(i, q - 1):
            ri = R[i, col]
            rj = R[i + 1, col]
            R[i, col] = cs * ri + sn * rj
            R[i + 1, col] = -sn * ri + cs * rj
        R[i + 1, i] = 0.0
        for row in range(nz):
            ji = J[row, i]
            jj = J[row, i + 1]
            J[row, i] = cs * ji + sn * jj
            J[row, i + 1] = -sn * ji + cs * jj


@njit(**_JIT)
def _kkt_residuals(
    Qb: np.ndarray, pb: np.ndarray, Gb: np.ndarray, hb: np.ndarray, xb: np.ndarray,
    lb: np.ndarray, g1: np.ndarray, xscale: float, diag: bool, rows: np.ndarray,
) -> tuple[float, float, float, float]:
    """Absolute KKT residuals ``(max(0, max_j g_j'x - h_j), |Qx + p + G'lam|_inf,
    max_j lam_j |h_j - g_j'x|)`` and the largest of them relative to the data's own scale.

    The relative ("scaled") residual is ``max(primal / c, complementarity / (|lam|_inf c),
    stationarity / s)`` with

    * ``c = max_j |h_j| + max_j sum_k |g_jk x_k|`` over the rows with finite ``h_j`` -- the
      size of the terms of ``g_j'x - h_j`` -- or, when every finite ``h_j`` is zero (the
      feasible set is a cone, ``x`` a projection of the unconstrained minimum),
      ``max_j |g_j|_1 xscale`` (``xscale``: the largest ``|x|_inf`` of the iterates);
    * ``s = max_k (|p_k| + sum_m |Q_km x_m| + sum_j |g_jk| lam_j)``, the size of the terms of
      ``Qx + p + G'lam``.

    A ratio ``0 / 0`` counts as 0; NaN anywhere makes the ratio NaN.

    The stationarity sum skips the terms that are zero by structure -- off-diagonal ``Q`` when
    ``diag``, rows with ``lam_j = 0`` (collected in the scratch ``rows``) -- which changes at
    most the sign of a zero partial sum, never ``|Qx + p + G'lam|_inf``.
    """
    nz = xb.shape[0]
    nc = hb.shape[0]
    pres = 0.0
    comp = 0.0
    hmax = 0.0
    gxmax = 0.0
    g1max = 0.0
    lmax = 0.0
    n_rows = 0
    for j in range(nc):
        gx = 0.0
        gxa = 0.0
        for k in range(nz):
            t = Gb[j, k] * xb[k]
            gx += t
            gxa += abs(t)
        v = gx - hb[j]
        if v > pres:
            pres = v
        if lb[j] != 0.0:
            comp = max(comp, abs(lb[j] * v))
            lmax = max(lmax, lb[j])
            rows[n_rows] = j
            n_rows += 1
        if hb[j] != np.inf:  # a switched-off row sets no scale
            hmax = max(hmax, abs(hb[j]))
            gxmax = max(gxmax, gxa)
            g1max = max(g1max, g1[j])
    dres = 0.0
    sscale = 0.0
    for k in range(nz):
        s = pb[k]
        sa = abs(pb[k])
        for m in range(k, k + 1) if diag else range(nz):
            t = 0.5 * (Qb[k, m] + Qb[m, k]) * xb[m]
            s += t
            sa += abs(t)
        for i in range(n_rows):
            j = rows[i]
            t = Gb[j, k] * lb[j]
            s += t
            sa += abs(t)
        dres = max(dres, abs(s))
        sscale = max(sscale, sa)
    cscale = hmax + gxmax if hmax > 0.0 else g1max * xscale
    # ratios with 0 / 0 = 0 (a zero residual needs no scale); a / 0 = inf, NaN stays NaN
    rel = 0.0
    if pres != 0.0:
        rel = pres / cscale
    if comp != 0.0:
        rel = max(rel, comp / (lmax * cscale))
    if dres != 0.0:
        rel = max(rel, dres / sscale)
    if not (pres == pres and comp == comp and dres == dres):
        rel = np.nan
    return pres, dres, comp, rel


@njit(nogil=True, **_JIT)
def qp_forward(
    lo: int,
    hi: int,
    Q: np.ndarray,
    p: np.ndarray,
    G: np.ndarray,
    h: np.ndarray,
    settings: tuple[float, float, int, float],
    out: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray],
) -> None:
    """Solve instances ``lo..hi-1`` of the batch ``B = p.shape[0]``, releasing the GIL.

    Inputs ``Q (1 or B, nz, nz)``, ``p (B, nz)``, ``G (1 or B, nc, nz)``, ``h (B, nc)`` and
    ``settings = (tol, dep_tol, max_iter, kkt_tol)``.  Writes, for those instances, into
    ``out = (x, lam, status, iters, resid)``: ``x (B, nz)``, ``lam (B, nc)``, ``status (B,)``,
    ``iters (B,)`` (adds plus drops) and ``resid (4, B)``: the absolute KKT residuals
    ``max(0, max_j g_j'x - h_j)``, ``|Qx + p + G'lam|_inf`` and ``max_j lam_j |h_j - g_j'x|``,
    and the largest of them relative to the data's scale (:func:`_kkt_residuals`).  A solution
    whose relative residual is not below ``kkt_tol`` gets status ``INACCURATE`` instead of
    ``OPTIMAL`` (badly scaled data, where rounding at the scale of the iterates swamps the
    scale of ``h`` and of the solution).  Callers run disjoint ranges in parallel threads.

    On exit ``x`` is the last iterate: the optimum when the status is OPTIMAL, otherwise the
    minimiser of the objective over the constraints of the final working set (finite); ``lam``
    holds the working-set multipliers (zero elsewhere).  Instances with non-finite data get
    status ``BAD_INPUT``, non-positive-definite ``Q`` status ``NOT_CONVEX``; both get zeros.
    """
    x, lam, status, iters, resid = out
    tol, dep_tol, max_iter, kkt_tol = settings
    nz = p.shape[1]
    nc = h.shape[1]
    shared_q = Q.shape[0] == 1
    shared_g = G.shape[0] == 1
    L = np.empty((nz, nz))
    J = np.empty((nz, nz))
    R = np.empty((nz, nz))
    d = np.empty(nz)
    z = np.empty(nz)
    r = np.empty(nz)
    u = np.empty(nz)
    gnorm = np.empty(max(nc, 1))
    g1 = np.empty(max(nc, 1))
    act = np.empty(nz, dtype=np.int64)
    active = np.empty(max(nc, 1), dtype=np.bool_)
    rows = np.empty(max(nc, 1), dtype=np.int64)
    for b in range(lo, hi):
        Qb = Q[0] if shared_q else Q[b]
        Gb = G[0] if shared_g else G[b]
        pb = p[b]
        hb = h[b]
        xb = x[b]
        lb = lam[b]
        for j in range(nc):
            lb[j] = 0.0
        for k in range(nz):
            xb[k] = 0.0
        resid[0, b] = 0.0
        resid[1, b] = 0.0
        resid[2, b] = 0.0
        resid[3, b] = 0.0
        iters[b] = 0
        if not _all_finite(Qb, pb, Gb, hb):  # non-finite data is reported, never propagated
            status[b] = BAD_INPUT
            continue
        pd, diag = _cholesky(Qb, L)
        if not pd:
            status[b] = NOT_CONVEX
            continue
        _start(L, diag, pb, J, R, d, xb)
        # xscale: largest |x|_inf met so far, the scale of the rounding error in g_j'x
        xscale = 0.0
        for k in range(nz):
            xscale = max(xscale, abs(xb[k]))
        _init_rows(Gb, gnorm, g1, active)
        q = 0
        it = 0
        st = OPTIMAL
        c_extra = -1
        uc_extra = 0.0
        finished = False
        while not finished:
            # step 1: the most violated constraint
            c = _most_violated(Gb, hb, xb, active, gnorm, g1, tol, xscale)
            if c == ZERO_ROW_VIOLATED:
                st = INFEASIBLE
                break
            if c == NONE_VIOLATED:
                break
            uc = 0.0
            # step 2: move towards feasibility of c, dropping blocking constraints
            while True:
                if it >= max_iter:
                    st = MAX_ITER
                    finished = True
                    break
                it += 1
                dn2, d2n2, rmax = _directions(J, R, Gb, c, q, d, r)
                t2 = np.inf
                if d2n2 > dep_tol * dep_tol * dn2:
                    _primal_direction(J, d, q, z)
                    t2 = max(_row_dot(Gb, c, xb) - hb[c], 0.0) / d2n2
                t1, kdrop = _ratio_test(u, r, q, rmax)
                if kdrop < 0 and t2 == np.inf:
                    # n_c depends on the active normals with no blocking multiplier: the
                    # constraints A + {c} are inconsistent -- unless c's violation is at the
                    # rounding level (a degenerate vertex where c is tight too): then the
                    # point is optimal, with c's accumulated multiplier kept
                    viol = _row_dot(Gb, c, xb) - hb[c]
                    if viol <= ROUNDING_MARGIN * (abs(hb[c]) + g1[c] * xscale):
                        c_extra = c
                        uc_extra = uc
                    else:
                        st = INFEASIBLE
                    finished = True
                    break
                # full step t2 (add c) unless a multiplier blocks first, then partial step t1
                # (drop the blocker); when n_c depends on the active normals (t2 = inf) only
                # the dual step exists
                t = t2 if t2 <= t1 else t1
                if t2 != np.inf:
                    for k in range(nz):
                        xb[k] += t * z[k]
                        xscale = max(xscale, abs(xb[k]))
                for i in range(q):
                    u[i] -= t * r[i]
                uc += t
                if t2 <= t1:
                    _add_constraint(J, R, d, q)
                    u[q] = uc
                    act[q] = c
                    active[c] = True
                    q += 1
                    break
                _drop_constraint(J, R, act, u, active, kdrop, q)
                q -= 1
        for i in range(q):
            lb[act[i]] = u[i] if u[i] > 0.0 else 0.0
        if c_extra >= 0:
            lb[c_extra] += uc_extra
        status[b] = st
        iters[b] = it
        pres, dres, comp, rel = _kkt_residuals(Qb, pb, Gb, hb, xb, lb, g1, xscale, diag, rows)
        resid[0, b] = pres
        resid[1, b] = dres
        resid[2, b] = comp
        resid[3, b] = rel
        if st == OPTIMAL and not rel <= kkt_tol:
            status[b] = INACCURATE


@njit(**_JIT)
def _active_rows(
    Qb: np.ndarray, pb: np.ndarray, xb: np.ndarray, lb: np.ndarray, Gb: np.ndarray,
    active_tol: float, acts: np.ndarray,
) -> int:
    """Rows with ``lam_j |g_j|_inf > active_tol * max(|Qx|_inf, |p|_inf)`` (at most ``nz``)
    into ``acts``; returns their number."""
    nz = acts.shape[0]
    scale = 0.0
    for k in range(nz):
        s = 0.0
        for m in range(nz):
            s += 0.5 * (Qb[k, m] + Qb[m, k]) * xb[m]
        scale = max(scale, abs(s), abs(pb[k]))
    m_act = 0
    for j in range(lb.shape[0]):
        lj = lb[j]
        if lj > 0.0 and m_act < nz:
            gmax = 0.0
            for k in range(nz):
                gmax = max(gmax, abs(Gb[j, k]))
            if lj * gmax > active_tol * scale:
                acts[m_act] = j
                m_act += 1
    return m_act


@njit(**_JIT)
def _householder_qr(
    W: np.ndarray, m_act: int, vt: np.ndarray, tau: np.ndarray, rdiag: np.ndarray
) -> float:
    """Householder QR of ``W[:, :m_act]`` in place, applied to ``vt`` on the fly: on exit
    ``vt = Q_W' vt``, the reflectors ``I - tau_c v_c v_c'`` sit on and below the diagonal of
    ``W``, ``R_W``'s strict upper triangle above it and its diagonal in ``rdiag``.  Returns
    ``max_c |rdiag_c|``."""
    nz = W.shape[0]
    for cidx in range(m_act):
        xn2 = 0.0
        for k in range(cidx, nz):
            xn2 += W[k, cidx] * W[k, cidx]
        xn = np.sqrt(xn2)
        if xn == 0.0:
            tau[cidx] = 0.0
            rdiag[cidx] = 0.0
            continue
        a0 = W[cidx, cidx]
        sgn = -xn if a0 >= 0.0 else xn
        v0 = a0 - sgn
        W[cidx, cidx] = v0
        vn2 = xn2 - a0 * a0 + v0 * v0
        tk = 2.0 / vn2
        tau[cidx] = tk
        rdiag[cidx] = sgn
        for c2 in range(cidx + 1, m_act):
            s = 0.0
            for k in range(cidx, nz):
                s += W[k, cidx] * W[k, c2]
            s *= tk
            for k in range(cidx, nz):
                W[k, c2] -= s * W[k, cidx]
        s = 0.0
        for k in range(cidx, nz):
            s += W[k, cidx] * vt[k]
        s *= tk
        for k in range(cidx, nz):
            vt[k] -= s * W[k, cidx]
    rmax = 0.0
    for cidx in range(m_act):
        rmax = max(rmax, abs(rdiag[cidx]))
    return rmax


@njit(**_JIT)
def _ls_residual(W: np.ndarray, tau: np.ndarray, m_act: int, vt: np.ndarray) -> None:
    """``vt <- Q_W [0; vt[m_act:]]``: from ``Q_W' v~`` to the least-squares residual
    ``v~ - W b``."""
    nz = W.shape[0]
    for cidx in range(m_act):
        vt[cidx] = 0.0
    for cidx in range(m_act - 1, -1, -1):
        tk = tau[cidx]
        if tk == 0.0:
            continue
        s = 0.0
        for k in range(cidx, nz):
            s += W[k, cidx] * vt[k]
        s *= tk
        for k in range(cidx, nz):
            vt[k] -= s * W[k, cidx]


@njit(nogil=True, **_JIT)
def qp_backward(
    lo: int,
    hi: int,
    cid: int,
    Q: np.ndarray,
    p: np.ndarray,
    G: np.ndarray,
    solution: tuple[np.ndarray, np.ndarray, np.ndarray],
    v: np.ndarray,
    options: tuple[float, bool, bool],
    grads: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
) -> None:
    r"""Vector-Jacobian products of ``w*(Q, p, G, h)`` for upstream gradients ``v (B, nz)``.

    Mathematics.  At the solution with active set ``A`` (``lam_j > 0`` and
    ``lam_j |g_j|_inf > active_tol * max(|Qw|_inf, |p|_inf)``) the KKT conditions

        Q w + p + G_A' lam_A = 0,      G_A w = h_A

    hold and, under strict complementarity and linear independence of ``G_A`` (which the
    Goldfarb-Idnani working set guarantees), define ``(w, lam_A)`` as a smooth function of the
    data.  Differentiating,

        K [dw; dlam_A] = -[dQ w + dp + dG_A' lam_A;  dG_A w - dh_A],   K = [Q  G_A'; G_A  0].

    For a loss ``l`` with ``v = dl/dw`` let ``[a; b] = K^{-1} [v; 0]`` (``K`` is symmetric).
    Then ``dl = v'dw = -a'(dQ w + dp + dG_A' lam_A) - b'(dG_A w - dh_A)``, i.e.

        dl/dp   = -a
        dl/dh_j =  b_j                         (j in A; 0 for inactive constraints)
        dl/dg_j = -(lam_j a + b_j w)           (j in A; 0 for inactive constraints)
        dl/dQ   = -(a w' + w a') / 2           (Q enters through its symmetric part)

    ``[a; b]`` is computed without forming ``K``: with ``Q = L L'``, ``W = L^{-1} G_A'`` and
    ``v~ = L^{-1} v``, ``b`` is the least-squares solution of ``W b ~ v~`` (Householder QR, no
    normal equations) and ``a = L^{-T}(v~ - W b)``; indeed ``Q a + G_A' b = v`` and
    ``G_A a = W'(v~ - W b) = 0``.  Instances whose status is not OPTIMAL get zero gradients.

    Arguments: ``solution = (x, lam, status)`` as the forward pass wrote them,
    ``options = (active_tol, need_g, need_q)`` and ``grads = (gp, gh, gG, gQ)``, written for
    instances ``lo..hi-1``; the GIL is released (callers run disjoint ranges in parallel
    threads).  ``gG`` / ``gQ`` have a leading axis of ``B`` (per instance) or, for a shared
    ``G`` / ``Q``, one row per range: this range's partial sum goes to row ``cid`` (the caller
    sums the rows).  They must come zero-filled and are not touched unless ``need_g`` /
    ``need_q``.
    """
    x, lam, status = solution
    active_tol, need_g, need_q = options
    gp, gh, gG, gQ = grads
    nz = x.shape[1]
    shared_q = Q.shape[0] == 1
    shared_g = G.shape[0] == 1
    L = np.empty((nz, nz))
    W = np.empty((nz, nz))
    tau = np.empty(nz)
    rdiag = np.empty(nz)
    vt = np.empty(nz)
    a = np.empty(nz)
    bb = np.empty(nz)
    col = np.empty(nz)
    acts = np.empty(nz, dtype=np.int64)
    for b in range(lo, hi):
        ig = cid if shared_g else b
        iq = cid if shared_q else b
        for j in range(gh.shape[1]):
            gh[b, j] = 0.0
        if status[b] != OPTIMAL:
            for k in range(nz):
                gp[b, k] = 0.0
            continue
        Qb = Q[0] if shared_q else Q[b]
        Gb = G[0] if shared_g else G[b]
        xb = x[b]
        _cholesky(Qb, L)
        m_act = _active_rows(Qb, p[b], xb, lam[b], Gb, active_tol, acts)
        # W = L^{-1} G_A'
        for cidx in range(m_act):
            _lower_solve(L, Gb[acts[cidx]], col)
            for k in range(nz):
                W[k, cidx] = col[k]
        _lower_solve(L, v[b], vt)
        rmax = _householder_qr(W, m_act, vt, tau, rdiag)
        _upper_solve(W, vt, m_act, bb, rdiag, 1e-14 * rmax)
        _ls_residual(W, tau, m_act, vt)
        _upper_t_solve(L, vt, a)
        for k in range(nz):
            gp[b, k] = -a[k]
        for cidx in range(m_act):
            gh[b, acts[cidx]] = bb[cidx]
        if need_g:
            for cidx in range(m_act):
                j = acts[cidx]
                lj = lam[b, j]
                bj = bb[cidx]
                for k in range(nz):
                    gG[ig, j, k] -= lj * a[k] + bj * xb[k]
        if need_q:
            for k in range(nz):
                for m in range(nz):
                    gQ[iq, k, m] -= 0.5 * (a[k] * xb[m] + xb[k] * a[m])
