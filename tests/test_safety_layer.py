"""CBF safety layer: Lie derivatives, QP against an independent solve, gradients, config, layouts."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from safeplatoon.config import ConfigError, PlatoonConfig, ScenarioConfig, build_config
from safeplatoon.loop.controllers import CarFollowingController
from safeplatoon.loop.prediction import OraclePredictor, Prediction
from safeplatoon.loop.view import Layout, make_view
from safeplatoon.platoon.scenarios import make_scenario
from safeplatoon.platoon.simulator import PlatoonSimulator, PlatoonState
from safeplatoon.qp import STATUS_MAX_ITER
from safeplatoon.safety import (
    CBFLayer,
    SafeController,
    SafetyConfig,
    e_con,
    share_nominal_actions,
)
from safeplatoon.safety import layer as layer_mod
from safety_support import (
    D,
    gather_slots,
    k_of,
    make_inputs,
    qp_members,
    reference_qp,
    window,
)

LAYOUTS = [
    {},  # paper: n = 7, CAVs {2, 4}, whole-platoon range
    {"n": 9, "cavs": [2, 4, 5, 8], "comm_ahead": 2, "comm_behind": 3},
    {"n": 5, "cavs": [3]},
]


def _independent_h_suf(pc: PlatoonConfig, sc: SafetyConfig, s: torch.Tensor, v: torch.Tensor,
                       j: int, i: int) -> torch.Tensor:
    """h_suf of HDV ``i`` in the QP of CAV ``j`` from the raw state (paper Eq. cbf_reduced)."""
    _, _, S = qp_members(pc, sc, j)
    k = k_of(sc, len(S[i]))
    h = s - pc.tau * v[:, 1:]
    return h[:, i - 1] - sum(k * h[:, c - 1] for c in S[i])


# --------------------------------------------------------------------------- Lie derivatives
@pytest.mark.parametrize("mode", ["coop", "noncoop"])
@pytest.mark.parametrize("pckw", LAYOUTS)
def test_lie_derivatives_match_simulated_differences(mode: str, pckw: dict) -> None:
    """``L_f h + L_g h u`` (CAVs) and ``L_f h_suf + L_g h_suf u`` (HDVs), evaluated by the layer at
    step k with exact predictions, equal ``(h(k+1) - h(k)) / dt`` along a simulated trajectory.

    Why exactly: forward Euler gives ``s_i(k+1) = s_i + dt (v_{i-1} - v_i)`` and
    ``v_i(k+1) = v_i + dt a_i``, so ``h_i(k+1) - h_i(k) = dt (v_{i-1} - v_i - tau a_i)``, which is
    ``dt`` times the Lie derivative at step k with ``a_i`` the applied acceleration; ``h_suf`` is a
    linear combination of ``h``'s, so the same holds for it. Only rounding separates the two
    (velocities stay far above 0, so the velocity floor never acts)."""
    pc = PlatoonConfig(dt=0.01, **pckw)
    sc = SafetyConfig(mode=mode, k_rule="scale")
    layer = CBFLayer(pc, sc)
    B = 3
    sim = PlatoonSimulator(pc, B, seed=1)
    scen = make_scenario(ScenarioConfig(name="sine", magnitude=3.0, period=2.0), pc, B)
    gen = torch.Generator().manual_seed(2)
    lay = layer.layout
    st_ = layer.structure
    worst_cav = worst_hdv = 0.0
    checked_hdv = 0
    for _ in range(150):
        st = sim.state.clone()
        view = make_view(lay, st, pc.dt)
        u = -4.0 + 7.0 * torch.rand(B, lay.m, generator=gen, dtype=D)
        new = sim.step(u, scen)
        assert bool((new.v > 1.0).all())
        pred = Prediction(gather_slots(lay, new.a), torch.zeros(B, lay.m, dtype=D))
        T = layer.cbf_terms(new.a[:, list(pc.cavs)], view, pred)
        fd_h = ((new.s - pc.tau * new.v[:, 1:]) - (st.s - pc.tau * st.v[:, 1:])) / pc.dt
        for kk, j in enumerate(pc.cavs):
            for c in range(st_.NC):
                if st_.cav_ok[kk, c]:
                    veh = int(st_.cav_vehicle[kk, c])
                    worst_cav = max(worst_cav, float((T.dh[:, kk, c] - fd_h[:, veh - 1]).abs().max()))
            for q in range(st_.NH):
                if not st_.hdv_ok[kk, q]:
                    continue
                i = int(st_.hdv_vehicle[kk, q])
                h0 = _independent_h_suf(pc, sc, st.s, st.v, j, i)
                h1 = _independent_h_suf(pc, sc, new.s, new.v, j, i)
                assert torch.allclose(T.h_suf[:, kk, q], h0, atol=1e-12, rtol=0)
                worst_hdv = max(worst_hdv, float((T.dh_suf[:, kk, q] - (h1 - h0) / pc.dt).abs().max()))
                checked_hdv += 1
    assert worst_cav < 1e-9
    assert worst_hdv < 1e-9
    assert checked_hdv > 0 or st_.NH == 0


def test_printed_sign_fails_the_lie_derivative_check() -> None:
    """The paper's printed ``- sum tau k u_j`` does not match the simulated ``dh_suf/dt``."""
    pc = PlatoonConfig(dt=0.01)
    layer = CBFLayer(pc, SafetyConfig(mode="coop", printed_sign=True))
    sim = PlatoonSimulator(pc, 1)
    scen = make_scenario(ScenarioConfig(name="brake", magnitude=0.0), pc, 1)
    st = sim.state.clone()
    u = torch.tensor([[2.0, 3.0]], dtype=D)
    new = sim.step(u, scen)
    pred = Prediction(gather_slots(layer.layout, new.a), torch.zeros(1, 2, dtype=D))
    T = layer.cbf_terms(u, make_view(layer.layout, st, pc.dt), pred)
    # QP of CAV 2, HDV 3 (S = {2}): true dh_suf/dt = + tau k u_2 = 0.24 at equilibrium
    q = int((layer.structure.hdv_vehicle[0] == 3).nonzero()[0, 0])
    hsuf = lambda s_, v_: (s_[:, 2] - 0.3 * v_[:, 3]) - 0.4 * (s_[:, 1] - 0.3 * v_[:, 2])  # noqa: E731
    fd = (hsuf(new.s, new.v) - hsuf(st.s, st.v)) / pc.dt
    assert abs(float(fd[0]) - 0.3 * 0.4 * 2.0) < 1e-9
    assert abs(float(T.dh_suf[0, 0, q]) - float(fd[0])) > 0.4


