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
tolerance ``tol * (|h_c| + sum_k |g_ck w_k|)``).  None: ``w`` is optimal.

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

Each iteration (an add or a drop) strictly increases the dual objective, so the method ends
after finitely many iterations, with an exact (to rounding) solution: the final ``w`` makes
its active constraints tight by construction.  Cost per iteration: ``O(nc nz + nz^2)``.

Backward: implicit differentiation of the KKT conditions
---------------------------------------------------------
See :func:`qp_backward`.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

OPTIMAL = 0
INFEASIBLE = 1
MAX_ITER = 2
NOT_CONVEX = 3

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
def _drop(k: int, q: int, J: np.ndarray, R: np.ndarray, u: np.ndarray, act: np.ndarray) -> None:
    """Remove working-set position ``k`` (of ``q``): shift columns, re-triangularise by Givens."""
    nz = J.shape[0]
    for i in range(k, q - 1):
        act[i] = act[i + 1]
        u[i] = u[i + 1]
        for row in range(q):
            R[row, i] = R[row, i + 1]
    for row in range(q):
        R[row, q - 1] = 0.0
    for i in range(k, q - 1):
        a = R[i, i]
        b = R[i + 1, i]
        if b == 0.0:
            continue
        rho = np.hypot(a, b)
        c = a / rho
        s = b / rho
        for col in range(i, q - 1):
            ri = R[i, col]
            rj = R[i + 1, col]
            R[i, col] = c * ri + s * rj
            R[i + 1, col] = -s * ri + c * rj
        R[i + 1, i] = 0.0
        for row in range(nz):
            ji = J[row, i]
            jj = J[row, i + 1]
            J[row, i] = c * ji + s * jj
            J[row, i + 1] = -s * ji + c * jj


@njit(**_JIT)
def _add(q: int, d: np.ndarray, J: np.ndarray, R: np.ndarray) -> None:
    """Append the normal whose ``J'n`` is ``d``: rotate ``d[q:]`` onto ``d[q]``, extend ``R``."""
    nz = J.shape[0]
    for i in range(nz - 1, q, -1):
        b = d[i]
        if b == 0.0:
            continue
        a = d[i - 1]
        rho = np.hypot(a, b)
        c = a / rho
        s = b / rho
        d[i - 1] = rho
        d[i] = 0.0
        for row in range(nz):
            ja = J[row, i - 1]
            jb = J[row, i]
            J[row, i - 1] = c * ja + s * jb
            J[row, i] = -s * ja + c * jb
    for row in range(q + 1):
        R[row, q] = d[row]


