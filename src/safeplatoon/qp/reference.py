r"""Independent exact references and problem generators for :mod:`safeplatoon.qp`.

Nothing here is on the hot path: these routines exist so that tests and
``benchmarks/qp_layer.py`` can check :func:`safeplatoon.qp.solve_qp` against algorithms that
share no code (and no algorithm) with it.

References
----------
* :func:`solve_enumerate` — active-set enumeration.  A strictly convex QP has a unique
  minimiser ``w*`` and, by Caratheodory, a set ``S`` of linearly independent constraints with
  multipliers ``lam_S >= 0`` such that ``w*`` solves the equality-constrained problem on
  ``S``.  For each subset ``S`` with ``|S| <= nz`` solve that problem in closed form: with
  ``Q = L L'``, ``y = L'w``, ``c = L^{-1}p`` and ``E = G L^{-T}``,

      y = -c + E_S^+ (h_S + E_S c),   lam_S = -(E_S E_S')^{-1} (h_S + E_S c),   w = L^{-T} y

  (through an SVD of ``E_S``; subsets with rank-deficient ``E_S`` are skipped) and keep the
  ``(w, lam)`` that is primal feasible (``G w <= h``) and dual feasible (``lam >= 0``).  No
  subset passes exactly when the instance is infeasible.  Exponential in ``nc`` (fine up to about 14 rows).
* :func:`solve_ldp_nnls` — Lawson & Hanson's reduction of the QP to least-distance programming
  solved by non-negative least squares (``scipy.optimize.nnls``): with ``Q = L L'`` and
  ``y = L'w + L^{-1}p`` the QP is ``min 1/2 |y|^2 s.t. E y <= f``, ``E = G L^{-T}``,
  ``f = h + G Q^{-1} p``; with ``A = [-E'; -f']`` and ``e = (0, ..., 0, 1)``, solve
  ``u = argmin_{u >= 0} |A u - e|`` and ``r = A u - e``: ``r = 0`` proves infeasibility,
  otherwise ``y = -r[:nz] / r[nz]``.
* :func:`solve_quadprog` — the ``quadprog`` package (Goldfarb-Idnani in Fortran), if installed.
* :func:`solve_exact_rational` — active-set enumeration in exact rational arithmetic
  (:class:`fractions.Fraction`, every float64 input converted exactly): the reference for badly
  scaled data, where any float64 method (the enumeration above included) loses the small
  terms.  For tiny problems only (``nz <= 4``, ``nc <= 6``).

Generators
----------
* :func:`random_structured_qps` — the paper-sized CBF safety-layer QPs (see its docstring).
* :func:`random_planted_qps` — random QPs with a planted, known solution and optional
  degenerate rows (duplicates, zero padding rows, weakly active and redundant rows).
* :func:`make_infeasible` — turns chosen instances of a batch infeasible.
"""

from __future__ import annotations

import itertools
from fractions import Fraction
from typing import NamedTuple

import numpy as np
import torch

__all__ = [
    "QPBatch",
    "make_infeasible",
    "random_planted_qps",
    "random_structured_qps",
    "solve_enumerate",
    "solve_exact_rational",
    "solve_ldp_nnls",
    "solve_quadprog",
]


class QPBatch(NamedTuple):
    """A batch of QPs ``min 1/2 w'Qw + p'w s.t. Gw <= h`` as float64 torch tensors.

    ``Q`` is ``(nz, nz)`` or ``(B, nz, nz)``, ``G`` is ``(nc, nz)`` or ``(B, nc, nz)``;
    ``w_star`` is the planted solution ``(B, nz)`` when known, else ``None``.
    """

    Q: torch.Tensor
    p: torch.Tensor
    G: torch.Tensor
    h: torch.Tensor
    w_star: torch.Tensor | None = None


def _np(t: torch.Tensor | np.ndarray) -> np.ndarray:
    if isinstance(t, torch.Tensor):
        return t.detach().to(dtype=torch.float64, device="cpu").numpy()
    return np.asarray(t, dtype=np.float64)