# --------------------------------------------------------------------------- QP vs independent
@pytest.mark.parametrize(
    ("mode", "relaxation", "pckw"),
    [("coop", "exact", LAYOUTS[0]), ("noncoop", "exact", LAYOUTS[0]), ("coop-cp", "exact", LAYOUTS[0]),
     ("coop", "penalty", LAYOUTS[0]), ("coop", "exact", LAYOUTS[1]), ("noncoop", "exact", LAYOUTS[1]),
     ("coop-cp", "exact", LAYOUTS[2])],
)
def test_layer_matches_independent_qp(mode: str, relaxation: str, pckw: dict) -> None:
    """Random states, predictions, nominal actions and gains: the layer's ``u_safe``, slacks and
    relaxations equal a loop-built scipy solve of the paper's QP (incl. relaxed instances)."""
    pc = PlatoonConfig(**pckw)
    sc = SafetyConfig(mode=mode, relaxation=relaxation, k_rule="scale")
    B = 8
    layer, st, view, pred, u_nom, a_full = make_inputs(pc, sc, B, seed=len(pc.cavs) + len(mode))
    with torch.no_grad():
        out = layer(u_nom, view, pred)
    assert bool((out.qp_status == 0).all())
    g_cav, g_hdv = layer.gamma_cav.detach().numpy(), layer.gamma_hdv.detach().numpy()
    stc = layer.structure
    n_relaxed = 0
    for b in range(B):
        for kk, j in enumerate(pc.cavs):
            ref = reference_qp(pc, sc, st, a_full.numpy(), u_nom.numpy(), g_cav, g_hdv,
                               float(pred.bound[b, kk]), b, j)
            assert abs(ref["u_safe"] - float(out.u_safe[b, kk])) < 1e-7
            assert abs(float(out.u[b, kk]) - float(u_nom[b, kk]) - ref["u_safe"]) < 1e-6
            sig = out.w[b, kk, stc.sig0 : stc.sig0 + stc.NH][stc.hdv_ok[kk]].numpy()
            np.testing.assert_allclose(sig, ref["sigma"], atol=1e-7)
            assert abs(float(out.slack[b, kk]) - max([0.0, *ref["sigma"]])) < 1e-7
            assert abs(float(out.delta[b, kk]) - max([0.0, *ref["delta"]])) < 1e-7
            n_relaxed += bool(out.relaxed[b, kk])
            assert bool(out.relaxed[b, kk]) == (max([0.0, *ref["delta"]]) > sc.relax_tol)
    assert n_relaxed > 0  # the random batch exercises the relaxation too