@njit(**_JIT)
def gi_solve_one(
    Q: np.ndarray,
    p: np.ndarray,
    G: np.ndarray,
    h: np.ndarray,
    tol: float,
    dep_tol: float,
    max_iter: int,
    x: np.ndarray,
    lam: np.ndarray,
    work: np.ndarray,
    vec: np.ndarray,
    act: np.ndarray,
    active: np.ndarray,
) -> tuple[int, int]:
    """Solve one instance in place (``x``, ``lam``); returns ``(status, iterations)``.

    ``work``: ``(3, nz, nz)`` scratch (``L``, ``J``, ``R``); ``vec``: ``(5 + ..., max(nz, nc))``
    scratch rows (``d``, ``z``, ``r``, ``u``, ``|g_j|``); ``act``: ``(nz,)`` int64 working set;
    ``active``: ``(nc,)`` bool membership.

    On exit ``x`` is the last iterate (the optimum when the status is OPTIMAL; otherwise the
    minimiser of the objective over the constraints of the final working set, finite), and
    ``lam`` holds the working-set multipliers (zero elsewhere).
    """
    nz = p.shape[0]
    nc = h.shape[0]
    L = work[0]
    J = work[1]
    R = work[2]
    d = vec[0]
    z = vec[1]
    r = vec[2]
    u = vec[3]
    gnorm = vec[4]
    for j in range(nc):
        lam[j] = 0.0
    pd, diag = _cholesky(Q, L)
    if not pd:
        for k in range(nz):
            x[k] = 0.0
        return NOT_CONVEX, 0
    # J = L^{-T}: column i of J' ... row i of L^{-1}; solve L y = e_i for each unit vector.
    for i in range(nz):
        for k in range(nz):
            J[k, i] = 0.0
            R[k, i] = 0.0
    if diag:
        for i in range(nz):
            J[i, i] = 1.0 / L[i, i]
    else:
        for i in range(nz):
            # column i of L^{-1}: forward substitution with e_i, stored as row i of J
            for k in range(nz):
                s = 1.0 if k == i else 0.0
                for m in range(i, k):
                    s -= L[k, m] * J[i, m]
                J[i, k] = s / L[k, k] if k >= i else 0.0
    # x = -J J' p
    for i in range(nz):
        s = 0.0
        for k in range(nz):
            s += J[k, i] * p[k]
        d[i] = s
    for k in range(nz):
        s = 0.0
        for i in range(nz):
            s += J[k, i] * d[i]
        x[k] = -s
    for j in range(nc):
        s = 0.0
        for k in range(nz):
            s += G[j, k] * G[j, k]
        gnorm[j] = np.sqrt(s)
        active[j] = False
    q = 0
    it = 0
    status = OPTIMAL
    finished = False
    while not finished:
        # ---- step 1: most violated constraint (scaled by |g_j|) -----------------------------
        best = -1
        bestv = 0.0
        for j in range(nc):
            if active[j]:
                continue
            gx = 0.0
            sa = 0.0
            for k in range(nz):
                t = G[j, k] * x[k]
                gx += t
                sa += abs(t)
            viol = gx - h[j]
            if viol > tol * (abs(h[j]) + sa):
                if gnorm[j] == 0.0:
                    # 0'w <= h_j with h_j < 0: no w satisfies it
                    status = INFEASIBLE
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
        # ---- step 2: move towards feasibility of c, dropping blocking constraints -----------
        while True:
            if it >= max_iter:
                status = MAX_ITER
                finished = True
                break
            it += 1
            dn2 = 0.0
            d2n2 = 0.0
            for i in range(nz):
                s = 0.0
                for k in range(nz):
                    s -= J[k, i] * G[c, k]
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
                    gx += G[c, k] * x[k]
                t2 = max(gx - h[c], 0.0) / d2n2
            t1 = np.inf
            kdrop = -1
            for i in range(q):
                if r[i] > 1e-14 * rmax:
                    ratio = u[i] / r[i]
                    if ratio < t1:
                        t1 = ratio
                        kdrop = i
            if kdrop < 0 and t2 == np.inf:
                status = INFEASIBLE
                finished = True
                break
            if t2 == np.inf:
                # n_c depends on the active normals: pure dual step, then drop the blocker
                for i in range(q):
                    u[i] -= t1 * r[i]
                uc += t1
                active[act[kdrop]] = False
                _drop(kdrop, q, J, R, u, act)
                q -= 1
                continue
            t = t2 if t2 <= t1 else t1
            for k in range(nz):
                x[k] += t * z[k]
            for i in range(q):
                u[i] -= t * r[i]
            uc += t
            if t2 <= t1:
                _add(q, d, J, R)
                u[q] = uc
                act[q] = c
                active[c] = True
                q += 1
                break
            active[act[kdrop]] = False
            _drop(kdrop, q, J, R, u, act)
            q -= 1
    for i in range(q):
        lam[act[i]] = u[i] if u[i] > 0.0 else 0.0
    return status, it


