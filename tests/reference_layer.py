"""Frozen reference implementation of the CBF safety layer, for the exactness tests only.

``legacy_forward`` is a frozen copy of ``CBFLayer.forward`` as of commit fa02e84 (before the
overhead work and before the CBF maths moved to :mod:`safeplatoon.safety.cbf`): one
``torch.isfinite`` scan per input, eleven gathers, three einsums, ``Q`` and ``G`` expanded to
``(B m, ...)`` copies, its own ``h = s - tau v``, Lie derivatives and ``E_con``. It runs on a
:class:`CBFLayer`'s structure and gains. ``tests/test_safety_layer_fastpath.py`` holds both paths of the
layer to it to the last bit; ``benchmarks/safety_layer.py`` times it as the oldest baseline. It is
an oracle, not an implementation: do not "fix" it to follow a change of the layer.

``random_inputs`` draws the inputs both use.
"""

from __future__ import annotations

import warnings

import torch

from safeplatoon.loop.prediction import Prediction
from safeplatoon.loop.view import CAVView, make_view
from safeplatoon.platoon.simulator import PlatoonState
from safeplatoon.qp import STATUS_OPTIMAL, solve_qp
from safeplatoon.safety import CBFLayer, SafetyOutput

D = torch.float64


def _legacy_check(layer: CBFLayer, u_nom: torch.Tensor, view: CAVView, pred: Prediction) -> None:
    lay, mine = view.layout, layer.layout
    if (lay.n, lay.cavs, lay.ahead, lay.behind) != (mine.n, mine.cavs, mine.ahead, mine.behind):
        raise ValueError("CBFLayer: view layout differs from the layer's")
    B, m, W = view.s.shape
    if u_nom.shape != (B, m):
        raise ValueError(f"CBFLayer: u_nom has shape {tuple(u_nom.shape)}, expected ({B}, {m})")
    if pred.a_hat.shape != (B, m, W) or pred.bound.shape != (B, m):
        raise ValueError("CBFLayer: prediction shapes")
    for name, t in (
        ("u_nom", u_nom), ("view.s", view.s), ("view.v", view.v), ("view.v_prev", view.v_prev),
        ("pred.a_hat", pred.a_hat), ("pred.bound", pred.bound),
    ):
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"CBFLayer: {name} contains NaN or inf")
    if bool((pred.bound < 0).any()):
        raise ValueError("CBFLayer: pred.bound must be >= 0")


def legacy_cbf_terms(
    layer: CBFLayer, u_nom: torch.Tensor, view: CAVView, pred: Prediction
) -> tuple[torch.Tensor, ...]:
    """``(h, dh, h_suf, dh_suf, u_hat)`` as the old ``CBFLayer.cbf_terms`` computed them."""
    st = layer.structure
    dt = layer.dtype
    B, m, _ = view.s.shape
    s, v, vp = view.s.to(dt), view.v.to(dt), view.v_prev.to(dt)
    a_hat = pred.a_hat.to(dt)
    NC, NH = st.NC, st.NH
    ci = st.cav_slot.expand(B, m, NC)
    hi = st.hdv_slot.expand(B, m, NH)
    cav_ok = st.cav_ok.to(dt)
    hdv_ok = st.hdv_ok.to(dt)
    tau = layer.tau
    u_hat = torch.where(st.cav_is_ego, u_nom.to(dt)[..., None], a_hat.gather(2, ci)) * cav_ok
    h_c = (s.gather(2, ci) - tau * v.gather(2, ci)) * cav_ok
    lf_c = (vp.gather(2, ci) - v.gather(2, ci)) * cav_ok
    dh_c = lf_c - tau * u_hat
    h_i = s.gather(2, hi) - tau * v.gather(2, hi)
    lf_i = vp.gather(2, hi) - v.gather(2, hi) - tau * a_hat.gather(2, hi)
    K = st.K.to(dt)
    h_suf = (h_i - torch.einsum("khc,bkc->bkh", K, h_c)) * hdv_ok
    lf_suf = lf_i - torch.einsum("khc,bkc->bkh", K, lf_c)
    sign = -1.0 if layer.cfg.printed_sign else 1.0
    lg_suf = sign * tau * torch.einsum("khc,bkc->bkh", K, u_hat)
    dh_suf = (lf_suf + lg_suf) * hdv_ok
    return h_c, dh_c, h_suf, dh_suf, u_hat