def test_e_con_formula_closed_form() -> None:
    """Paper Eq. (represent error bound) for h_suf = h_i - k sum_j h_j over x = [s_1, v_1, ...]:
    ``|c1|'1 = 1 + tau + |S| k (1 + tau)``, ``|c1|'|B|1 = |S| k tau``; and ``c1' x = h_suf``."""
    pc = PlatoonConfig()
    layer = CBFLayer(pc, SafetyConfig(mode="coop-cp"))
    c1, g = layer.linear_form()
    C = torch.tensor([[0.7, 0.2]], dtype=D)
    E = e_con(C, c1, g)
    st = layer.structure
    for kk in range(2):
        for q in range(st.NH):
            if st.hdv_ok[kk, q]:
                nS = int((st.K[kk, q] > 0).sum())
                want = float(C[0, kk]) * (1 + 0.3 + nS * 0.4 * 1.3 + nS * 0.4 * 0.3)
                assert abs(float(E[0, kk, q]) - want) < 1e-12
    # HDV 5 in CAV 4's QP: S = {2, 4} -> 2.58 C
    q5 = int((st.hdv_vehicle[1] == 5).nonzero()[0, 0])
    assert abs(float(E[0, 1, q5]) - 2.58 * 0.2) < 1e-12
    gen = torch.Generator().manual_seed(0)
    state = PlatoonState(10 + 20 * torch.rand(4, 7, generator=gen, dtype=D),
                         5 + 20 * torch.rand(4, 8, generator=gen, dtype=D), torch.zeros(4, 8, dtype=D), 0)
    view = make_view(layer.layout, state, pc.dt)
    x = torch.stack([state.s, state.v[:, 1:]], dim=2).reshape(4, 14)
    T = layer.cbf_terms(torch.zeros(4, 2, dtype=D), view, Prediction(torch.zeros(4, 2, 13, dtype=D),
                                                                      torch.zeros(4, 2, dtype=D)))
    assert torch.allclose(torch.einsum("khx,bx->bkh", c1, x), T.h_suf, atol=1e-12)


def test_conformal_margin_tightens_hdv_constraints_only() -> None:
    """coop-cp with bound 0 equals coop; a positive bound only raises the HDV right-hand sides."""
    pc = PlatoonConfig()
    lay_cp, _, view, pred, u_nom, _ = make_inputs(pc, SafetyConfig(mode="coop-cp"), 6, 3)
    lay_c = CBFLayer(pc, SafetyConfig(mode="coop"))
    lay_c.load_state_dict(lay_cp.state_dict())
    zero = Prediction(pred.a_hat, torch.zeros_like(pred.bound))
    assert torch.allclose(lay_cp(u_nom, view, zero).u, lay_c(u_nom, view, zero).u, atol=1e-12)
    E = e_con(pred.bound, *lay_cp.linear_form())
    assert torch.allclose(lay_cp(u_nom, view, pred).u, lay_c(u_nom, view, zero, e_con=E).u, atol=1e-12)
    assert not torch.allclose(lay_cp(u_nom, view, pred).w, lay_c(u_nom, view, zero).w)


