r"""FROZEN copy of ``src/safeplatoon/qp/kernels.py`` as of main 5c66b96, before the kernels were
split into named helpers.  Do not edit: ``tests/test_qp.py`` checks the current kernels against
it bit for bit, and ``benchmarks/qp_layer.py --compare-old`` times the two back to back.
The mathematics is documented in :mod:`safeplatoon.qp.kernels`.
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


@njit(nogil=True, **_JIT)
def qp_forward(
    lo: int,
    hi: int,
    Q: np.ndarray,
    p: np.ndarray,
    G: np.ndarray,
    h: np.ndarray,
    tol: float,
    dep_tol: float,
    max_iter: int,
    x: np.ndarray,
    lam: np.ndarray,
    status: np.ndarray,
    iters: np.ndarray,
    resid: np.ndarray,
) -> None:
    """Solve instances ``lo..hi-1`` of the batch ``B = p.shape[0]``, releasing the GIL.

    Inputs ``Q (1 or B, nz, nz)``, ``p (B, nz)``, ``G (1 or B, nc, nz)``, ``h (B, nc)``.
    Writes, for those instances, ``x (B, nz)``, ``lam (B, nc)``, ``status (B,)``,
    ``iters (B,)`` (adds plus drops) and ``resid (3, B)``: the absolute KKT residuals
    ``max(0, max_j g_j'x - h_j)``, ``|Qx + p + G'lam|_inf`` and ``max_j lam_j |h_j - g_j'x|``.
    Callers run disjoint ranges in parallel threads.

    On exit ``x`` is the last iterate: the optimum when the status is OPTIMAL, otherwise the
    minimiser of the objective over the constraints of the final working set (finite); ``lam``
    holds the working-set multipliers (zero elsewhere).  Instances with non-finite data get
    status ``BAD_INPUT``, non-positive-definite ``Q`` status ``NOT_CONVEX``; both get zeros.
    """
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
        iters[b] = 0
        # ---- input check (non-finite data is reported, never propagated) ----------------
        finite = True
        for k in range(nz):
            if not np.isfinite(pb[k]):
                finite = False
            for m in range(nz):
                if not np.isfinite(Qb[k, m]):
                    finite = False
        for j in range(nc):
            if np.isnan(hb[j]) or hb[j] == -np.inf:
                finite = False
            for k in range(nz):
                if not np.isfinite(Gb[j, k]):
                    finite = False
        if not finite:
            status[b] = BAD_INPUT
            continue
        pd, diag = _cholesky(Qb, L)
        if not pd:
            status[b] = NOT_CONVEX
            continue
        # ---- J = L^{-T}, R = 0, x = -J J' p ----------------------------------------------
        for i in range(nz):
            for k in range(nz):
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
        # xscale: largest |x|_inf met so far, the scale of the rounding error in g_j'x
        xscale = 0.0
        for k in range(nz):
            xscale = max(xscale, abs(xb[k]))
        for j in range(nc):
            s = 0.0
            s1 = 0.0
            for k in range(nz):
                s += Gb[j, k] * Gb[j, k]
                s1 += abs(Gb[j, k])
            gnorm[j] = np.sqrt(s)
            g1[j] = s1
            active[j] = False
        q = 0
        it = 0
        st = OPTIMAL
        finished = False
        c_extra = -1
        uc_extra = 0.0
        while not finished:
            # ---- step 1: most violated constraint (scaled by |g_j|) -----------------------
            best = -1
            bestv = 0.0
            for j in range(nc):
                if active[j]:
                    continue
                gx = 0.0
                for k in range(nz):
                    gx += Gb[j, k] * xb[k]
                viol = gx - hb[j]
                if viol > tol * (abs(hb[j]) + g1[j] * xscale):
                    if gnorm[j] == 0.0:
                        # 0'w <= h_j with h_j < 0: no w satisfies it
                        st = INFEASIBLE
                        finished = True
                        break
                    sc = viol / gnorm[j]
                    if sc > bestv:
                        bestv = sc
                        best = j
            if finished or best < 0:
                break
            c = best
            uc = 0.0
            # ---- step 2: move towards feasibility of c, dropping blocking constraints -----
            while True:
                if it >= max_iter:
                    st = MAX_ITER
                    finished = True
                    break
                it += 1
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
                rmax = 0.0
                for i in range(q - 1, -1, -1):
                    s = d[i]
                    for m in range(i + 1, q):
                        s -= R[i, m] * r[m]
                    r[i] = s / R[i, i]
                    if abs(r[i]) > rmax:
                        rmax = abs(r[i])
                t2 = np.inf
                if d2n2 > dep_tol * dep_tol * dn2:
                    for k in range(nz):
                        s = 0.0
                        for i in range(q, nz):
                            s += J[k, i] * d[i]
                        z[k] = s
                    gx = 0.0
                    for k in range(nz):
                        gx += Gb[c, k] * xb[k]
                    t2 = max(gx - hb[c], 0.0) / d2n2
                t1 = np.inf
                kdrop = -1
                for i in range(q):
                    if r[i] > 1e-14 * rmax:
                        ratio = u[i] / r[i]
                        if ratio < t1:
                            t1 = ratio
                            kdrop = i
                if kdrop < 0 and t2 == np.inf:
                    # n_c depends on the active normals with no blocking multiplier: the
                    # constraints A + {c} are inconsistent -- unless c's violation is at the
                    # rounding level (a degenerate vertex where c is tight too): then the
                    # point is optimal, with c's accumulated multiplier kept
                    gx = 0.0
                    for k in range(nz):
                        gx += Gb[c, k] * xb[k]
                    if gx - hb[c] <= ROUNDING_MARGIN * (abs(hb[c]) + g1[c] * xscale):
                        c_extra = c
                        uc_extra = uc
                    else:
                        st = INFEASIBLE
                    finished = True
                    break
                if t2 == np.inf:
                    # n_c depends on the active normals: pure dual step, then drop the blocker
                    for i in range(q):
                        u[i] -= t1 * r[i]
                    uc += t1
                else:
                    t = t2 if t2 <= t1 else t1
                    for k in range(nz):
                        xb[k] += t * z[k]
                        xscale = max(xscale, abs(xb[k]))
                    for i in range(q):
                        u[i] -= t * r[i]
                    uc += t
                    if t2 <= t1:
                        # full step: add c.  Rotate d[q:] onto d[q] (Givens on the columns
                        # of J2; J1 and R are untouched), then d[:q+1] is R's new column.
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
                        u[q] = uc
                        act[q] = c
                        active[c] = True
                        q += 1
                        break
                # drop working-set position kdrop: delete its column of R, shift the others
                # left and restore the triangle with Givens rotations on the rows of R and
                # the columns of J (J' N = [R; 0] is preserved)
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
                q -= 1
        for i in range(q):
            lb[act[i]] = u[i] if u[i] > 0.0 else 0.0
        if c_extra >= 0:
            lb[c_extra] += uc_extra
        status[b] = st
        iters[b] = it
        # ---- residuals -------------------------------------------------------------------
        pres = 0.0
        comp = 0.0
        for j in range(nc):
            gx = 0.0
            for k in range(nz):
                gx += Gb[j, k] * xb[k]
            v = gx - hb[j]
            if v > pres:
                pres = v
            if lb[j] != 0.0:
                comp = max(comp, abs(lb[j] * v))
        dres = 0.0
        for k in range(nz):
            s = pb[k]
            for m in range(nz):
                s += 0.5 * (Qb[k, m] + Qb[m, k]) * xb[m]
            for j in range(nc):
                s += Gb[j, k] * lb[j]
            dres = max(dres, abs(s))
        resid[0, b] = pres
        resid[1, b] = dres
        resid[2, b] = comp


@njit(nogil=True, **_JIT)
def qp_backward(
    lo: int,
    hi: int,
    cid: int,
    Q: np.ndarray,
    G: np.ndarray,
    x: np.ndarray,
    lam: np.ndarray,
    p: np.ndarray,
    status: np.ndarray,
    v: np.ndarray,
    active_tol: float,
    need_g: bool,
    need_q: bool,
    gp: np.ndarray,
    gh: np.ndarray,
    gG: np.ndarray,
    gQ: np.ndarray,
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

    Works on instances ``lo..hi-1``, releasing the GIL (callers run disjoint ranges in
    parallel threads).  ``gG`` / ``gQ`` have a leading axis of ``B`` (per instance) or, for a
    shared ``G`` / ``Q``, one row per range: this range's partial sum goes to row ``cid`` (the
    caller sums the rows).  They must come zero-filled and are not touched unless ``need_g`` /
    ``need_q``.
    """
    nz = x.shape[1]
    nc = lam.shape[1]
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
        qb = 0 if shared_q else b
        gb = 0 if shared_g else b
        ig = cid if shared_g else b
        iq = cid if shared_q else b
        for j in range(nc):
            gh[b, j] = 0.0
        if status[b] != OPTIMAL:
            for k in range(nz):
                gp[b, k] = 0.0
            continue
        Qb = Q[qb]
        Gb = G[gb]
        xb = x[b]
        _cholesky(Qb, L)
        # scale for the activity test
        scale = 0.0
        for k in range(nz):
            s = 0.0
            for m in range(nz):
                s += 0.5 * (Qb[k, m] + Qb[m, k]) * xb[m]
            scale = max(scale, abs(s), abs(p[b, k]))
        m_act = 0
        for j in range(nc):
            lj = lam[b, j]
            if lj > 0.0 and m_act < nz:
                gmax = 0.0
                for k in range(nz):
                    gmax = max(gmax, abs(Gb[j, k]))
                if lj * gmax > active_tol * scale:
                    acts[m_act] = j
                    m_act += 1
        # W = L^{-1} G_A'
        for cidx in range(m_act):
            _lower_solve(L, Gb[acts[cidx]], col)
            for k in range(nz):
                W[k, cidx] = col[k]
        _lower_solve(L, v[b], vt)
        # Householder QR of W, applied to vt on the fly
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
        for cidx in range(m_act - 1, -1, -1):
            s = vt[cidx]
            for c2 in range(cidx + 1, m_act):
                s -= W[cidx, c2] * bb[c2]
            rd = rdiag[cidx]
            bb[cidx] = s / rd if abs(rd) > 1e-14 * rmax else 0.0
        # residual v~ - W b = Q_W [0; (Q_W' v~)[m:]]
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
