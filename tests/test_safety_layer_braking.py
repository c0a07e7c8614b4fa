"""The braking barrier behind the layer (``safety.cav_barrier = "braking"``), tested at the LAYER level.

The row maths is tested in ``tests/test_safety_barriers.py``; here the layer as a rollout uses it:

* property (hypothesis): any layout and communication range, any state inside the braking-aware
  safe set (``h_B,j >= 0`` for every CAV, velocities down to the floor 0), any head / HDV
  acceleration within ``[-lead_brake, a_max]``, arbitrary nominal actions, predictions and gains
  (beyond ``1 / dt`` too): the layer's QPs are all optimal with no relaxation, and after the real
  simulator step every CAV is still inside the set and has the paper's ``h >= 0``;
* counter-test: at states of that set the paper's barrier needs the relaxation;
* both paths (tensor, fused numba) give the same numbers and gradients to the last bit;
* the gains are capped at ``1 / dt`` for the braking barrier only; the gradient through the QP
  (w.r.t. ``u_nom`` and both gains) agrees with finite differences.
"""

from __future__ import annotations

import contextlib

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from torch import Tensor

from reference_layer import random_inputs
from safeplatoon.config import PlatoonConfig, build_config
from safeplatoon.loop.prediction import OraclePredictor, Prediction
from safeplatoon.loop.view import KIND_CAV, make_view
from safeplatoon.platoon.scenarios import HeadCommand
from safeplatoon.platoon.simulator import PlatoonSimulator, PlatoonState
from safeplatoon.safety import CBFLayer, SafetyConfig
from safeplatoon.safety.barriers import BrakingBarrier, braking_h, braking_spacing
from safety_support import D, gather_slots, set_gains

LAYOUTS = [{}, {"n": 9, "cavs": [2, 4, 5, 8], "comm_ahead": 2, "comm_behind": 3}]
TOL = 1e-9  # m: rounding of "h >= 0" (the layer's relax_tol is 1e-6 m/s)


class _Ahead:
    """The head applies ``a0``; follower ``veh`` (an HDV, or 0 for none) applies ``a_veh``."""

    def __init__(self, a0: float, veh: int, a_veh: float) -> None:
        self.a0, self.veh, self.a_veh = a0, veh, a_veh

    def head(self, k: int, v0: Tensor) -> HeadCommand:
        return HeadCommand("accel", torch.full_like(v0, self.a0))

    def override(self, k: int, v: Tensor) -> tuple[int, Tensor, Tensor] | None:
        if self.veh == 0:
            return None
        B = v.shape[0]
        return self.veh, torch.ones(B, dtype=torch.bool), torch.full((B,), self.a_veh, dtype=v.dtype)


def _speeds(lo: float, hi: float) -> st.SearchStrategy[float]:
    # the floor (0) and speeds below |a_min| dt (the ego stops within the step) drawn often
    return st.one_of(st.just(0.0), st.floats(0.0, 0.5), st.floats(lo, hi, allow_nan=False))


@st.composite
def _case(draw: st.DrawFn) -> dict:
    n = draw(st.integers(2, 8))
    cavs = sorted(draw(st.sets(st.integers(1, n), min_size=1, max_size=n)))
    m, nh = len(cavs), n - len(cavs)
    fl = lambda lo, hi: st.floats(lo, hi, allow_nan=False, allow_infinity=False)  # noqa: E731
    lead_brake = draw(st.one_of(st.none(), fl(1.0, 10.0)))
    b_l = 5.0 if lead_brake is None else lead_brake
    return {
        "n": n, "cavs": cavs,
        "ahead": draw(st.one_of(st.none(), st.integers(0, n - 1))),
        "behind": draw(st.one_of(st.none(), st.integers(0, n - 1))),
        "mode": draw(st.sampled_from(["noncoop", "coop", "coop-cp"])),
        "lead_brake": lead_brake,
        "v": draw(st.lists(_speeds(0.0, 30.0), min_size=n + 1, max_size=n + 1)),
        "margin": draw(st.lists(st.one_of(st.just(0.0), fl(0.0, 0.05), fl(0.0, 20.0)),
                                min_size=m, max_size=m)),
        "s_hdv": draw(st.lists(fl(0.5, 40.0), min_size=n, max_size=n)),
        "g_cav": draw(st.lists(fl(0.05, 30.0), min_size=m, max_size=m)),  # beyond 1 / dt: capped
        "g_hdv": draw(st.lists(fl(0.05, 10.0), min_size=nh, max_size=nh)),
        "u_nom": draw(st.lists(fl(-8.0, 8.0), min_size=m, max_size=m)),
        "cav_guess": draw(st.lists(fl(-5.0, 5.0), min_size=n + 1, max_size=n + 1)),
        "bound": draw(fl(0.0, 1.0)),
        "a0": draw(fl(-b_l, 5.0)),
        "veh": draw(st.sampled_from([0] + [i for i in range(1, n + 1) if i not in cavs])),
        "a_veh": draw(fl(-b_l, 5.0)),
    }