# --------------------------------------------------------------------------- gradients
@pytest.mark.parametrize(("mode", "s5"), [("coop", 7.5), ("noncoop", 7.0)])
def test_gradcheck_u_wrt_u_nom_and_gains(mode: str, s5: float) -> None:
    """Finite differences of ``u`` w.r.t. ``u_nom`` and both raw gains agree with the QP's KKT
    backward, at a state where HDV 5 closes in on CAV 4 (its constraint active with slack, the
    CAVs' corrections strictly inside the actuator bounds)."""
    pc = PlatoonConfig()
    layer = CBFLayer(pc, SafetyConfig(mode=mode))
    s = torch.tensor([[20.0, 8.0, 20.0, 9.0, s5, 20.0, 20.0]], dtype=D)
    v = torch.tensor([[15.0, 15.0, 15.5, 15.0, 15.5, 16.0, 15.0, 15.0]], dtype=D)
    view = make_view(layer.layout, PlatoonState(s, v, torch.zeros_like(v), 0), pc.dt)
    a_full = torch.tensor([[0.0, 0.1, 0.5, 0.2, 0.4, 2.5, 0.3, 0.0]], dtype=D)
    pred = Prediction(gather_slots(layer.layout, a_full), torch.zeros(1, 2, dtype=D))
    u0 = torch.tensor([[1.0, 1.5]], dtype=D)
    with torch.no_grad():
        out = layer(u0, view, pred)
    assert float(out.u_safe[0, 1]) > 1e-3 and float(out.slack.max()) > 1e-3
    assert float(out.u.abs().max()) < pc.a_max - 0.1

    def f(u_nom: torch.Tensor, gc: torch.Tensor, gh: torch.Tensor) -> torch.Tensor:
        params = {"gamma_cav_raw": gc, "gamma_hdv_raw": gh}
        return torch.func.functional_call(layer, params, (u_nom, view, pred)).u

    args = (u0.clone().requires_grad_(), layer.gamma_cav_raw.detach().clone().requires_grad_(),
            layer.gamma_hdv_raw.detach().clone().requires_grad_())
    assert torch.autograd.gradcheck(f, args, eps=1e-6, atol=1e-6, rtol=1e-5)
    jac = torch.autograd.functional.jacobian(f, args)
    assert float(jac[1].abs().sum() + jac[2].abs().sum()) > 1e-3  # the gains do reach u


def test_output_is_a_pure_function_of_inputs() -> None:
    """Same inputs, same outputs; a flattened batch (time x envs) equals the per-row calls."""
    pc = PlatoonConfig(n=9, cavs=[2, 4, 5, 8], comm_ahead=2, comm_behind=3)
    layer, _, view, pred, u_nom, _ = make_inputs(pc, SafetyConfig(mode="coop", k_rule="scale"), 5, 7)
    a = layer(u_nom, view, pred)
    b = layer(u_nom, view, pred)
    assert torch.equal(a.u, b.u)
    for r in range(5):
        sl = slice(r, r + 1)
        v1 = type(view)(view.layout, view.s[sl], view.v[sl], view.v_prev[sl], view.a_last[sl], view.k,
                        view.dt)
        o = layer(u_nom[sl], v1, Prediction(pred.a_hat[sl], pred.bound[sl]))
        assert torch.allclose(o.u, a.u[sl], atol=1e-12)


