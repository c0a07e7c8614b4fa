"""Static structure of the per-CAV safety QPs (paper Eq. control optimization), built once per
layout and mode: which window slots enter the QP of each CAV, the sets ``S_i``, the gains ``k_i``,
the constraint matrix ``G`` and the quadratic cost ``Q``.

QP of CAV ``j_k`` (row ``k`` of every tensor here), padded to common sizes ``NC`` (CAVs per QP)
and ``NH`` (HDVs per QP) over all CAVs of the layout::

    w = [u_safe_c (c < NC) | sigma_h (h < NH) | delta_c (c < NC, relaxation="penalty" only)]
    rows: u_safe_c <= a_max - u_hat_c                      (NC, actuator upper bound)
          -u_safe_c <= u_hat_c - a_min                     (NC, actuator lower bound)
          tau u_safe_c [- delta_c] <= rhs_cav_c            (NC, CAV constraint: -L_g h_c = tau)
          -s tau sum_c K_hc u_safe_c - sigma_h <= rhs_hdv_h (NH, HDV constraint; s = +1, or -1
                                                            for the paper's printed sign)

The coefficients are the Lie derivatives of :mod:`.cbf` (``-L_g h_j`` of the paper's CAV barrier,
``-L_g h_suf``); a CAV barrier with another ``L_g h_j`` has the CAV rows of ``G`` set per QP by the
layer.

Padded variables get ``Q = 1`` and appear in no row; padded rows are ``0'w <= 1`` (the right-hand
side is set by the layer). Only the right-hand sides depend on the state, the nominal action
and the gains, so ``G`` and ``Q`` are constants of the layout.

Modes: ``coop`` / ``coop-cp`` -- every CAV in the ego's window, every HDV behind the ego in the
window, ``S_i`` = CAVs of the window ahead of ``i``. ``noncoop`` (SPEC 4, M3) -- the ego only, the
HDVs directly behind it up to the next CAV (within the window), ``S_i = {ego}``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..config import ConfigError
from ..loop.view import KIND_CAV, KIND_HDV, Layout
from . import cbf


@dataclass(frozen=True)
class QPStructure:
    """Index tensors and constant matrices of the ``m`` QPs of one layout (see module doc)."""

    layout: Layout
    mode: str
    NC: int
    NH: int
    penalty: bool  # delta_c are QP variables (relaxation = "penalty")
    cav_slot: Tensor  # (m, NC) long, window slot of each QP CAV (0 where padded)
    cav_ok: Tensor  # (m, NC) bool
    cav_id: Tensor  # (m, NC) long, CAV number 0..m-1 (gamma_cav index; 0 where padded)
    cav_is_ego: Tensor  # (m, NC) bool
    ego_pos: Tensor  # (m,) long, position of the ego in its QP's CAV list
    hdv_slot: Tensor  # (m, NH) long
    hdv_ok: Tensor  # (m, NH) bool
    hdv_id: Tensor  # (m, NH) long, HDV number (gamma_hdv index; 0 where padded)
    hdv_vehicle: Tensor  # (m, NH) long, vehicle index i (0 where padded)
    cav_vehicle: Tensor  # (m, NC) long, vehicle index j (0 where padded)
    K: Tensor  # (m, NH, NC) float64, k_i for j in S_i, else 0
    G: Tensor  # (m, nc, nz) float64
    Q: Tensor  # (m, nz, nz) float64, diagonal
    hdv_vehicles: tuple[int, ...]  # vehicle index of every gamma_hdv entry

    @property
    def m(self) -> int:
        return self.layout.m

    @property
    def nz(self) -> int:
        return self.G.shape[2]

    @property
    def nc(self) -> int:
        return self.G.shape[1]

    # offsets of the variable and row blocks
    @property
    def sig0(self) -> int:
        return self.NC

    @property
    def del0(self) -> int:
        return self.NC + self.NH

    def row(self, block: str) -> int:
        return {"up": 0, "lo": self.NC, "cav": 2 * self.NC, "hdv": 3 * self.NC}[block]


def _members(layout: Layout, k: int, mode: str) -> tuple[list[int], list[int]]:
    """Window slots of the CAVs and of the HDVs in the QP of CAV number ``k``."""
    ego = layout.ego_slot
    mask, kind = layout.mask[k].tolist(), layout.kind[k].tolist()
    if mode == "noncoop":
        hdv: list[int] = []
        for slot in range(ego + 1, layout.W):
            if not mask[slot] or kind[slot] != KIND_HDV:
                break  # the next CAV (or the end of the window) closes the ego's group
            hdv.append(slot)
        return [ego], hdv
    cav = [sl for sl in range(layout.W) if mask[sl] and kind[sl] == KIND_CAV]
    hdv = [sl for sl in range(ego + 1, layout.W) if mask[sl] and kind[sl] == KIND_HDV]
    return cav, hdv


def build_structure(
    layout: Layout,
    mode: str,
    *,
    tau: float,
    k: float,
    k_rule: str,
    k_cap: float,
    slack_weight: float,
    relax_weight: float,
    penalty: bool,
    printed_sign: bool = False,
) -> QPStructure:
    """Build the QP structure; refuse (``k_rule="refuse"``) or scale a layout with ``k |S_i| >= 1``."""
    if mode not in ("noncoop", "coop", "coop-cp"):
        raise ValueError(f"build_structure: mode {mode!r} has no QP")
    m = layout.m
    members = [_members(layout, kk, mode) for kk in range(m)]
    NC = max(len(c) for c, _ in members)
    NH = max(len(h) for _, h in members)
    idx = layout.idx
    cav_number = {veh: num for num, veh in enumerate(layout.cavs)}
    hdv_vehicles = tuple(i for i in range(1, layout.n + 1) if i not in cav_number)
    hdv_number = {veh: num for num, veh in enumerate(hdv_vehicles)}

    cav_slot = torch.zeros(m, NC, dtype=torch.long)
    cav_ok = torch.zeros(m, NC, dtype=torch.bool)
    cav_id = torch.zeros(m, NC, dtype=torch.long)
    cav_vehicle = torch.zeros(m, NC, dtype=torch.long)
    hdv_slot = torch.zeros(m, NH, dtype=torch.long)
    hdv_ok = torch.zeros(m, NH, dtype=torch.bool)
    hdv_id = torch.zeros(m, NH, dtype=torch.long)
    hdv_vehicle = torch.zeros(m, NH, dtype=torch.long)
    ego_pos = torch.zeros(m, dtype=torch.long)
    K = torch.zeros(m, NH, NC, dtype=torch.float64)
    for kk, (cavs, hdvs) in enumerate(members):
        for c, sl in enumerate(cavs):
            veh = int(idx[kk, sl])
            cav_slot[kk, c], cav_ok[kk, c] = sl, True
            cav_id[kk, c], cav_vehicle[kk, c] = cav_number[veh], veh
            if sl == layout.ego_slot:
                ego_pos[kk] = c
        for h, sl in enumerate(hdvs):
            veh = int(idx[kk, sl])
            hdv_slot[kk, h], hdv_ok[kk, h] = sl, True
            hdv_id[kk, h], hdv_vehicle[kk, h] = hdv_number[veh], veh
            S = [c for c, csl in enumerate(cavs) if int(idx[kk, csl]) < veh]  # CAVs ahead of i
            if k * len(S) >= 1.0:
                if k_rule == "refuse":
                    raise ConfigError(
                        f"field 'safety.k': k |S_i| = {k:g} x {len(S)} = {k * len(S):g} >= 1 for HDV "
                        f"{veh} in the QP of CAV {layout.cavs[kk]} (n={layout.n}, cavs="
                        f"{list(layout.cavs)}, mode {mode}): h_suf = h*(1 - k |S_i|) starts unsafe; "
                        f"use k < {1.0 / len(S):.4g} or safety.k_rule = 'scale'"
                    )
            k_i = min(k, k_cap / len(S)) if k_rule == "scale" else k
            for c in S:
                K[kk, h, c] = k_i

    penalty_vars = NC if penalty else 0
    nz = 2 * NC + NH if penalty else NC + NH
    nc = 3 * NC + NH
    lg_gain = cbf.lg_suf_gain(tau, printed_sign)  # L_g h_suf u = lg_gain sum_c K_hc u_c
    neg_lg_cav = -cbf.lg_cav(tau)  # -L_g h_j of the paper's CAV barrier, tau
    G = torch.zeros(m, nc, nz, dtype=torch.float64)
    qdiag = torch.ones(m, nz, dtype=torch.float64)
    for kk in range(m):
        for c in range(NC):
            if not cav_ok[kk, c]:
                continue
            G[kk, c, c] = 1.0
            G[kk, NC + c, c] = -1.0
            G[kk, 2 * NC + c, c] = neg_lg_cav
            qdiag[kk, c] = 2.0
            if penalty_vars:
                G[kk, 2 * NC + c, NC + NH + c] = -1.0
                qdiag[kk, NC + NH + c] = 2.0 * relax_weight
        for h in range(NH):
            if not hdv_ok[kk, h]:
                continue
            G[kk, 3 * NC + h, :NC] = -lg_gain * K[kk, h]
            G[kk, 3 * NC + h, NC + h] = -1.0
            qdiag[kk, NC + h] = 2.0 * slack_weight
    Q = torch.diag_embed(qdiag)
    return QPStructure(
        layout, mode, NC, NH, penalty, cav_slot, cav_ok, cav_id, cav_ok & (cav_slot == layout.ego_slot),
        ego_pos, hdv_slot, hdv_ok, hdv_id, hdv_vehicle, cav_vehicle, K, G, Q, hdv_vehicles,
    )


def linear_form(st: QPStructure, tau: float) -> tuple[Tensor, Tensor]:
    """Linear form of every HDV candidate (paper Eq. before Eq. original CBF): ``h_suf = c1' x``
    with ``x = [s_1, v_1, ..., s_n, v_n]`` (``c2 = 0``), and the input matrix ``g = B``. The
    coefficients of ``h_i = s_i - tau v_i`` are read off :func:`.cbf.h` itself (it is linear).

    Returns ``c1 (m, NH, 2n)`` (zero rows where padded) and ``g (2n, m)`` with
    ``g[2 i_l - 1, l] = 1`` (0-based row of ``v_{i_l}``; paper: ``B = [e^{2 i_1}, ..., e^{2 i_m}]``).
    """
    lay = st.layout
    n, m = lay.n, lay.m
    c_s, c_v = cbf.h(1.0, 0.0, tau), cbf.h(0.0, 1.0, tau)  # dh/ds = 1, dh/dv = -tau
    c1 = torch.zeros(m, st.NH, 2 * n, dtype=torch.float64)
    for kk in range(m):
        for h in range(st.NH):
            if not st.hdv_ok[kk, h]:
                continue
            i = int(st.hdv_vehicle[kk, h])
            c1[kk, h, 2 * (i - 1)] += c_s
            c1[kk, h, 2 * (i - 1) + 1] += c_v
            for c in range(st.NC):
                kij = float(st.K[kk, h, c])
                if kij != 0.0:
                    j = int(st.cav_vehicle[kk, c])
                    c1[kk, h, 2 * (j - 1)] -= kij * c_s
                    c1[kk, h, 2 * (j - 1) + 1] -= kij * c_v
    g = torch.zeros(2 * n, m, dtype=torch.float64)
    for col, veh in enumerate(lay.cavs):
        g[2 * (veh - 1) + 1, col] = 1.0
    return c1, g