def _inside_state(pc: PlatoonConfig, v: list[float], margin: list[float], s_hdv: list[float],
                  lead_brake: float) -> PlatoonState:
    """Velocities ``v``; CAV ``j``: ``s_j = S_B(v_j, v_{j-1}) + margin`` (``h_B,j = margin >= 0``);
    HDVs: ``s_hdv``."""
    vt = torch.tensor([v], dtype=D)
    s = torch.tensor([s_hdv], dtype=D)
    for num, j in enumerate(pc.cavs):
        S = braking_spacing(vt[:, j], vt[:, j - 1], tau=pc.tau, a_min=pc.a_min, lead_brake=lead_brake,
                            dt=pc.dt)
        s[0, j - 1] = S[0] + margin[num]
    return PlatoonState(s, vt, torch.zeros_like(vt), 5)


def _h_B(pc: PlatoonConfig, state: PlatoonState, lead_brake: float) -> Tensor:
    """``h_B`` of every CAV ``(B, m)``."""
    j = torch.tensor(pc.cavs)
    return braking_h(state.s[:, j - 1], state.v[:, j], state.v[:, j - 1], tau=pc.tau, a_min=pc.a_min,
                     lead_brake=lead_brake, dt=pc.dt)


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_case())
def test_inside_the_braking_set_the_layer_never_relaxes_and_the_set_is_invariant(case: dict) -> None:
    """Every QP optimal with no relaxation (the braking row is feasible with ``u >= a_min`` inside
    its set, whatever the other CAVs' predicted accelerations); after the real step every CAV whose
    vehicle ahead braked no harder than ``lead_brake`` (all of them when ``lead_brake >= |a_min|``:
    the simulator clips every acceleration to ``a_min``) has ``h_B >= 0`` and the paper's ``h >= 0``."""
    pc = PlatoonConfig(n=case["n"], cavs=case["cavs"], comm_ahead=case["ahead"], comm_behind=case["behind"])
    sc = SafetyConfig(mode=case["mode"], k_rule="scale", cav_barrier="braking", lead_brake=case["lead_brake"])
    b_l = sc.lead_brake_for(pc.a_min)
    layer = CBFLayer(pc, sc, debug=True)
    assert isinstance(layer.barrier, BrakingBarrier) and layer.barrier.lead_brake == b_l
    set_gains(layer, torch.tensor(case["g_cav"], dtype=D), torch.tensor(case["g_hdv"], dtype=D))
    lay, m = layer.layout, layer.layout.m
    state = _inside_state(pc, case["v"], case["margin"], case["s_hdv"], b_l)
    assert bool((_h_B(pc, state, b_l) >= 0).all())
    scen = _Ahead(case["a0"], case["veh"], case["a_veh"])
    sim = PlatoonSimulator(pc, 1)
    sim.reset(state)
    view = make_view(lay, state, pc.dt)
    oracle = OraclePredictor(sim, scen).predict(view).a_hat
    guess = gather_slots(lay, torch.tensor([case["cav_guess"]], dtype=D))
    a_hat = torch.where(lay.kind == KIND_CAV, guess, oracle)
    pred = Prediction(a_hat, torch.full((1, m), case["bound"], dtype=D))
    with torch.no_grad():
        out = layer(torch.tensor([case["u_nom"]], dtype=D), view, pred)
    assert bool((out.qp_status == 0).all())
    assert not bool(out.relaxed.any()), out.delta
    assert float(out.delta.max()) <= 1e-9
    assert bool(((out.u >= pc.a_min - TOL) & (out.u <= pc.a_max + TOL)).all())
    sim.reset(state)
    new = sim.step(out.u, scen)
    j = torch.tensor(pc.cavs)
    v_l0, v_l1 = state.v[0, j - 1], new.v[0, j - 1]
    # the proof's assumption on the vehicle ahead
    within = v_l1 >= (v_l0 - b_l * pc.dt).clamp_min(0.0) - 1e-12
    if b_l >= -pc.a_min:
        assert bool(within.all())
    hB1 = _h_B(pc, new, b_l)[0]
    h1 = new.s[0, j - 1] - pc.tau * new.v[0, j]
    assert bool((hB1[within] >= -TOL).all()), (hB1, within)
    assert bool((h1[within] >= -TOL).all())
    assert bool((h1 >= hB1 - 1e-9).all())  # (P1): h_B <= h at every state