# --------------------------------------------------------------------------- relaxation
def test_relaxation_brakes_fully_and_is_counted() -> None:
    """Preceding vehicle far slower and close: even a_min violates the CAV constraint; the layer
    brakes at a_min, reports the closed-form relaxation, and the controller counts the step."""
    pc = PlatoonConfig()
    sc = SafetyConfig(mode="coop")
    layer = CBFLayer(pc, sc)
    s = torch.full((2, 7), 20.0, dtype=D)
    v = torch.full((2, 8), 15.0, dtype=D)
    s[0, 1], v[0, 1] = 5.0, 5.0  # CAV 2: h = 0.5, v_1 - v_2 = -10
    view = make_view(layer.layout, PlatoonState(s, v, torch.zeros_like(v), 0), pc.dt)
    pred = Prediction(torch.zeros(2, 2, 13, dtype=D), torch.zeros(2, 2, dtype=D))
    with torch.no_grad():
        out = layer(torch.zeros(2, 2, dtype=D), view, pred)
    assert abs(float(out.u[0, 0]) - pc.a_min) < 1e-9
    # delta = tau a_min - (v_1 - v_2) - gamma h = -1.5 + 10 - 0.5
    assert abs(float(out.delta[0, 0]) - 8.0) < 1e-9
    assert bool(out.relaxed[0, 0]) and bool(out.relaxed[0, 1])  # CAV 4's QP holds CAV 2's constraint
    assert not bool(out.relaxed[1].any())
    ctrl = SafeController(_Const(torch.zeros(2, 2, dtype=D)), layer)
    ctrl.reset(2)
    ctrl.act(view)
    ctrl.act(view)
    stt = ctrl.stats()
    assert stt["relaxed_steps"].tolist() == [2, 0]
    assert stt["interventions"].tolist() == [2, 0]
    assert stt["qp_failures"].tolist() == [0, 0]


def test_penalty_relaxation_is_soft_but_always_feasible() -> None:
    """relaxation='penalty': finite and optimal everywhere, but an active CAV constraint that could
    be met leaks ``delta = lambda / (2 relax_weight) = -u_safe / (tau relax_weight) > 0`` (why
    'exact' is the default). CAV 2 with ``h = 1`` at equal speeds and ``u_nom = 5``: the exact layer
    gives ``u = gamma h / tau = 3.333``, delta 0."""
    pc = PlatoonConfig()
    s = torch.full((1, 7), 20.0, dtype=D)
    v = torch.full((1, 8), 15.0, dtype=D)
    s[0, 1] = 1.0 + pc.tau * 15.0
    view = make_view(Layout.from_config(pc), PlatoonState(s, v, torch.zeros_like(v), 0), pc.dt)
    pred = Prediction(torch.zeros(1, 2, 13, dtype=D), torch.zeros(1, 2, dtype=D))
    u_nom = torch.tensor([[5.0, 0.0]], dtype=D)
    with torch.no_grad():
        oe = CBFLayer(pc, SafetyConfig(mode="coop"))(u_nom, view, pred)
        op = CBFLayer(pc, SafetyConfig(mode="coop", relaxation="penalty"))(u_nom, view, pred)
    assert abs(float(oe.u[0, 0]) - 1.0 / 0.3) < 1e-9 and float(oe.delta[0, 0]) == 0.0
    assert not bool(oe.relaxed.any())
    u_safe = float(op.u_safe[0, 0])
    assert -1.7 < u_safe < -1.6
    assert abs(float(op.delta[0, 0]) + u_safe / (pc.tau * 1e4)) < 1e-9
    assert bool(op.relaxed[0, 0]) and bool((op.qp_status == 0).all())


class _Const:
    name = "const"

    def __init__(self, u: torch.Tensor) -> None:
        self.u = u

    def reset(self, batch_size: int) -> None: ...

    def act(self, view: object) -> torch.Tensor:
        return self.u

    def stats(self) -> dict[str, torch.Tensor]:
        return {}