def _batched(
    Q: torch.Tensor | np.ndarray,
    p: torch.Tensor | np.ndarray,
    G: torch.Tensor | np.ndarray,
    h: torch.Tensor | np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    Qn, pn, Gn, hn = _np(Q), _np(p), _np(G), _np(h)
    B = pn.shape[0]
    if Qn.ndim == 2:
        Qn = np.broadcast_to(Qn, (B, *Qn.shape))
    if Gn.ndim == 2:
        Gn = np.broadcast_to(Gn, (B, *Gn.shape))
    Qn = 0.5 * (Qn + np.swapaxes(Qn, 1, 2))
    return Qn, pn, Gn, hn


# --------------------------------------------------------------------------------------------
# references
# --------------------------------------------------------------------------------------------


def solve_enumerate(
    Q: torch.Tensor | np.ndarray,
    p: torch.Tensor | np.ndarray,
    G: torch.Tensor | np.ndarray,
    h: torch.Tensor | np.ndarray,
    *,
    tol: float = 1e-9,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact solution by active-set enumeration (see the module docstring).

    Vectorised over instances, looping over the ``sum_{k <= nz} C(nc, k)`` subsets.

    Returns ``(w (B, nz), lam (B, nc), feasible (B,) bool)``; ``w`` and ``lam`` are NaN for
    instances where no subset is primal and dual feasible to ``tol`` (relative), which for a
    strictly convex QP means infeasible.
    """
    Qn, pn, Gn, hn = _batched(Q, p, G, h)
    B, nz = pn.shape
    nc = hn.shape[1]
    # work in y = L'w (Q = L L'): 1/2|y|^2 + c'y, c = L^{-1}p, rows E = G L^{-T}
    L = np.linalg.cholesky(Qn)
    Linv = np.linalg.inv(L)
    c = np.einsum("bij,bj->bi", Linv, pn)
    E = np.einsum("bij,bkj->bik", Gn, Linv)  # G L^{-T}
    best = np.full(B, np.inf)
    w_best = np.full((B, nz), np.nan)
    lam_best = np.full((B, nc), np.nan)
    absG = np.abs(Gn)
    with np.errstate(all="ignore"):
        for k in range(min(nz, nc) + 1):
            for S in itertools.combinations(range(nc), k):
                idx = list(S)
                lam = np.zeros((B, nc))
                ok = np.ones(B, dtype=bool)
                if k == 0:
                    y = -c
                else:
                    # y = -c + E_S^+ (h_S + E_S c), lam_S = -(E_S E_S')^{-1}(h_S + E_S c),
                    # through the SVD E_S = U diag(sv) V' (no normal equations)
                    ES = E[:, idx, :]
                    rhs = hn[:, idx] + np.einsum("bkj,bj->bk", ES, c)
                    U, sv, Vt = np.linalg.svd(ES, full_matrices=False)
                    ok = (sv[:, -1] > 1e-10 * np.maximum(sv[:, 0], 1e-300)) & np.isfinite(
                        rhs
                    ).all(axis=1)
                    sv = np.where(ok[:, None], sv, 1.0)
                    coef = np.einsum("bji,bj->bi", U, np.where(ok[:, None], rhs, 0.0)) / sv
                    y = -c + np.einsum("bji,bj->bi", Vt, coef)
                    lam[:, idx] = -np.einsum("bij,bj->bi", U, coef / sv)
                w = np.einsum("bji,bj->bi", Linv, y)  # L^{-T} y
                Gw = np.einsum("bij,bj->bi", Gn, w)
                scale = 1.0 + np.abs(hn) + np.einsum("bij,bj->bi", absG, np.abs(w))
                if nc:
                    viol = np.where(np.isfinite(hn), (Gw - hn) / scale, -np.inf)
                    pviol = np.maximum(viol.max(axis=1), 0.0)
                    dviol = np.maximum(-lam.min(axis=1), 0.0) / (1.0 + np.abs(lam).max(axis=1))
                    # rows of S must hold with equality (a check of the solve's accuracy)
                    eq = np.abs(viol[:, idx]).max(axis=1) if k else np.zeros(B)
                else:
                    pviol = dviol = eq = np.zeros(B)
                score = np.where(ok, np.maximum(np.maximum(pviol, dviol), eq), np.inf)
                better = score < best
                best = np.where(better, score, best)
                w_best[better] = w[better]
                lam_best[better] = lam[better]
    feasible = best <= tol
    w_best[~feasible] = np.nan
    lam_best[~feasible] = np.nan
    return w_best, lam_best, feasible


def _solve_rational(A: list[list[Fraction]], b: list[Fraction]) -> list[Fraction] | None:
    """``A x = b`` by Gaussian elimination in exact arithmetic; ``None`` when ``A`` is singular."""
    n = len(b)
    M = [[*row, b[i]] for i, row in enumerate(A)]
    for col in range(n):
        piv = next((r for r in range(col, n) if M[r][col] != 0), None)
        if piv is None:
            return None
        M[col], M[piv] = M[piv], M[col]
        for r in range(n):
            if r != col and M[r][col] != 0:
                f = M[r][col] / M[col][col]
                M[r] = [a - f * c for a, c in zip(M[r], M[col], strict=True)]
    return [M[i][n] / M[i][i] for i in range(n)]


def solve_exact_rational(
    Q: np.ndarray, p: np.ndarray, G: np.ndarray, h: np.ndarray
) -> tuple[np.ndarray, bool]:
    """Exact solution of ONE instance (``Q (nz, nz)`` SPD, ``p (nz,)``, ``G (nc, nz)``,
    ``h (nc,)``, finite) in rational arithmetic, rounded to float64 at the end.

    For every subset ``S`` of at most ``nz`` rows, solve ``[Q G_S'; G_S 0] [w; lam_S] =
    [-p; h_S]`` exactly (``Q`` through its symmetric part) and keep the first ``(w, lam)``
    with ``G w <= h`` and ``lam >= 0`` exactly: the unique KKT point.  Returns
    ``(w (nz,), feasible)``; ``w`` is NaN when no subset passes (infeasible).
    """
    nz, nc = p.shape[0], h.shape[0]
    Qf = [[(Fraction(Q[i, j]) + Fraction(Q[j, i])) / 2 for j in range(nz)] for i in range(nz)]
    pf = [Fraction(v) for v in p]
    Gf = [[Fraction(v) for v in row] for row in G]
    hf = [Fraction(v) for v in h]
    for k in range(min(nz, nc) + 1):
        for S in itertools.combinations(range(nc), k):
            A = [Qf[i] + [Gf[j][i] for j in S] for i in range(nz)]
            A += [Gf[j] + [Fraction(0)] * k for j in S]
            sol = _solve_rational(A, [-v for v in pf] + [hf[j] for j in S])
            if sol is None or any(v < 0 for v in sol[nz:]):
                continue
            w = sol[:nz]
            if all(sum(g * x for g, x in zip(Gf[j], w, strict=True)) <= hf[j] for j in range(nc)):
                return np.array([float(v) for v in w]), True
    return np.full(nz, np.nan), False


def solve_ldp_nnls(
    Q: torch.Tensor | np.ndarray,
    p: torch.Tensor | np.ndarray,
    G: torch.Tensor | np.ndarray,
    h: torch.Tensor | np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Solution through least-distance programming and ``scipy.optimize.nnls``.

    Returns ``(w (B, nz), feasible (B,) bool)`` (``w`` is NaN where infeasible).  A Python
    loop over instances: for checking only.
    """
    from scipy.optimize import nnls

    Qn, pn, Gn, hn = _batched(Q, p, G, h)
    B, nz = pn.shape
    w = np.full((B, nz), np.nan)
    feasible = np.zeros(B, dtype=bool)
    e = np.zeros(nz + 1)
    e[nz] = 1.0
    for b in range(B):
        Lc = np.linalg.cholesky(Qn[b])
        Linv = np.linalg.inv(Lc)
        keep = np.isfinite(hn[b])
        Gb = Gn[b][keep]
        E = Gb @ Linv.T
        f = hn[b][keep] + Gb @ np.linalg.solve(Qn[b], pn[b])
        A = np.vstack([-E.T, -f[None, :]])
        u, _ = nnls(A, e, maxiter=50 * (A.shape[1] + 1))
        r = A @ u - e
        if np.linalg.norm(r) <= 1e-10 or abs(r[nz]) <= 1e-14:
            continue
        y = -r[:nz] / r[nz]
        w[b] = Linv.T @ (y - Linv @ pn[b])
        feasible[b] = True
    return w, feasible


def solve_quadprog(
    Q: torch.Tensor | np.ndarray,
    p: torch.Tensor | np.ndarray,
    G: torch.Tensor | np.ndarray,
    h: torch.Tensor | np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Solution by the ``quadprog`` package; raises ``ImportError`` if it is not installed.

    Returns ``(w (B, nz), feasible (B,) bool)`` (``w`` is NaN where quadprog reports the
    constraints inconsistent).  A Python loop over instances: for checking only.
    """
    import quadprog

    Qn, pn, Gn, hn = _batched(Q, p, G, h)
    B, nz = pn.shape
    w = np.full((B, nz), np.nan)
    feasible = np.zeros(B, dtype=bool)
    for b in range(B):
        keep = np.isfinite(hn[b])
        try:
            sol = quadprog.solve_qp(
                np.ascontiguousarray(Qn[b]), -pn[b], -Gn[b][keep].T.copy(), -hn[b][keep]
            )
        except ValueError:
            continue
        w[b] = sol[0]
        feasible[b] = True
    return w, feasible


# --------------------------------------------------------------------------------------------
# generators
# --------------------------------------------------------------------------------------------

TAU = 0.3
"""Time-headway-like coefficient of the structured CBF rows."""
K_CBF = 0.4
"""Class-K gain of the structured CBF rows."""


def random_structured_qps(
    B: int,
    seed: int = 0,
    *,
    variant: str = "paper",
    p_scale: float = 0.1,
    shared: bool = False,
) -> QPBatch:
    r"""Random QPs with the structure of the paper's cooperative CBF safety layer.

    ``variant="paper"``: ``nz = 8``, ``w = (u_1, u_2, s_1..s_4, r_1, r_2)``: two inputs (Q
    diagonal 2), four slacks (2 * 100) and two relaxations (2 * 1e4); ``nc = 10`` rows::

        +-u_j <= 5 -+ nom_j                    (4 box rows, nominal input nom_j ~ U[-6, 6])
        tau u_j - r_j <= c_j                   (j = 1, 2)
        -(k tau) u_1 - s_i <= c_i              (i = 1, 2)
        -(k tau)(u_1 + u_2) - s_i <= c_i       (i = 3, 4)

    with ``tau = 0.3``, ``k = 0.4``, ``c ~ U[-1, 4]`` (each CBF row active with probability
    about 0.2; 0 to 4 active rows in the bulk of the instances) and ``p`` zero except on the
    inputs, ``p_scale * N(0, 1)`` there.

    ``variant="small"``: ``nz = 5`` (``u_1, u_2, s_1, s_2, r_1``), ``nc = 7`` (4 box rows,
    ``tau u_1 - r_1``, ``-(k tau) u_1 - s_1``, ``-(k tau)(u_1 + u_2) - s_2``).

    ``Q`` is returned shared ``(nz, nz)``; ``G`` is ``(B, nc, nz)`` (as the safety layer, whose
    CBF rows depend on the state, passes it) or ``(nc, nz)`` when ``shared``.  Every instance
    is feasible (slacks/relaxations absorb the CBF rows, the box is never empty).
    """
    rng = np.random.default_rng(seed)
    kt = K_CBF * TAU
    if variant == "paper":
        qdiag = np.array([2.0, 2.0, 200.0, 200.0, 200.0, 200.0, 2e4, 2e4])
        rows = np.zeros((10, 8))
        rows[0, 0], rows[1, 0], rows[2, 1], rows[3, 1] = 1.0, -1.0, 1.0, -1.0
        rows[4, 0], rows[4, 6] = TAU, -1.0
        rows[5, 1], rows[5, 7] = TAU, -1.0
        rows[6, 0], rows[6, 2] = -kt, -1.0
        rows[7, 0], rows[7, 3] = -kt, -1.0
        rows[8, 0], rows[8, 1], rows[8, 4] = -kt, -kt, -1.0
        rows[9, 0], rows[9, 1], rows[9, 5] = -kt, -kt, -1.0
    elif variant == "small":
        qdiag = np.array([2.0, 2.0, 200.0, 200.0, 2e4])
        rows = np.zeros((7, 5))
        rows[0, 0], rows[1, 0], rows[2, 1], rows[3, 1] = 1.0, -1.0, 1.0, -1.0
        rows[4, 0], rows[4, 4] = TAU, -1.0
        rows[5, 0], rows[5, 2] = -kt, -1.0
        rows[6, 0], rows[6, 1], rows[6, 3] = -kt, -kt, -1.0
    else:
        raise ValueError(f"variant must be 'paper' or 'small', got {variant!r}")
    nc, nz = rows.shape
    nom = rng.uniform(-6.0, 6.0, size=(B, 2))
    h = np.empty((B, nc))
    h[:, 0] = 5.0 - nom[:, 0]
    h[:, 1] = 5.0 + nom[:, 0]
    h[:, 2] = 5.0 - nom[:, 1]
    h[:, 3] = 5.0 + nom[:, 1]
    h[:, 4:] = rng.uniform(-1.0, 4.0, size=(B, nc - 4))
    p = np.zeros((B, nz))
    p[:, :2] = p_scale * rng.standard_normal((B, 2))
    Q = torch.from_numpy(np.diag(qdiag))
    G = torch.from_numpy(rows) if shared else torch.from_numpy(np.repeat(rows[None], B, axis=0))
    return QPBatch(Q, torch.from_numpy(p), G, torch.from_numpy(h))


def random_planted_qps(
    B: int,
    nz: int,
    nc: int,
    seed: int = 0,
    *,
    n_active: int | None = None,
    diag_Q: bool = True,
    degenerate: bool = False,
) -> QPBatch:
    """Random strictly convex QPs whose solution ``w_star`` is known by construction.

    Draw ``w*``, an active set ``A`` of ``k`` rows (``k = n_active``, or uniform in
    ``0..min(nz, nc)``), multipliers ``lam_A ~ U[0.1, 2]``; set ``h_A = G_A w*``,
    ``h_j = g_j'w* + U[0.1, 2]`` off ``A`` and ``p = -Q w* - G_A' lam_A``: the KKT conditions
    hold at ``w*``, which is therefore the unique minimiser.  ``Q`` is diagonal
    (``U[0.5, 5]``) or a random well-conditioned SPD matrix.

    With ``degenerate=True`` the inactive rows are overwritten, cyclically, with: a duplicate
    of an active row (same ``h``), a zero row ``0'w <= c`` with ``c ~ U[0, 1]`` (padding), a
    weakly active row (``h_j = g_j'w*``, multiplier 0) and a redundant row (the sum of two
    active rows and of their ``h``); none of them changes ``w*``.
    """
    rng = np.random.default_rng(seed)
    if diag_Q:
        Q = np.zeros((B, nz, nz))
        idx = np.arange(nz)
        Q[:, idx, idx] = rng.uniform(0.5, 5.0, size=(B, nz))
    else:
        A = rng.standard_normal((B, nz, nz))
        Q = A @ np.swapaxes(A, 1, 2) / nz + 0.5 * np.eye(nz)
    G = rng.standard_normal((B, nc, nz))
    w_star = rng.standard_normal((B, nz))
    h = np.einsum("bij,bj->bi", G, w_star) + rng.uniform(0.1, 2.0, size=(B, nc))
    lam = np.zeros((B, nc))
    kmax = min(nz, nc)
    for b in range(B):
        k = int(rng.integers(0, kmax + 1)) if n_active is None else min(n_active, kmax)
        perm = rng.permutation(nc)
        act, inact = perm[:k], perm[k:]
        lam[b, act] = rng.uniform(0.1, 2.0, size=k)
        h[b, act] = G[b, act] @ w_star[b]
        if degenerate and k > 0:
            for i, j in enumerate(inact):
                kind = i % 4
                if kind == 0:
                    a = act[rng.integers(k)]
                    G[b, j], h[b, j] = G[b, a], h[b, a]
                elif kind == 1:
                    G[b, j], h[b, j] = 0.0, rng.uniform(0.0, 1.0)
                elif kind == 2:
                    h[b, j] = G[b, j] @ w_star[b]
                else:
                    a1, a2 = act[rng.integers(k)], act[rng.integers(k)]
                    G[b, j] = G[b, a1] + G[b, a2]
                    h[b, j] = h[b, a1] + h[b, a2]
    p = -np.einsum("bij,bj->bi", Q, w_star) - np.einsum("bij,bi->bj", G, lam)
    return QPBatch(
        torch.from_numpy(Q),
        torch.from_numpy(p),
        torch.from_numpy(G),
        torch.from_numpy(h),
        torch.from_numpy(w_star),
    )


def make_infeasible(batch: QPBatch, which: np.ndarray | list[int], seed: int = 0) -> QPBatch:
    """Return a copy of ``batch`` in which the instances ``which`` are infeasible.

    Needs per-instance ``G`` ``(B, nc, nz)`` and ``nc >= 3``.  Cycling over the chosen
    instances it plants one of: two opposite rows ``g'w <= c`` and ``-g'w <= -c - 1``; a zero
    row with negative right-hand side (``0'w <= -1``); three rows ``g_1, g_2, -(g_1 + g_2)``
    whose right-hand sides sum to -1 (no two of them are contradictory alone).
    """
    rng = np.random.default_rng(seed)
    Q, p, G, h = (t.clone() for t in batch[:4])
    if G.dim() != 3:
        raise ValueError("make_infeasible needs a per-instance G of shape (B, nc, nz)")
    nc, nz = G.shape[1:]
    if nc < 3:
        raise ValueError("make_infeasible needs nc >= 3")
    for i, b in enumerate(which):
        kind = i % 3
        if kind == 0:
            g = torch.from_numpy(rng.standard_normal(nz))
            G[b, 0], h[b, 0] = g, 0.3
            G[b, 1], h[b, 1] = -g, -1.3
        elif kind == 1:
            G[b, 0], h[b, 0] = 0.0, -1.0
        else:
            g1 = torch.from_numpy(rng.standard_normal(nz))
            g2 = torch.from_numpy(rng.standard_normal(nz))
            G[b, 0], G[b, 1], G[b, 2] = g1, g2, -(g1 + g2)
            h[b, 0], h[b, 1], h[b, 2] = 0.5, 0.5, -2.0
    return QPBatch(Q, p, G, h, None)
