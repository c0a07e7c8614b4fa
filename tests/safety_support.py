"""Support code of the safety-layer tests (no tests here): random states and an independent QP."""

from __future__ import annotations

import numpy as np
import torch
from scipy.optimize import linprog, minimize, nnls

from safeplatoon.config import PlatoonConfig
from safeplatoon.loop.prediction import Prediction
from safeplatoon.loop.view import Layout, make_view
from safeplatoon.platoon.simulator import PlatoonState
from safeplatoon.safety import CBFLayer, SafetyConfig

D = torch.float64


def set_gains(layer: CBFLayer, g_cav: torch.Tensor, g_hdv: torch.Tensor) -> None:
    """Set the softplus-parametrised gains to the given positive values."""
    with torch.no_grad():
        layer.gamma_cav_raw.copy_(g_cav + torch.log(-torch.expm1(-g_cav)))
        layer.gamma_hdv_raw.copy_(g_hdv + torch.log(-torch.expm1(-g_hdv)))


def random_state(pc: PlatoonConfig, B: int, gen: torch.Generator) -> PlatoonState:
    s = 3.0 + 37.0 * torch.rand(B, pc.n, generator=gen, dtype=D)
    v = 5.0 + 20.0 * torch.rand(B, pc.n + 1, generator=gen, dtype=D)
    a = -4.0 + 8.0 * torch.rand(B, pc.n + 1, generator=gen, dtype=D)
    return PlatoonState(s, v, a, 3)


def gather_slots(layout: Layout, full: torch.Tensor) -> torch.Tensor:
    """``full (B, n+1)`` by vehicle index -> ``(B, m, W)`` window slots (padded slots 0)."""
    B = full.shape[0]
    return full[:, layout.idx.reshape(-1)].reshape(B, layout.m, layout.W) * layout.mask.to(full.dtype)


def window(pc: PlatoonConfig, j: int) -> tuple[int, int]:
    ahead = pc.n - 1 if pc.comm_ahead is None else pc.comm_ahead
    behind = pc.n - 1 if pc.comm_behind is None else pc.comm_behind
    return max(1, j - ahead), min(pc.n, j + behind)


def qp_members(
    pc: PlatoonConfig, sc: SafetyConfig, j: int
) -> tuple[list[int], list[int], dict[int, list[int]]]:
    """CAVs, HDVs and sets S_i of the QP of CAV ``j``, written from SPEC 4 / 6 directly."""
    lo, hi = window(pc, j)
    if sc.mode == "noncoop":
        hdvs = []
        for i in range(j + 1, hi + 1):
            if i in pc.cavs:
                break
            hdvs.append(i)
        return [j], hdvs, {i: [j] for i in hdvs}
    cavs = [c for c in pc.cavs if lo <= c <= hi]
    hdvs = [i for i in pc.hdvs if j < i <= hi]
    return cavs, hdvs, {i: [c for c in cavs if c < i] for i in hdvs}


def k_of(sc: SafetyConfig, size: int) -> float:
    return min(sc.k, sc.k_cap / size) if sc.k_rule == "scale" else sc.k


def reference_qp(
    pc: PlatoonConfig, sc: SafetyConfig, st: PlatoonState, a_full: np.ndarray, u_nom: np.ndarray,
    g_cav: np.ndarray, g_hdv: np.ndarray, C: float, b: int, j: int,
) -> dict[str, object]:
    """Scalar, loop-based build of the QP of CAV ``j`` in environment ``b`` from the paper's
    formulas, solved by scipy (SLSQP; relaxation "exact": an LP first finds the least total
    CAV-constraint relaxation, then the QP runs with it fixed)."""
    tau, amin, amax = pc.tau, pc.a_min, pc.a_max
    s = st.s[b].numpy()
    v = st.v[b].numpy()
    cavs, hdvs, S = qp_members(pc, sc, j)
    cav_no = {c: n for n, c in enumerate(pc.cavs)}
    hdv_no = {i: n for n, i in enumerate(pc.hdvs)}
    nC, nH = len(cavs), len(hdvs)
    uh = {c: (u_nom[b, cav_no[c]] if c == j else a_full[b, c]) for c in cavs}

    def h(i: int) -> float:
        return s[i - 1] - tau * v[i]

    # CAV constraint: v_{c-1} - v_c - tau (uh + u) + gamma h_c + delta >= 0, box on uh + u
    cav_lin = {c: v[c - 1] - v[c] - tau * uh[c] + g_cav[cav_no[c]] * h(c) for c in cavs}
    hdv_terms = {}
    for i in hdvs:
        ki = k_of(sc, len(S[i]))
        lf = v[i - 1] - v[i] - tau * a_full[b, i] - sum(ki * (v[c - 1] - v[c]) for c in S[i])
        hsuf = h(i) - sum(ki * h(c) for c in S[i])
        econ = 0.0
        if sc.mode == "coop-cp":
            # |c1|'1 = 1 + tau + sum_j k (1 + tau); |c1|'|B|1 = sum_j k tau (v_j rows of CAVs)
            econ = C * (1 + tau + len(S[i]) * ki * (1 + tau) + len(S[i]) * ki * tau)
        hdv_terms[i] = (lf + tau * ki * sum(uh[c] for c in S[i]) + g_hdv[hdv_no[i]] * hsuf - econ, ki)

    penalty = sc.relaxation == "penalty"
    nz = nC + nH + (nC if penalty else 0)
    fixed_delta = np.zeros(nC)
    if not penalty:
        # LP over (u_c, delta_c): min sum delta s.t. box, CAV constraints, delta >= 0
        A, rhs = [], []
        for n, c in enumerate(cavs):
            row = np.zeros(2 * nC)
            row[n] = 1.0
            A += [row.copy(), -row]
            rhs += [amax - uh[c], uh[c] - amin]
            row = np.zeros(2 * nC)
            row[n], row[nC + n] = tau, -1.0
            A.append(row)
            rhs.append(cav_lin[c])
        res = linprog(np.r_[np.zeros(nC), np.ones(nC)], A_ub=np.array(A), b_ub=np.array(rhs),
                      bounds=[(None, None)] * nC + [(0, None)] * nC, method="highs")
        assert res.status == 0
        fixed_delta = np.maximum(res.x[nC:], 0.0)

    # rows  A x >= c  over x = [u_safe (C) | sigma (H) | delta (C, penalty only)]
    A, c = [], []

    def add(row: np.ndarray, rhs: float) -> None:
        A.append(row)
        c.append(rhs)

    for n, cv in enumerate(cavs):
        row = np.zeros(nz)
        row[n] = -1.0
        add(row, uh[cv] - amax)  # a_max - uh - u >= 0
        add(-row, amin - uh[cv])  # uh + u - a_min >= 0
        row = np.zeros(nz)
        row[n] = -tau
        if penalty:
            row[nC + nH + n] = 1.0
        add(row, -(cav_lin[cv] + fixed_delta[n]))
    for q, i in enumerate(hdvs):
        lin, ki = hdv_terms[i]
        row = np.zeros(nz)
        for cv in S[i]:
            row[cavs.index(cv)] += tau * ki
        row[nC + q] = 1.0
        add(row, -lin)
    A, c = np.array(A), np.array(c)
    H = 2.0 * np.r_[np.ones(nC), sc.slack_weight * np.ones(nH), sc.relax_weight * np.ones(nz - nC - nH)]
    x = _solve_reference(H, A, c)
    delta = x[nC + nH :] if penalty else fixed_delta
    return {"u_safe": float(x[cavs.index(j)]), "sigma": x[nC : nC + nH], "delta": delta,
            "cavs": cavs, "hdvs": hdvs}