def test_paper_barrier_needs_relaxation_inside_the_braking_set() -> None:
    """Counter-test: states of the braking set (the default layout, random speeds and margins,
    CAV gains 0.2, inside the property's range) make the paper's CAV row infeasible at some of them
    (``(v_{j-1} - v_j) + tau |a_min| + gamma h_j < 0``: closing faster than ``tau |a_min|`` with a
    small ``h``), while the braking barrier's layer relaxes none. (With ``gamma = 1`` and
    ``lead_brake = |a_min|`` the paper's row happens to be feasible on this set: its relaxations in
    the case studies come from states outside it, which the braking barrier never reaches.)"""
    pc = PlatoonConfig()
    gen = torch.Generator().manual_seed(4)
    B = 400
    v = 5.0 + 20.0 * torch.rand(B, pc.n + 1, generator=gen, dtype=D)
    s = 20.0 + 10.0 * torch.rand(B, pc.n, generator=gen, dtype=D)
    j = torch.tensor(pc.cavs)
    S = braking_spacing(v[:, j], v[:, j - 1], tau=pc.tau, a_min=pc.a_min, lead_brake=-pc.a_min, dt=pc.dt)
    s[:, j - 1] = S + 2.0 * torch.rand(B, len(pc.cavs), generator=gen, dtype=D)
    state = PlatoonState(s, v, torch.zeros_like(v), 0)
    relaxed = {}
    for barrier in ("paper", "braking"):
        layer = CBFLayer(pc, SafetyConfig(mode="coop", cav_barrier=barrier))
        set_gains(layer, torch.full((2,), 0.2, dtype=D), layer.gamma_hdv.detach().clone())
        view = make_view(layer.layout, state, pc.dt)
        pred = Prediction(torch.zeros_like(view.s), torch.zeros(B, layer.layout.m, dtype=D))
        with torch.no_grad():
            out = layer(torch.zeros(B, layer.layout.m, dtype=D), view, pred)
        relaxed[barrier] = int(out.relaxed.any(dim=1).sum())
    assert relaxed["braking"] == 0
    assert relaxed["paper"] > 0, relaxed