@njit(**_JIT)
def _residuals(
    Q: np.ndarray, p: np.ndarray, G: np.ndarray, h: np.ndarray, x: np.ndarray, lam: np.ndarray
) -> tuple[float, float, float]:
    """Absolute KKT residuals ``(max(0, max_j g_j'x - h_j), |Qx + p + G'lam|_inf,
    max_j lam_j |h_j - g_j'x|)`` (``Q`` through its symmetric part)."""
    nz = x.shape[0]
    nc = h.shape[0]
    pres = 0.0
    comp = 0.0
    for j in range(nc):
        gx = 0.0
        for k in range(nz):
            gx += G[j, k] * x[k]
        v = gx - h[j]
        if v > pres:
            pres = v
        if lam[j] != 0.0:
            cj = abs(lam[j] * v)
            if cj > comp:
                comp = cj
    dres = 0.0
    for k in range(nz):
        s = p[k]
        for m in range(nz):
            s += 0.5 * (Q[k, m] + Q[m, k]) * x[m]
        for j in range(nc):
            s += G[j, k] * lam[j]
        if abs(s) > dres:
            dres = abs(s)
    return pres, dres, comp


@njit(cache=True, error_model="numpy", parallel=True)
def qp_forward(
    Q: np.ndarray,
    p: np.ndarray,
    G: np.ndarray,
    h: np.ndarray,
    tol: float,
    dep_tol: float,
    max_iter: int,
    nchunks: int,
    x: np.ndarray,
    lam: np.ndarray,
    status: np.ndarray,
    iters: np.ndarray,
    resid: np.ndarray,
) -> None:
    """Solve ``B = p.shape[0]`` instances, in parallel over ``nchunks`` contiguous chunks.

    Writes ``x (B, nz)``, ``lam (B, nc)``, ``status (B,)``, ``iters (B,)`` and
    ``resid (3, B)`` (primal, dual, complementarity residuals; see :func:`_residuals`).
    """
    B = p.shape[0]
    nz = p.shape[1]
    nc = h.shape[1]
    shared_q = Q.shape[0] == 1
    shared_g = G.shape[0] == 1
    nv = max(nz, nc)
    for ch in prange(nchunks):
        lo = (B * ch) // nchunks
        hi = (B * (ch + 1)) // nchunks
        work = np.empty((3, nz, nz))
        vec = np.empty((5, nv))
        act = np.empty(nz, dtype=np.int64)
        active = np.empty(nc, dtype=np.bool_)
        for b in range(lo, hi):
            qb = 0 if shared_q else b
            gb = 0 if shared_g else b
            st, it = gi_solve_one(
                Q[qb], p[b], G[gb], h[b], tol, dep_tol, max_iter, x[b], lam[b], work, vec, act,
                active,
            )
            status[b] = st
            iters[b] = it
            pr, dr, cr = _residuals(Q[qb], p[b], G[gb], h[b], x[b], lam[b])
            resid[0, b] = pr
            resid[1, b] = dr
            resid[2, b] = cr


@njit(cache=True, error_model="numpy", parallel=True)
def qp_backward(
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
    nchunks: int,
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

    ``gG`` / ``gQ`` have a leading axis of ``B`` (per instance) or ``nchunks`` (shared ``G`` /
    ``Q``: per-chunk partial sums, to be summed by the caller); they are not touched unless
    ``need_g`` / ``need_q``.
    """
    B = x.shape[0]
    nz = x.shape[1]
    nc = lam.shape[1]
    shared_q = Q.shape[0] == 1
    shared_g = G.shape[0] == 1
    for ch in prange(nchunks):
        lo = (B * ch) // nchunks
        hi = (B * (ch + 1)) // nchunks
        L = np.empty((nz, nz))
        W = np.empty((nz, nz))
        tau = np.empty(nz)
        rdiag = np.empty(nz)
        vt = np.empty(nz)
        a = np.empty(nz)
        bb = np.empty(nz)
        col = np.empty(nz)
        acts = np.empty(nz, dtype=np.int64)
        cid = np.int64(ch)
        if need_g and shared_g:
            gG[cid] = 0.0
        if need_q and shared_q:
            gQ[cid] = 0.0
        for b in range(lo, hi):
            qb = 0 if shared_q else b
            gb = 0 if shared_g else b
            ig = cid if shared_g else b
            iq = cid if shared_q else b
            for j in range(nc):
                gh[b, j] = 0.0
            if need_g and not shared_g:
                gG[b] = 0.0
            if need_q and not shared_q:
                gQ[b] = 0.0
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