def test_non_optimal_status_is_surfaced(monkeypatch: pytest.MonkeyPatch) -> None:
    """A solver status other than optimal is warned about, counted in stats and raised in debug."""
    real = layer_mod.solve_qp

    def fake(*args: object, **kw: object) -> object:
        w, info = real(*args, **kw)
        status = info.status.clone()
        status[1] = STATUS_MAX_ITER
        return w, info._replace(status=status)

    monkeypatch.setattr(layer_mod, "solve_qp", fake)
    pc = PlatoonConfig()
    layer, _, view, pred, u_nom, _ = make_inputs(pc, SafetyConfig(mode="coop"), 2, 0)
    with pytest.warns(RuntimeWarning, match="not solved to optimality"):
        out = layer(u_nom, view, pred)
    assert out.qp_failures.tolist() == [[False, True], [False, False]]
    ctrl = SafeController(_Const(u_nom), layer)
    ctrl.reset(2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        ctrl.act(view)
    assert ctrl.stats()["qp_failures"].tolist() == [1, 0]
    layer.debug = True
    with pytest.raises(RuntimeError, match="not solved"):
        layer(u_nom, view, pred)


def test_inputs_are_validated() -> None:
    pc = PlatoonConfig()
    layer, _, view, pred, u_nom, _ = make_inputs(pc, SafetyConfig(mode="coop"), 2, 0)
    bad = u_nom.clone()
    bad[0, 1] = math.nan
    with pytest.raises(ValueError, match="u_nom contains NaN"):
        layer(bad, view, pred)
    with pytest.raises(ValueError, match="u_nom has shape"):
        layer(u_nom[:, :1], view, pred)
    a = pred.a_hat.clone()
    a[1, 0, 3] = math.inf
    with pytest.raises(ValueError, match=r"pred\.a_hat contains NaN or inf"):
        layer(u_nom, view, Prediction(a, pred.bound))
    other = make_view(Layout.from_config(PlatoonConfig(cavs=[2, 5])), PlatoonSimulator(pc, 2).state, 0.1)
    with pytest.raises(ValueError, match="differs from the layer"):
        layer(u_nom, other, pred)


# --------------------------------------------------------------------------- config and layouts
def test_safety_config_validation_one_line() -> None:
    assert build_config({}).safety.mode == "none"
    with pytest.raises(ConfigError, match=r"^field 'safety.mode': got 'fast'; allowed values"):
        build_config({"safety": {"mode": "fast"}})
    with pytest.raises(ConfigError, match=r"^field 'safety.bogus': unknown field$"):
        build_config({"safety": {"bogus": 1}})
    with pytest.raises(ConfigError, match=r"^field 'safety.k_cap'"):
        build_config({"safety": {"k_cap": 1.5}})


def test_gains_are_softplus_initialised() -> None:
    layer = CBFLayer(PlatoonConfig(), SafetyConfig(mode="coop", gamma_cav_init=0.3, gamma_hdv_init=2.0))
    assert torch.allclose(layer.gamma_cav, torch.full((2,), 0.3, dtype=D), atol=1e-12)
    assert torch.allclose(layer.gamma_hdv, torch.full((5,), 2.0, dtype=D), atol=1e-12)
    assert layer.hdv_vehicles == (1, 3, 5, 6, 7)
    assert {n for n, _ in layer.named_parameters()} == {"gamma_cav_raw", "gamma_hdv_raw"}


def test_layout_rule_refuse_and_scale() -> None:
    """Three CAVs ahead of an HDV with k = 0.4 (k |S_i| = 1.2): refused with the layout named, or
    scaled to k_i = min(k, k_cap / |S_i|)."""
    pc = PlatoonConfig(n=7, cavs=[1, 2, 3])
    with pytest.raises(ConfigError, match=r"k \|S_i\| = 0.4 x 3 = 1.2 >= 1 .*cavs=\[1, 2, 3\]"):
        CBFLayer(pc, SafetyConfig(mode="coop"))
    CBFLayer(pc, SafetyConfig(mode="noncoop"))  # |S_i| = 1 there: accepted
    layer = CBFLayer(pc, SafetyConfig(mode="coop", k_rule="scale", k_cap=0.8))
    K = layer.structure.K
    nS = (K > 0).sum(-1)
    assert torch.allclose(K.sum(-1)[nS == 3], torch.full_like(K.sum(-1)[nS == 3], 0.8))
    assert torch.allclose(K.sum(-1)[nS == 2], torch.full_like(K.sum(-1)[nS == 2], 0.8))
    assert torch.allclose(K.sum(-1)[nS == 1], torch.full_like(K.sum(-1)[nS == 1], 0.4))
    with pytest.raises(ConfigError, match="noncoop"):
        CBFLayer(PlatoonConfig(), SafetyConfig(mode="noncoop", k=1.0))


def test_structure_members_match_spec() -> None:
    """Members of each QP (CAVs, HDVs behind, S_i) against a direct reading of SPEC 4 / 6."""
    for pckw in LAYOUTS:
        pc = PlatoonConfig(**pckw)
        for mode in ("coop", "noncoop"):
            sc = SafetyConfig(mode=mode, k_rule="scale")
            st = CBFLayer(pc, sc).structure
            for kk, j in enumerate(pc.cavs):
                cavs, hdvs, S = qp_members(pc, sc, j)
                assert st.cav_vehicle[kk][st.cav_ok[kk]].tolist() == cavs
                assert st.hdv_vehicle[kk][st.hdv_ok[kk]].tolist() == hdvs
                for q, i in enumerate(hdvs):
                    got = [int(st.cav_vehicle[kk, c]) for c in range(st.NC) if st.K[kk, q, c] > 0]
                    assert got == S[i]
                lo, hi = window(pc, j)
                assert all(lo <= c <= hi for c in cavs)


def test_m1_coop_equals_noncoop_with_one_cav() -> None:
    """m = 1: cooperation degenerates, both modes build the same QP and give the same action."""
    pc = PlatoonConfig(n=5, cavs=[3])
    lc, _, view, pred, u_nom, _ = make_inputs(pc, SafetyConfig(mode="coop"), 6, 5)
    ln = CBFLayer(pc, SafetyConfig(mode="noncoop"))
    ln.load_state_dict(lc.state_dict())
    assert torch.allclose(lc(u_nom, view, pred).u, ln(u_nom, view, pred).u, atol=1e-12)


@pytest.mark.parametrize("seed", range(6))
def test_random_layouts_build_and_run_without_nan(seed: int) -> None:
    """Any n in 2..12, random CAV set (m = 1 included), random range: every mode builds (scale
    rule) and runs 40 steps of M1 behind it with optimal QPs and finite actions."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 13))
    m = 1 if seed < 2 else int(rng.integers(1, n + 1))
    cavs = sorted(rng.choice(np.arange(1, n + 1), size=m, replace=False).tolist())
    ahead = None if seed % 3 == 0 else int(rng.integers(0, n))
    behind = None if seed % 3 == 0 else int(rng.integers(0, n))
    pc = PlatoonConfig(n=n, cavs=cavs, comm_ahead=ahead, comm_behind=behind)
    B = 3
    scen_cfg = ScenarioConfig(name="brake", magnitude=4.0, duration=1.5, start=0.5)
    for mode in ("noncoop", "coop", "coop-cp"):
        sim = PlatoonSimulator(pc, B, seed=seed)
        scen = make_scenario(scen_cfg, pc, B)
        layer = CBFLayer(pc, SafetyConfig(mode=mode, k_rule="scale"), debug=True)
        ctrl = SafeController(CarFollowingController(pc), layer, OraclePredictor(sim, scen))
        ctrl.reset(B)
        for _ in range(40):
            u = ctrl.act(make_view(layer.layout, sim.state, pc.dt))
            assert bool(torch.isfinite(u).all())
            sim.step(u, scen)
        assert int(ctrl.stats()["qp_failures"].sum()) == 0
        assert bool(torch.isfinite(sim.state.s).all())


def test_share_nominal_actions_fills_cav_slots() -> None:
    lay = Layout.from_config(PlatoonConfig())
    pred = Prediction(torch.full((1, 2, 13), 9.0, dtype=D), torch.zeros(1, 2, dtype=D))
    out = share_nominal_actions(pred, torch.tensor([[1.0, -2.0]], dtype=D), lay)
    # CAV 2 (number 0) sees CAV 4 two slots behind itself, CAV 4 sees CAV 2 two slots ahead
    e = lay.ego_slot
    assert float(out.a_hat[0, 0, e + 2]) == -2.0 and float(out.a_hat[0, 1, e - 2]) == 1.0
    assert float(out.a_hat[0, 0, e + 1]) == 9.0  # HDV slots kept