def legacy_forward(
    layer: CBFLayer, u_nom: torch.Tensor, view: CAVView, pred: Prediction,
    e_con: torch.Tensor | None = None,
) -> SafetyOutput:
    """The old ``CBFLayer.forward`` (same arithmetic, same order), on ``layer``'s structure/gains."""
    _legacy_check(layer, u_nom, view, pred)
    st = layer.structure
    dt = layer.dtype
    B, m, _ = view.s.shape
    NC, NH = st.NC, st.NH
    h, dh, h_suf, dh_suf, u_hat = legacy_cbf_terms(layer, u_nom, view, pred)
    cav_ok, hdv_ok = st.cav_ok, st.hdv_ok
    g_cav = layer.gamma_cav[st.cav_id]
    g_hdv = layer.gamma_hdv[st.hdv_id] if NH else torch.zeros(m, 0, dtype=dt)
    up = layer.a_max - u_hat
    lo = u_hat - layer.a_min
    r_cav = dh + g_cav * h
    brake = layer.tau * (layer.a_min - u_hat)
    delta_min = (brake - r_cav).clamp_min(0.0) * cav_ok
    if not st.penalty:
        r_cav = torch.maximum(r_cav, brake)
    if e_con is None:
        if layer.mode == "coop-cp" and NH:
            c1, g = layer.linear_form()  # E_con, paper Eq. (represent error bound), as it was written then
            a1 = c1.abs()
            e_con = pred.bound.to(dt)[..., None] * (a1.sum(-1) + (a1 @ g.abs()).sum(-1)).to(dt)
        else:
            e_con = torch.zeros(B, m, NH, dtype=dt)
    elif e_con.shape != (B, m, NH) or not bool(torch.isfinite(e_con).all()):
        raise ValueError(f"CBFLayer: e_con must be finite with shape ({B}, {m}, {NH})")
    r_hdv = dh_suf + g_hdv * h_suf - e_con.to(dt)
    one = torch.ones((), dtype=dt)
    rhs = torch.cat(
        [torch.where(cav_ok, up, one), torch.where(cav_ok, lo, one),
         torch.where(cav_ok, r_cav, one), torch.where(hdv_ok, r_hdv, one)],
        dim=2,
    ).reshape(B * m, st.nc)
    G = st.G.to(dt).expand(B, m, st.nc, st.nz).reshape(B * m, st.nc, st.nz)
    Q = st.Q.to(dt).expand(B, m, st.nz, st.nz).reshape(B * m, st.nz, st.nz)
    p = torch.zeros(B * m, st.nz, dtype=dt)
    w, info = solve_qp(Q, p, G, rhs, return_info=True)
    w = w.reshape(B, m, st.nz)
    status = info.status.reshape(B, m)
    u_safe = w.gather(2, st.ego_pos.expand(B, m)[..., None])[..., 0]
    u = u_nom + u_safe.to(u_nom.dtype)
    sig = w[..., st.sig0 : st.sig0 + NH]
    slack = (sig.clamp_min(0.0) * hdv_ok).amax(dim=2) if NH else torch.zeros(B, m, dtype=dt)
    if st.penalty:
        delta = (w[..., st.del0 : st.del0 + NC].clamp_min(0.0) * cav_ok).amax(dim=2)
    else:
        delta = delta_min.amax(dim=2)
    delta = delta.detach()
    out = SafetyOutput(u, u_safe, delta > layer.cfg.relax_tol, delta, slack.detach(), status, w)
    n_bad = int((status != STATUS_OPTIMAL).sum())
    if n_bad:
        warnings.warn(f"CBFLayer: {n_bad} of {B * m} safety QPs were not solved to optimality",
                      RuntimeWarning, stacklevel=2)
    return out


def random_inputs(
    layer: CBFLayer, B: int, seed: int, dtype: torch.dtype = D
) -> tuple[torch.Tensor, CAVView, Prediction]:
    """Random gains (set on ``layer``), states, predictions and nominal actions of ``B`` envs.

    Spacings 3-40 m, speeds 5-25 m/s, accelerations -4..4 (predictions) and -6..6 (nominal):
    a mix of inactive, active, relaxed and slack-using QPs."""
    pc_n, lay = layer.layout.n, layer.layout
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        layer.gamma_cav_raw.copy_(-1.0 + 2.5 * torch.rand(lay.m, generator=gen, dtype=D))
        layer.gamma_hdv_raw.copy_(-1.0 + 2.5 * torch.rand(layer.gamma_hdv_raw.shape[0], generator=gen,
                                                          dtype=D))
    s = 3.0 + 37.0 * torch.rand(B, pc_n, generator=gen, dtype=D)
    v = 5.0 + 20.0 * torch.rand(B, pc_n + 1, generator=gen, dtype=D)
    a = -4.0 + 8.0 * torch.rand(B, pc_n + 1, generator=gen, dtype=D)
    view = make_view(lay, PlatoonState(s, v, a, 3), 0.1)
    view = CAVView(lay, view.s.to(dtype), view.v.to(dtype), view.v_prev.to(dtype),
                   view.a_last.to(dtype), view.k, view.dt)
    a_full = -4.0 + 8.0 * torch.rand(B, pc_n + 1, generator=gen, dtype=D)
    a_hat = a_full[:, lay.idx.reshape(-1)].reshape(B, lay.m, lay.W) * lay.mask.to(D)
    bound = 0.5 * torch.rand(B, lay.m, generator=gen, dtype=D)
    if layer.mode != "coop-cp":
        bound = torch.zeros_like(bound)
    u_nom = -6.0 + 12.0 * torch.rand(B, lay.m, generator=gen, dtype=D)
    return u_nom.to(dtype), view, Prediction(a_hat.to(dtype), bound.to(dtype))