def _solve_reference(H: np.ndarray, A: np.ndarray, c: np.ndarray) -> np.ndarray:
    """``min 1/2 x' diag(H) x  s.t.  A x >= c``: SLSQP, then polished to the exact KKT point of the
    active set it found (equality-constrained solve), which is verified primal feasible and dual
    feasible (non-negative multipliers by NNLS) before being returned."""
    cons = [{"type": "ineq", "fun": lambda x: A @ x - c, "jac": lambda x: A}]
    res = minimize(lambda x: 0.5 * float(x @ (H * x)), np.zeros(len(H)), jac=lambda x: H * x,
                   method="SLSQP", constraints=cons, options={"ftol": 1e-14, "maxiter": 2000})
    x0 = res.x
    scale = 1.0 + np.abs(c)
    for tol in (1e-9, 1e-7, 1e-5, 1e-4, 1e-3, 1e-2):
        act = np.abs(A @ x0 - c) <= tol * scale
        Sa = A[act]
        nz, na = len(H), int(act.sum())
        K = np.block([[np.diag(H), -Sa.T], [Sa, np.zeros((na, na))]])
        sol = np.linalg.lstsq(K, np.r_[np.zeros(nz), c[act]], rcond=None)[0]
        x = sol[:nz]
        primal = bool(np.all(A @ x - c >= -1e-9 * scale))
        if na:
            _, rnorm = nnls(Sa.T, H * x)
        else:
            rnorm = float(np.abs(H * x).max())
        if primal and rnorm <= 1e-8 * (1.0 + np.abs(H * x).max()):
            return x
    raise AssertionError(f"reference QP: no verified KKT point (SLSQP: {res.message})")


def make_inputs(
    pc: PlatoonConfig, sc: SafetyConfig, B: int, seed: int
) -> tuple[CBFLayer, PlatoonState, object, Prediction, torch.Tensor, torch.Tensor]:
    """A layer with random gains and a batch of random states, predictions and nominal actions."""
    gen = torch.Generator().manual_seed(seed)
    layer = CBFLayer(pc, sc)
    g_cav = 0.2 + 3.0 * torch.rand(len(pc.cavs), generator=gen, dtype=D)
    g_hdv = 0.2 + 3.0 * torch.rand(len(pc.hdvs), generator=gen, dtype=D)
    set_gains(layer, g_cav, g_hdv)
    st = random_state(pc, B, gen)
    # environment 0: every vehicle 2 m/s faster than its predecessor, 0.1 m above h = 0, so that
    # each CAV constraint needs the relaxation (tau a_min - (v_{j-1} - v_j) - gamma h > 0)
    st.v[0] = 8.0 + 2.0 * torch.arange(pc.n + 1, dtype=D)
    st.s[0] = pc.tau * st.v[0, 1:] + 0.1
    lay = layer.layout
    view = make_view(lay, st, pc.dt)
    a_full = -4.0 + 8.0 * torch.rand(B, pc.n + 1, generator=gen, dtype=D)
    bound = 0.5 * torch.rand(B, lay.m, generator=gen, dtype=D)
    if sc.mode != "coop-cp":
        bound = torch.zeros_like(bound)
    pred = Prediction(gather_slots(lay, a_full), bound)
    u_nom = -6.0 + 12.0 * torch.rand(B, lay.m, generator=gen, dtype=D)
    return layer, st, view, pred, u_nom, a_full