@pytest.fixture(params=["fused", "torch"])
def path(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    if request.param == "torch":
        monkeypatch.setattr(CBFLayer, "_fusable", lambda *a: False)
    return request.param


def _run(layer: CBFLayer, u: Tensor, *args: object, grad: bool) -> tuple[object, tuple[Tensor, ...]]:
    u = u.detach().clone().requires_grad_(grad)
    with contextlib.nullcontext() if grad else torch.no_grad():
        out = layer(u, *args)
    if not grad:
        return out, ()
    w = torch.randn(u.shape, generator=torch.Generator().manual_seed(3), dtype=D)
    return out, torch.autograd.grad((out.u * w).sum(), (u, layer.gamma_cav_raw, layer.gamma_hdv_raw))


@pytest.mark.parametrize("pckw", LAYOUTS)
@pytest.mark.parametrize("relaxation", ["exact", "penalty"])
@pytest.mark.parametrize("grad", [False, True])
def test_fused_and_tensor_paths_agree_exactly(pckw: dict, relaxation: str, grad: bool,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    """The braking rows through the fused path (numba kernels with given rows) and through the
    tensor path: the same numbers and gradients, to the last bit."""
    pc = PlatoonConfig(**pckw)
    layer = CBFLayer(pc, SafetyConfig(mode="coop-cp", k_rule="scale", relaxation=relaxation,
                                      cav_barrier="braking"))
    u, view, pred = random_inputs(layer, 60, seed=5)
    assert layer._fusable(u, view, pred, None)
    a, ga = _run(layer, u, view, pred, grad=grad)
    monkeypatch.setattr(CBFLayer, "_fusable", lambda *args: False)
    b, gb = _run(layer, u, view, pred, grad=grad)
    for name in ("u", "w", "delta", "slack", "qp_status", "relaxed"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert bool(a.relaxed.any()) and bool((a.w != 0).any())  # random states: outside the set too
    for x, y in zip(ga, gb, strict=True):
        assert torch.equal(x, y)


def test_gain_cap_applies_to_the_braking_barrier_only(path: str) -> None:
    """``gamma_cav`` above ``1 / dt`` acts as ``1 / dt`` in the braking rows (and gets no gradient),
    and unchanged in the paper's."""
    pc = PlatoonConfig()
    outs: dict[tuple[str, float], Tensor] = {}
    for barrier in ("paper", "braking"):
        layer = CBFLayer(pc, SafetyConfig(mode="coop", cav_barrier=barrier))
        u, view, pred = random_inputs(layer, 80, seed=6)
        g_hdv = layer.gamma_hdv.detach().clone()
        for g in (2.0, 1.0 / pc.dt, 25.0):
            set_gains(layer, torch.full((2,), g, dtype=D), g_hdv)
            with torch.no_grad():
                outs[barrier, g] = layer(u, view, pred).u
            if barrier == "braking" and g != 1.0 / pc.dt:  # below the cap a gradient, above none
                _, (_, g_cav, _) = _run(layer, u, view, pred, grad=True)
                assert (float(g_cav.abs().min()) > 0) if g < 1.0 / pc.dt else not bool(g_cav.any())
    assert torch.equal(outs["braking", 10.0], outs["braking", 25.0])
    assert not torch.equal(outs["paper", 10.0], outs["paper", 25.0])


@pytest.mark.parametrize("mode", ["coop", "coop-cp"])
def test_gradcheck_through_the_braking_rows(mode: str) -> None:
    """Finite differences of ``u`` w.r.t. ``u_nom`` and both raw gains agree with the KKT backward
    at a state where CAV 2 closes in on HDV 1 inside the braking set (its braking row active, the
    row's coefficients independent of the gains: the chord) and HDV 5 closes in on CAV 4."""
    pc = PlatoonConfig()
    layer = CBFLayer(pc, SafetyConfig(mode=mode, cav_barrier="braking"))
    v = torch.tensor([[15.0, 15.0, 15.8, 15.0, 15.0, 15.5, 16.0, 15.0]], dtype=D)
    s = torch.tensor([[20.0, 0.0, 20.0, 9.0, 7.5, 20.0, 20.0]], dtype=D)
    s[0, 1] = braking_spacing(v[:, 2], v[:, 1], tau=pc.tau, a_min=pc.a_min, lead_brake=5.0, dt=pc.dt)[0] + 0.5
    view = make_view(layer.layout, PlatoonState(s, v, torch.zeros_like(v), 0), pc.dt)
    a_full = torch.tensor([[0.0, 0.1, 0.5, 0.2, 0.4, 2.5, 0.3, 0.0]], dtype=D)
    bound = torch.full((1, 2), 0.05 if mode == "coop-cp" else 0.0, dtype=D)
    pred = Prediction(gather_slots(layer.layout, a_full), bound)
    u0 = torch.tensor([[2.0, 1.5]], dtype=D)
    with torch.no_grad():
        out = layer(u0, view, pred)
        T = layer.cbf_terms(u0, view, pred)
    assert not bool(out.relaxed.any())
    assert float(out.u_safe[0, 0]) < -1e-2  # the braking row of CAV 2 is active
    assert float(out.u.abs().max()) < pc.a_max - 0.1
    assert not isinstance(T.lg, float) and float((T.lg[0, 0, 0] + pc.tau).abs()) > 1e-3  # not the paper's

    def f(u_nom: Tensor, gc: Tensor, gh: Tensor) -> Tensor:
        params = {"gamma_cav_raw": gc, "gamma_hdv_raw": gh}
        return torch.func.functional_call(layer, params, (u_nom, view, pred)).u

    args = (u0.clone().requires_grad_(), layer.gamma_cav_raw.detach().clone().requires_grad_(),
            layer.gamma_hdv_raw.detach().clone().requires_grad_())
    assert torch.autograd.gradcheck(f, args, eps=1e-6, atol=1e-6, rtol=1e-5)
    jac = torch.autograd.functional.jacobian(f, args)
    assert float(jac[1][0, 0].abs().sum()) > 1e-3  # gamma_cav reaches u through the braking row


def test_config_fields_and_refusals() -> None:
    """``safety.cav_barrier`` / ``safety.lead_brake``: defaults (paper, |a_min|) and one-line refusals."""
    from safeplatoon.config import ConfigError

    cfg = build_config({})
    assert cfg.safety.cav_barrier == "paper" and cfg.safety.lead_brake is None
    assert cfg.safety.lead_brake_for(cfg.platoon.a_min) == 5.0
    assert build_config({"safety": {"lead_brake": 8}}).safety.lead_brake_for(-5.0) == 8.0
    for bad, field in (({"cav_barrier": "cbf"}, "safety.cav_barrier"),
                       ({"lead_brake": 0}, "safety.lead_brake"),
                       ({"lead_brake": float("inf")}, "safety.lead_brake"),
                       ({"lead_brake": float("nan")}, "safety.lead_brake")):
        with pytest.raises(ConfigError, match=rf"^field '{field}'") as e:
            build_config({"safety": bad})
        assert "\n" not in str(e.value)
    layer = CBFLayer(PlatoonConfig(), SafetyConfig(mode="coop", cav_barrier="braking", lead_brake=8.0))
    assert layer.barrier == BrakingBarrier(0.3, -5.0, 5.0, 8.0, 0.1)
