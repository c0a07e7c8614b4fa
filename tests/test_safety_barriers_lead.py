"""Tests of safety/barriers.py sections 4 and 5: the CAV barriers that bound the braking of the
vehicle ahead by what is known of it (``"informed"``: ``a_hat - C``; ``"jerk"``: its last observed
acceleration and a bound on how fast its deceleration grows), against the real simulator and
behind the layer.

* property (hypothesis): a state inside the set, a vehicle ahead that keeps to the barrier's
  assumption this step, any gain with ``gamma dt <= 1`` and any ``u`` the row admits: the row holds
  at ``a_min`` (no relaxation), and after the simulator's step ``h(x') >= (1 - gamma dt) h(x) >= 0``
  -- for the jerk barrier with ``h(x')`` from the *next* observation (invariance across steps),
  for the informed one with the same bound (its one-step guarantee only);
* nothing known: the braking barrier (bit for bit for ``informed``); ``h_B <= h_I, h_J <= h``;
* the room gained: states the braking barrier has to relax where the jerk row is feasible;
* the layer reads the right vehicle (the HDV ahead in the window; the head or a CAV ahead:
  ``lead_brake``), both paths agree to the last bit, the config field and its refusals;
* scenario 1 behind the jerk layer with M5's policy: no relaxation, no collision, where the
  paper's barrier collides.
"""

from __future__ import annotations

import contextlib
import json
import math
from pathlib import Path

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from reference_layer import random_inputs
from safeplatoon.config import ConfigError, PlatoonConfig, build_config
from safeplatoon.loop.prediction import Prediction
from safeplatoon.loop.view import make_view
from safeplatoon.platoon.scenarios import HeadCommand
from safeplatoon.platoon.simulator import PlatoonSimulator, PlatoonState
from safeplatoon.safety import CBFLayer, SafetyConfig
from safeplatoon.safety.barriers import (
    InformedBarrier,
    JerkBarrier,
    braking_cav_row,
    braking_h,
    escape_cav_row,
    escape_headway,
    informed_cav_row,
    informed_h,
    jerk_cav_row,
    jerk_h,
)
from safety_support import gather_slots

D = torch.float64
TAU, A_MIN, A_MAX, DT = 0.3, -5.0, 5.0, 0.1
TOL = 1e-9
INF = math.inf


class _Head:
    """The head (the vehicle ahead of CAV 1) applies ``a0 (B,)``, clipped by the simulator."""

    def __init__(self, a0: torch.Tensor) -> None:
        self.a0 = a0

    def head(self, k: int, v0: torch.Tensor) -> HeadCommand:
        return HeadCommand("accel", self.a0.to(v0.dtype))

    def override(self, k: int, v: torch.Tensor) -> None:
        return None


def sim_step(s, v, v_l, u, a_l, *, dt=DT):
    """One step of the real simulator for ``B`` platoons of (head, CAV 1, dummy CAV 2)."""
    cfg = PlatoonConfig(n=2, cavs=[1, 2], dt=dt, a_min=A_MIN, a_max=A_MAX, tau=TAU)
    B = s.shape[0]
    sim = PlatoonSimulator(cfg, B)
    zero = torch.zeros(B, dtype=D)
    sim.state = PlatoonState(torch.stack([s, torch.full((B,), 100.0, dtype=D)], 1),
                             torch.stack([v_l, v, v], 1), torch.zeros(B, 3, dtype=D), 0)
    nxt = sim.step(torch.stack([u, zero], 1), _Head(a_l))
    return nxt.s[:, 0], nxt.v[:, 1], nxt.v[:, 0]


def kw(lead_brake=-A_MIN, dt=DT):
    return {"tau": TAU, "a_min": A_MIN, "a_max": A_MAX, "lead_brake": lead_brake, "dt": dt}


def hkw(lead_brake=-A_MIN, dt=DT):
    return {"tau": TAU, "a_min": A_MIN, "lead_brake": lead_brake, "dt": dt}


def t(x):
    return torch.as_tensor(x, dtype=D)


def u_upper(row, gamma):
    return (-(row.Lf + gamma * row.h) / row.Lg).clamp(A_MIN, A_MAX)


vel = st.one_of(st.just(0.0), st.floats(0.0, 30.0), st.sampled_from([0.25, 0.5, 1.5, 15.0, 30.0]))
margin = st.one_of(st.just(0.0), st.floats(0.0, 1.0), st.floats(0.0, 20.0))
accel = st.one_of(st.just(-INF), st.sampled_from([-5.0, -1.0, 0.0, 2.0]), st.floats(-8.0, 5.0))
jerk = st.one_of(st.sampled_from([0.0, 2.0, 10.0]), st.floats(0.0, 50.0))


@st.composite
def inside(draw, barrier: str):
    """A state inside the set of ``barrier``, the vehicle ahead keeping to the barrier's assumption
    this step (``a_l >= -c_0`` with ``c_0`` its assumed deceleration of this step), a gain with
    ``gamma dt <= 1`` and a fraction picking ``u`` in the row's admissible interval."""
    lb = draw(st.one_of(st.just(5.0), st.floats(1.0, 10.0)))
    dt = draw(st.sampled_from([0.1, 0.05, 0.2]))
    v, v_l, mar, a = draw(vel), draw(vel), draw(margin), draw(accel)
    j = draw(jerk)
    b_0 = min(lb, max(0.0, -a))
    c_0 = min(lb, b_0 + j * dt) if barrier == "jerk" else b_0
    zero = t([0.0])
    if barrier == "jerk":
        S = -float(jerk_h(zero, t([v]), t([v_l]), t([a]), **hkw(lb, dt), lead_jerk=j))
    else:
        S = -float(informed_h(zero, t([v]), t([v_l]), t([a]), **hkw(lb, dt)))
    a_l = draw(st.one_of(st.sampled_from([-c_0, A_MAX, 0.0]), st.floats(-c_0, A_MAX)))
    gamma = draw(st.one_of(st.sampled_from([0.0, 1.0, 1.0 / dt]), st.floats(0.0, 1.0 / dt)))
    frac = draw(st.one_of(st.sampled_from([0.0, 1.0]), st.floats(0.0, 1.0)))
    return {"s": S + mar, "v": v, "v_l": v_l, "a": a, "j": j, "lb": lb, "dt": dt, "a_l": a_l,
            "gamma": gamma, "frac": frac}


@settings(max_examples=300, deadline=None)
@given(inside("jerk"))
def test_jerk_row_feasible_and_set_invariant_across_steps(c):
    """(i) no relaxation at a_min inside the set; (ii) the next state, with the next step's
    observed acceleration of the vehicle ahead, has h_J >= (1 - gamma dt) h_J >= 0; (iii) h >= 0."""
    s, v, v_l, a = t([c["s"]]), t([c["v"]]), t([c["v_l"]]), t([c["a"]])
    dt, g = c["dt"], c["gamma"]
    row = jerk_cav_row(s, v, v_l, a, **kw(c["lb"], dt), lead_jerk=c["j"])
    assert float(row.h) >= -TOL and float(row.Lg) < 0
    assert float(row.Lf + row.Lg * A_MIN + g * row.h) >= -TOL
    u = A_MIN + c["frac"] * (u_upper(row, g) - A_MIN)
    s1, v1, vl1 = sim_step(s, v, v_l, u, t([c["a_l"]]), dt=dt)
    a_obs = (vl1 - v_l) / dt  # what the layer sees next step (CAVView.a_last)
    h1 = float(jerk_h(s1, v1, vl1, a_obs, **hkw(c["lb"], dt), lead_jerk=c["j"]))
    assert h1 >= (1 - g * dt) * float(row.h) - TOL
    assert h1 >= -TOL
    assert float(s1 - TAU * v1) >= -TOL and float(s1) >= -TOL


@settings(max_examples=300, deadline=None)
@given(inside("informed"))
def test_informed_row_one_step_guarantee(c):
    """The informed row with the bound ``a_lo`` held: no relaxation inside, and if the vehicle ahead
    accelerates by at least ``a_lo`` this step, h_I(x'; a_lo) >= (1 - gamma dt) h_I(x; a_lo) >= 0."""
    s, v, v_l, a = t([c["s"]]), t([c["v"]]), t([c["v_l"]]), t([c["a"]])
    dt, g = c["dt"], c["gamma"]
    row = informed_cav_row(s, v, v_l, a, **kw(c["lb"], dt))
    assert float(row.h) >= -TOL and float(row.Lg) < 0
    assert float(row.Lf + row.Lg * A_MIN + g * row.h) >= -TOL
    u = A_MIN + c["frac"] * (u_upper(row, g) - A_MIN)
    s1, v1, vl1 = sim_step(s, v, v_l, u, t([c["a_l"]]), dt=dt)
    h1 = float(informed_h(s1, v1, vl1, a, **hkw(c["lb"], dt)))
    assert h1 >= (1 - g * dt) * float(row.h) - TOL and h1 >= -TOL
    assert float(s1 - TAU * v1) >= -TOL


def test_nothing_known_is_the_braking_barrier_and_the_order_of_the_sets():
    """``a = -inf``: the informed row is the braking row bit for bit, the jerk row to rounding; any
    ``a``: ``h_B <= h_I`` and ``h_B <= h_J <= h``, and the jerk barrier with ``lead_jerk = 0`` and
    the informed one agree (a constant deceleration)."""
    g = torch.Generator().manual_seed(2)
    B = 5000
    r = lambda lo, hi: lo + (hi - lo) * torch.rand(B, generator=g, dtype=D)  # noqa: E731
    v, v_l, s, a = r(0, 30), r(0, 30), r(0, 60), r(-8, 5)
    v[:200] = 0.0
    none = torch.full((B,), -INF, dtype=D)
    ref = braking_cav_row(s, v, v_l, **kw())
    for x, y in zip(informed_cav_row(s, v, v_l, none, **kw()), ref, strict=True):
        assert torch.equal(x, y)
    for x, y in zip(jerk_cav_row(s, v, v_l, none, **kw(), lead_jerk=3.0), ref, strict=True):
        assert torch.allclose(x, y, atol=1e-9, rtol=0)
    hB, h = braking_h(s, v, v_l, **hkw()), s - TAU * v
    hI = informed_h(s, v, v_l, a, **hkw())
    hJ = jerk_h(s, v, v_l, a, **hkw(), lead_jerk=2.0)
    assert (hI >= hB - TOL).all() and (hJ >= hB - TOL).all()
    assert (hI <= h + TOL).all() and (hJ <= h + TOL).all()
    assert (hJ <= hI + TOL).all()  # a growing deceleration assumes more than a constant one
    assert torch.allclose(jerk_h(s, v, v_l, a, **hkw(), lead_jerk=0.0), hI, atol=1e-9, rtol=0)
    assert float((hJ - hB).max()) > 5.0  # and a cruising vehicle ahead leaves real room


def test_room_the_braking_barrier_gives_up():
    """CAV closing at 3 m/s on a cruising vehicle ahead (observed acceleration 0) with a few metres
    over ``tau v``: outside the braking set (its row needs relaxation at a_min), inside the jerk
    set with a feasible row, and the simulated step with the vehicle ahead at its worst admitted
    deceleration stays inside."""
    v, v_l = t([18.0]), t([15.0])
    s = t([TAU * 18.0 + 3.0])
    a = t([0.0])
    gam = 1.0
    b = braking_cav_row(s, v, v_l, **kw())
    assert float(b.h) < 0 and float(b.Lf + b.Lg * A_MIN + gam * b.h) < 0
    row = jerk_cav_row(s, v, v_l, a, **kw(), lead_jerk=2.0)
    assert float(row.h) > 0 and float(row.Lf + row.Lg * A_MIN + gam * row.h) >= 0
    u = u_upper(row, gam)
    assert float(u) > A_MIN  # the ego need not brake fully
    s1, v1, vl1 = sim_step(s, v, v_l, u, t([-2.0 * DT]))
    h1 = jerk_h(s1, v1, vl1, (vl1 - v_l) / DT, **hkw(), lead_jerk=2.0)
    assert float(h1) >= (1 - gam * DT) * float(row.h) - TOL


def test_bad_input_is_refused_in_one_line():
    x = t([1.0])
    for fn, field in (
        (lambda: jerk_h(x, x, x, x, **hkw(), lead_jerk=-1.0), "lead_jerk"),
        (lambda: jerk_h(x, x, x, x, **hkw(), lead_jerk=INF), "lead_jerk"),
        (lambda: jerk_cav_row(x, x, x, t([math.nan]), **kw(), lead_jerk=2.0), "lead_accel"),
        (lambda: informed_h(x, x, x, t([math.nan]), **hkw()), "lead_accel"),
        (lambda: informed_h(x, t([-1.0]), x, x, **hkw()), "'v'"),
        (lambda: JerkBarrier(TAU, A_MIN, A_MAX, 5.0, -2.0, DT), "lead_jerk"),
    ):
        with pytest.raises(ValueError) as ei:
            fn()
        assert field in str(ei.value) and "\n" not in str(ei.value)
    empty = torch.zeros(0, dtype=D)
    assert jerk_cav_row(empty, empty, empty, empty, **kw(), lead_jerk=2.0).h.shape == (0,)


# ----------------------------------------------------------------------------- behind the layer
def _state(pc: PlatoonConfig, B: int, seed: int) -> PlatoonState:
    gen = torch.Generator().manual_seed(seed)
    v = 5.0 + 20.0 * torch.rand(B, pc.n + 1, generator=gen, dtype=D)
    s = 5.0 + 30.0 * torch.rand(B, pc.n, generator=gen, dtype=D)
    a = -4.0 + 8.0 * torch.rand(B, pc.n + 1, generator=gen, dtype=D)
    return PlatoonState(s, v, a, 3)


@pytest.mark.parametrize("pckw", [{}, {"n": 6, "cavs": [1, 2, 5], "comm_ahead": 1, "comm_behind": 2}])
@pytest.mark.parametrize("name", ["jerk", "informed"])
def test_layer_reads_the_vehicle_ahead_of_each_qp_cav(pckw: dict, name: str) -> None:
    """Every QP's CAV rows are the barrier's rows with, for the vehicle ahead, ``a_last`` (jerk) or
    ``a_hat - C`` (informed) where it is an HDV in that QP's window, ``-inf`` (``lead_brake``) where
    it is the head, a CAV, or out of range."""
    pc = PlatoonConfig(**pckw)
    layer = CBFLayer(pc, SafetyConfig(mode="coop-cp", cav_barrier=name))
    assert isinstance(layer.barrier, JerkBarrier if name == "jerk" else InformedBarrier)
    B = 30
    state = _state(pc, B, 1)
    view = make_view(layer.layout, state, pc.dt)
    gen = torch.Generator().manual_seed(9)
    a_full = -4.0 + 8.0 * torch.rand(B, pc.n + 1, generator=gen, dtype=D)
    bound = 0.3 * torch.rand(B, layer.layout.m, generator=gen, dtype=D)
    pred = Prediction(gather_slots(layer.layout, a_full), bound)
    with torch.no_grad():
        T = layer.cbf_terms(torch.zeros(B, layer.layout.m, dtype=D), view, pred)
    st_ = layer.structure
    lay = layer.layout
    for k in range(lay.m):
        for c in range(st_.NC):
            if not bool(st_.cav_ok[k, c]):
                continue
            sl = int(st_.cav_slot[k, c])
            veh = int(lay.idx[k, sl])
            ahead = veh - 1
            in_window = sl >= 1 and bool(lay.mask[k, sl - 1])
            known = ahead >= 1 and ahead not in pc.cavs and in_window
            if not known:
                lead = torch.full((B,), -INF, dtype=D)
            elif name == "jerk":
                lead = state.a[:, ahead]
            else:
                lead = a_full[:, ahead] - bound[:, k]
            sv, vv, vl = state.s[:, veh - 1], state.v[:, veh], state.v[:, ahead]
            if name == "jerk":
                want = jerk_h(sv, vv, vl, lead, **hkw(), lead_jerk=2.0)
            else:
                want = informed_h(sv, vv, vl, lead, **hkw())
            assert torch.equal(T.h[:, k, c], want), (k, c)
    if not pckw:  # CAV 2's own lead is HDV 1 (known); CAV 4's lead HDV 3 (known)
        assert not torch.equal(T.h[:, 0, 0], braking_h(state.s[:, 1], state.v[:, 2], state.v[:, 1], **hkw()))


@pytest.mark.parametrize("name", ["jerk", "informed", "jerk-escape"])
@pytest.mark.parametrize("grad", [False, True])
def test_fused_and_tensor_paths_agree_exactly(name: str, grad: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    escape = {"cav_barrier": "jerk", "escape_tau": 0.05} if name == "jerk-escape" else {"cav_barrier": name}
    layer = CBFLayer(PlatoonConfig(), SafetyConfig(mode="coop-cp", k_rule="scale", **escape))
    u, view, pred = random_inputs(layer, 60, seed=5)
    assert layer._fusable(u, view, pred, None)
    if name == "jerk-escape":  # some QP CAVs threatened, some not
        th = layer._escape_threat(view)
        assert bool(th.any()) and not bool(th[layer._cav_ok.expand_as(th)].all())

    def run() -> tuple[object, tuple[torch.Tensor, ...]]:
        x = u.detach().clone().requires_grad_(grad)
        with contextlib.nullcontext() if grad else torch.no_grad():
            out = layer(x, view, pred)
        if not grad:
            return out, ()
        w = torch.randn(x.shape, generator=torch.Generator().manual_seed(3), dtype=D)
        return out, torch.autograd.grad((out.u * w).sum(), (x, layer.gamma_cav_raw, layer.gamma_hdv_raw))

    a, ga = run()
    monkeypatch.setattr(CBFLayer, "_fusable", lambda *args: False)
    b, gb = run()
    for f in ("u", "w", "delta", "slack", "qp_status", "relaxed"):
        assert torch.equal(getattr(a, f), getattr(b, f)), f
    for x, y in zip(ga, gb, strict=True):
        assert torch.equal(x, y)


def test_inside_the_jerk_set_the_layer_never_relaxes() -> None:
    """Default platoon, states with every CAV inside its jerk set (HDV leads with their observed
    accelerations), arbitrary nominal actions and predictions: no QP relaxes a CAV row; after the
    simulator's step (paper drivers, the head within ``[a_min, a_max]``) every CAV whose vehicle
    ahead kept to the jerk bound is still inside, and every CAV has the paper's h >= 0."""
    pc = PlatoonConfig()
    sc = SafetyConfig(mode="coop-cp", cav_barrier="jerk")
    layer = CBFLayer(pc, sc)
    B = 400
    state = _state(pc, B, 4)
    j = torch.tensor(pc.cavs)
    gen = torch.Generator().manual_seed(5)
    lead_a = state.a[:, j - 1]  # HDV 1 and HDV 3: observed accelerations (known)
    S = -jerk_h(torch.zeros(B, 2, dtype=D), state.v[:, j], state.v[:, j - 1], lead_a, **hkw(),
                lead_jerk=sc.lead_jerk)
    s = state.s.clone()
    pad = 2.0 * torch.rand(B, 2, generator=gen, dtype=D) * (torch.rand(B, 2, generator=gen) < 0.7)
    s[:, j - 1] = S + pad
    state = PlatoonState(s, state.v, state.a, 3)
    view = make_view(layer.layout, state, pc.dt)
    a_hat = gather_slots(layer.layout, -4.0 + 8.0 * torch.rand(B, pc.n + 1, generator=gen, dtype=D))
    pred = Prediction(a_hat, 0.2 * torch.ones(B, 2, dtype=D))
    u_nom = -6.0 + 12.0 * torch.rand(B, 2, generator=gen, dtype=D)
    with torch.no_grad():
        out = layer(u_nom, view, pred)
    assert bool((out.qp_status == 0).all()) and not bool(out.relaxed.any())
    a0 = -5.0 + 10.0 * torch.rand(B, generator=gen, dtype=D)
    sim = PlatoonSimulator(pc, B)
    sim.reset(state)
    new = sim.step(out.u, _Head(a0))
    c_0 = ((-lead_a).clamp(0.0, 5.0) + sc.lead_jerk * pc.dt).clamp_max(5.0)
    a_new = (new.v[:, j - 1] - state.v[:, j - 1]) / pc.dt
    within = a_new >= -c_0 - 1e-12
    h1 = jerk_h(new.s[:, j - 1], new.v[:, j], new.v[:, j - 1], a_new, **hkw(), lead_jerk=sc.lead_jerk)
    assert int(within.sum()) > B  # most leads kept to it (the paper drivers' FVD)
    assert bool((h1[within] >= -TOL).all())
    assert bool((new.s[:, j - 1] - pc.tau * new.v[:, j] >= -TOL)[within].all())


def test_config_field_and_refusals() -> None:
    cfg = build_config({})
    assert cfg.safety.cav_barrier == "paper" and cfg.safety.lead_jerk == 2.0
    got = build_config({"safety": {"mode": "coop", "cav_barrier": "jerk", "lead_jerk": 4}}).safety
    assert (got.cav_barrier, got.lead_jerk) == ("jerk", 4.0)
    layer = CBFLayer(PlatoonConfig(), got)
    assert layer.barrier == JerkBarrier(0.3, -5.0, 5.0, 5.0, 4.0, 0.1)
    assert layer.barrier.gamma_max == pytest.approx(10.0)
    assert (cfg.safety.v2v_aware, cfg.safety.v2v_noise_z) == (False, 3.0)
    got2 = build_config({"safety": {"mode": "coop", "cav_barrier": "jerk", "v2v_aware": True,
                                    "v2v_noise_z": 1.5}}).safety
    b2 = CBFLayer(PlatoonConfig(), got2).barrier
    assert (b2.v2v_aware, b2.noise_z) == (True, 1.5)
    for bad, field in (({"lead_jerk": -1}, "safety.lead_jerk"),
                       ({"v2v_noise_z": -0.5}, "safety.v2v_noise_z"),
                       ({"v2v_aware": "maybe"}, "safety.v2v_aware"),
                       ({"lead_jerk": float("nan")}, "safety.lead_jerk"),
                       ({"cav_barrier": "jerky"}, "safety.cav_barrier")):
        with pytest.raises(ConfigError, match=rf"^field '{field}'") as e:
            build_config({"safety": bad})
        assert "\n" not in str(e.value)


def test_scenario1_behind_the_jerk_layer_with_m5s_policy(tmp_path: Path) -> None:
    """The head brakes at 5 m/s^2 for 4 s (the stress range's hardest): M5's policy behind the
    paper barrier relaxes and collides; behind the jerk barrier (``--controller m5 --cav-barrier
    jerk``: m5-jerk) it does neither."""
    from cli_helpers import safeplatoon_inprocess as cli

    met = {}
    for ctrl, flag in (("m5", []), ("m5-jerk", ["--cav-barrier", "jerk"])):
        out = tmp_path / ctrl
        res = cli("simulate", "--scenario", "brake", "--magnitude", "5", "--duration", "4", "--start", "1",
                  "--vehicle", "0", "--steps", "150", "--controller", "m5", *flag, "--out", str(out))
        assert res.returncode == 0, res.stderr
        met[ctrl] = json.loads((out / "metrics.json").read_text())
    assert met["m5"]["collision"] and met["m5"]["relaxed_steps"] > 0
    j = met["m5-jerk"]
    got = (j["controller"], j["cav_barrier"], j["relaxed_steps"], j["collision"])
    assert got == ("m5-jerk", "jerk", 0, False)
    assert j["min_h"] >= -1e-9
    bad = cli("stress", "--controllers", "m5", "--cav-barrier", "nope", "--out", str(tmp_path / "x"))
    assert bad.returncode == 2 and "'paper', 'braking', 'informed', 'jerk'" in bad.stderr
    assert bad.stderr.startswith("safeplatoon: error: ") and not (tmp_path / "x").exists()


# --- section 6: the jerk barrier on stale readings (safety.v2v_aware) ---------------------------


def _aware_row(s, v, v_l, a_obs, age, *, lb, j, dt, z=0.0, std_v=0.0):
    """The ego's aware row from its own exact ``(s, v)`` and the vehicle ahead's sample of ``age``."""
    from safeplatoon.safety.barriers import v2v_aware_inputs

    x = v2v_aware_inputs(s, v, v_l, a_obs, age, s, v, torch.ones_like(s, dtype=torch.bool), sd_v=0.0,
                         sd_l=std_v, std_s=0.0, z=z, lead_brake=lb, lead_jerk=j, dt=dt)
    return jerk_cav_row(x.s, x.v, x.v_l, x.lead_accel, **kw(lb, dt), lead_jerk=j)


def _delayed_episode(c, aware: bool):
    """Closed loop of the real simulator: the vehicle ahead keeps to the jerk bound (deceleration
    growing by at most ``j dt`` per step from its previous one), the ego reads its own ``(s, v)``
    exactly and the vehicle ahead's ``(v_l, a_obs)`` of ``age`` steps ago (delay ``d``, and one step
    older per lost packet, as the filter does), and applies a ``u`` the row admits. Returns per
    step: the row's value at ``a_min`` (>= 0: no relaxation), the true ``h = s - tau v`` and the
    jerk barrier at the true state (true ``a_obs``)."""
    lb, j, dt, d, g = c["lb"], c["j"], c["dt"], c["d"], c["gamma"]
    v_l, v, a_prev = t([c["v_l"]]), t([c["v"]]), t([c["a"]])
    S = -float(jerk_h(t([0.0]), v, v_l, a_prev, **hkw(lb, dt), lead_jerk=j))
    s = t([S + c["margin"]])
    hist = [(v_l, a_prev)]  # the vehicle ahead's (v_l, a_obs) per step
    age, out = 0, []
    for k, (frac_l, frac_u, lost) in enumerate(c["steps"]):
        age = age + 1 if (lost and k > 0) else min(k, d)
        vl_s, a_s = hist[k - age]
        if aware:
            row = _aware_row(s, v, vl_s, a_s, t([float(age)]), lb=lb, j=j, dt=dt)
        else:  # the plain jerk barrier reading the stale sample as the truth
            row = jerk_cav_row(s, v, vl_s, a_s, **kw(lb, dt), lead_jerk=j)
        out.append((float(row.Lf + row.Lg * A_MIN + g * row.h), float(s - TAU * v),
                    float(jerk_h(s, v, v_l, a_prev, **hkw(lb, dt), lead_jerk=j))))
        u = A_MIN + frac_u * (u_upper(row, g) - A_MIN)
        c_0 = min(lb, max(0.0, -float(a_prev)) + j * dt)
        a_l = t([-c_0 + frac_l * (A_MAX + c_0)])
        s1, v1, vl1 = sim_step(s, v, v_l, u, a_l, dt=dt)
        a_prev = (vl1 - v_l) / dt
        s, v, v_l = s1, v1, vl1
        hist.append((v_l, a_prev))
    return out


step = st.tuples(st.one_of(st.just(0.0), st.floats(0.0, 1.0)), st.one_of(st.just(1.0), st.floats(0.0, 1.0)),
                 st.booleans())


@st.composite
def delayed(draw):
    return {"lb": draw(st.one_of(st.just(5.0), st.floats(1.0, 5.0))),
            "dt": draw(st.sampled_from([0.1, 0.05])),
            "j": draw(st.one_of(st.just(2.0), st.floats(0.0, 10.0))), "d": draw(st.integers(0, 8)),
            "v": draw(st.floats(0.0, 30.0)), "v_l": draw(st.floats(0.0, 30.0)),
            "a": draw(st.one_of(st.just(0.0), st.floats(-5.0, 5.0))),
            "margin": draw(st.one_of(st.just(0.0), st.floats(0.0, 5.0))),
            "gamma": draw(st.one_of(st.sampled_from([1.0, 10.0]), st.floats(0.0, 10.0))),
            "steps": draw(st.lists(step, min_size=5, max_size=40))}


@settings(max_examples=150, deadline=None)
@given(delayed())
def test_aware_jerk_row_keeps_h_nonnegative_under_delay_and_loss(c):
    """Section 6 (V1, V3): whatever the delay and the losses, with the vehicle ahead keeping to the
    jerk bound and the ego reading itself exactly, the aware row never needs the relaxation and
    the true state stays in the jerk set, hence ``h = s - tau v >= 0``, at every step."""
    for ok, h, hJ in _delayed_episode(c, aware=True):
        assert ok >= -1e-7 and h >= -1e-7 and hJ >= -1e-7


def test_stale_values_read_as_the_truth_leave_the_set():
    """The same loop with the plain jerk row on the 0.5 s old sample: the vehicle ahead brakes as
    hard as the bound allows from a cruise, the ego takes the largest admitted ``u``: the row needs
    the relaxation and the true ``h`` goes negative; the aware row does neither."""
    c = {"lb": 5.0, "dt": 0.1, "j": 2.0, "d": 5, "v": 15.0, "v_l": 15.0, "a": 0.0, "margin": 0.0,
         "gamma": 1.0, "steps": [(0.0, 1.0, False)] * 40}
    plain = _delayed_episode(c, aware=False)
    assert min(ok for ok, _, _ in plain) < -1e-3 and min(hJ for _, _, hJ in plain) < -1e-3
    aware = _delayed_episode(c, aware=True)
    assert min(ok for ok, _, _ in aware) >= -1e-9 and min(h for _, h, _ in aware) >= -1e-9


def test_aware_inputs_at_age_zero_are_the_jerk_row_bit_for_bit():
    """(V2): age 0, no noise, own readings equal to the observed ones: the inputs come back as they
    went in (the lead's acceleration as the bound the row reads) and the row is
    :func:`jerk_cav_row`'s exactly; a positive age only lowers ``h``
    (V1's estimate is a worst case) and another CAV's row (``ego`` false) ignores the age."""
    from safeplatoon.safety.barriers import jerk_propagate, v2v_aware_inputs

    g = torch.Generator().manual_seed(4)
    B = 3000
    r = lambda lo, hi: lo + (hi - lo) * torch.rand(B, generator=g, dtype=D)  # noqa: E731
    s, v, v_l, a = r(0, 60), r(0, 30), r(0, 30), r(-8, 5)
    a[:300] = -INF
    ego = torch.rand(B, generator=g) < 0.5
    zero = torch.zeros(B, dtype=D)
    common = {"sd_v": 0.0, "sd_l": 0.0, "std_s": 0.0, "z": 3.0, "lead_brake": 5.0, "lead_jerk": 2.0, "dt": DT}
    x = v2v_aware_inputs(s, v, v_l, a, zero, s, v, ego, **common)
    for got, ref in zip(x[:3], (s, v, v_l), strict=True):
        assert torch.equal(got, ref)
    # the ego's lead_accel comes back as -clip(-a, 0, lead_brake), which the row reads the same
    assert torch.equal(x.lead_accel, torch.where(ego, -(-a).clamp(0.0, 5.0), a))
    ref = jerk_cav_row(s, v, v_l, a, **kw(), lead_jerk=2.0)
    for p, q in zip(jerk_cav_row(*x, **kw(), lead_jerk=2.0), ref, strict=True):
        assert torch.equal(p, q)
    age = torch.randint(0, 12, (B,), generator=g).to(D)
    y = v2v_aware_inputs(s, v, v_l, a, age, s, v, ego, **common)
    h0, h1 = jerk_h(s, v, v_l, a, **hkw(), lead_jerk=2.0), jerk_h(*y, **hkw(), lead_jerk=2.0)
    assert bool((h1 <= h0 + TOL).all()) and bool((h1[~ego] == h0[~ego]).all())
    assert float((h0 - h1)[ego & (age > 3) & (v_l > 10)].max()) > 1.0  # a real worst case
    w, b = jerk_propagate(t([15.0]), t([0.0]), torch.tensor([5]), lead_brake=5.0, lead_jerk=2.0, dt=0.1)
    # decelerations 0.2, 0.4, ..., 1.0 m/s^2 over five 0.1 s steps: 0.3 m/s lost, 1.0 m/s^2 reached
    assert float(w) == pytest.approx(15.0 - 0.1 * (0.2 + 0.4 + 0.6 + 0.8 + 1.0))
    assert float(b) == pytest.approx(1.0)
    # margins on the ego's row only: its own speed exact (none), its lead's v - z sd, s - z std_s;
    # another CAV's row takes the estimates as they are
    m = v2v_aware_inputs(t([30.0, 30.0]), t([15.0, 15.0]), t([14.0, 14.0]), t([0.0, 0.0]), t([0.0, 0.0]),
                         t([29.0, 29.0]), t([15.5, 15.5]), torch.tensor([True, False]), sd_v=t([0.2, 0.2]),
                         sd_l=t([0.1, 0.1]), std_s=0.5, z=3.0, lead_brake=5.0, lead_jerk=2.0, dt=DT)
    assert m.s.tolist() == pytest.approx([27.5, 30.0]) and m.v.tolist() == pytest.approx([15.5, 15.0])
    assert m.v_l.tolist() == pytest.approx([13.7, 14.0])


def test_stress_under_delay_the_aware_layer_never_relaxes(tmp_path: Path) -> None:
    """Through the filter, the view and the layer (``stress``, mixed, a 0.5 s V2V delay, the same
    episodes): the plain jerk barrier relaxes, the ``v2v_aware`` one does not."""
    from cli_helpers import safeplatoon_inprocess as cli

    got = {}
    for name, extra in (("plain", ""), ("aware", "safety:\n  v2v_aware: true\n")):
        cfgf = tmp_path / f"{name}.yaml"
        cfgf.write_text("v2v:\n  delay_steps: 5\n" + extra)
        out = tmp_path / name
        res = cli("stress", "--controllers", "m5-jerk", "--scenario", "mixed", "--episodes", "60",
                  "--config", str(cfgf), "--out", str(out))
        assert res.returncode == 0, res.stderr[-2000:]
        rows = (out / "stress.csv").read_text().splitlines()
        col = rows[0].split(",").index("relaxed_steps")
        got[name] = sum(int(r.split(",")[col]) for r in rows[1:])
    assert got["plain"] > 0 and got["aware"] == 0, got


def test_aware_layer_at_age_zero_is_the_jerk_layer_bit_for_bit() -> None:
    """With readings of age 0, no noise and own readings equal to the observed ones (the filter
    right after a reset), the ``v2v_aware`` layer's output is the plain jerk layer's exactly."""
    from safeplatoon.config.drivers import V2VConfig
    from safeplatoon.loop.observation import ObservationFilter

    pc = PlatoonConfig()
    aware = CBFLayer(pc, SafetyConfig(mode="coop-cp", cav_barrier="jerk", v2v_aware=True))
    plain = CBFLayer(pc, SafetyConfig(mode="coop-cp", cav_barrier="jerk"))
    assert aware.barrier.v2v_aware and not plain.barrier.v2v_aware
    B = 200
    state = _state(pc, B, 7)
    f = ObservationFilter(V2VConfig(delay_steps=3), B, pc.n, dt=pc.dt)
    seen = f.reset(state)
    gen = torch.Generator().manual_seed(3)
    a_hat = -2.0 + 4.0 * torch.rand(B, pc.n + 1, generator=gen, dtype=D)
    pred = Prediction(gather_slots(aware.layout, a_hat), 0.2 * torch.ones(B, 2, dtype=D))
    u_nom = -6.0 + 12.0 * torch.rand(B, 2, generator=gen, dtype=D)
    with torch.no_grad():
        a = aware(u_nom, make_view(aware.layout, seen, pc.dt, f.readings()), pred)
        p = plain(u_nom, make_view(plain.layout, seen, pc.dt), pred)
    assert torch.equal(a.u, p.u) and torch.equal(a.delta, p.delta)


@pytest.mark.parametrize("d", [1, 5])
def test_current_view_recovers_constant_accelerations_exactly(d: int) -> None:
    """The layer's current-state estimate (``_current_view``) from ``d``-step old packets: where
    every vehicle keeps a constant acceleration (the head none), every slot's spacing and
    velocities are the true current ones (Euler, no floor), the ego slot its own readings."""
    from safeplatoon.config.drivers import V2VConfig
    from safeplatoon.loop.observation import ObservationFilter

    pc = PlatoonConfig()
    layer = CBFLayer(pc, SafetyConfig(mode="coop-cp", cav_barrier="jerk", v2v_aware=True))
    B, dt = 20, pc.dt
    gen = torch.Generator().manual_seed(1)
    acc = 0.5 * torch.randn(B, pc.n + 1, generator=gen, dtype=D)
    acc[:, 0] = 0.0
    v = 15.0 + 2.0 * torch.rand(B, pc.n + 1, generator=gen, dtype=D)
    s = 20.0 + 5.0 * torch.rand(B, pc.n, generator=gen, dtype=D)
    states = [PlatoonState(s, v, acc.clone(), 0)]
    for k in range(1, 12):
        s = s + dt * (v[:, :-1] - v[:, 1:])
        v = v + dt * acc
        states.append(PlatoonState(s, v, acc.clone(), k))
    f = ObservationFilter(V2VConfig(delay_steps=d), B, pc.n, dt=dt)
    f.reset(states[0])
    for k in range(1, 12):
        seen = f.observe(states[k])
    cur = layer._current_view(make_view(layer.layout, seen, dt, f.readings()))
    ref = make_view(layer.layout, states[-1], dt)
    for x, y in ((cur.s, ref.s), (cur.v, ref.v), (cur.v_prev, ref.v_prev)):
        assert torch.allclose(x, y, atol=1e-9, rtol=0)
    assert not torch.allclose(make_view(layer.layout, seen, dt).s, ref.s, atol=1e-3)  # stale is off


# ----------------------------------------------------------------------------- escape headway (section 7)
TAU_E = 0.05


def _jh(s, v, v_l, a, tau, lb, dt, j):
    return float(jerk_h(s, v, v_l, a, tau=tau, a_min=A_MIN, lead_brake=lb, dt=dt, lead_jerk=j))


@st.composite
def escape_episode(draw):
    """A state inside ``{h_J(.; tau_e) >= 0}`` (anywhere between its boundary and 20 m beyond),
    an arbitrary threat sequence, the vehicle ahead keeping to the jerk bound at every step, gains
    with ``gamma dt <= 1`` and fractions picking ``u`` in each step's admissible interval."""
    lb = draw(st.one_of(st.just(5.0), st.floats(1.0, 10.0)))
    dt = draw(st.sampled_from([0.1, 0.05, 0.2]))
    tau_e = draw(st.one_of(st.sampled_from([TAU_E, 0.01, TAU]), st.floats(0.01, TAU)))
    v, v_l, mar, a = draw(vel), draw(vel), draw(margin), draw(accel)
    j = draw(jerk)
    S = -_jh(t([0.0]), t([v]), t([v_l]), t([a]), tau_e, lb, dt, j)
    steps = 8
    threat = draw(st.lists(st.booleans(), min_size=steps, max_size=steps))
    lead = draw(st.lists(st.floats(0.0, 1.0), min_size=steps, max_size=steps))  # a_l within [-c_0, a_max]
    gamma = draw(st.lists(st.one_of(st.sampled_from([0.0, 1.0 / dt]), st.floats(0.0, 1.0 / dt)),
                          min_size=steps, max_size=steps))
    frac = draw(st.lists(st.one_of(st.sampled_from([0.0, 1.0]), st.floats(0.0, 1.0)), min_size=steps,
                         max_size=steps))
    return {"s": S + mar, "v": v, "v_l": v_l, "a": a, "j": j, "lb": lb, "dt": dt, "tau_e": tau_e,
            "threat": threat, "lead": lead, "gamma": gamma, "frac": frac}


@settings(max_examples=150, deadline=None)
@given(escape_episode())
def test_escape_row_keeps_the_escape_set_whatever_the_threat(c):
    """Section 7 against the real simulator, over 8 steps with the threat switching arbitrarily:
    the row holds at ``a_min`` (no relaxation), ``h_J(.; tau_e)`` stays >= 0 and the spacing
    >= ``tau_e v >= 0``, with the vehicle ahead within the jerk bound at every step."""
    s, v, v_l, a = t([c["s"]]), t([c["v"]]), t([c["v_l"]]), t([c["a"]])
    dt, lb, j, tau_e = c["dt"], c["lb"], c["j"], c["tau_e"]
    for k in range(8):
        threat = torch.tensor([c["threat"][k]])
        row = escape_cav_row(s, v, v_l, a, threat, **kw(lb, dt), tau_e=tau_e, lead_jerk=j)
        g = c["gamma"][k]
        assert float(row.h) >= -TOL and float(row.Lg) < 0
        assert float(row.Lf + row.Lg * A_MIN + g * row.h) >= -TOL
        u = A_MIN + c["frac"][k] * (u_upper(row, g) - A_MIN)
        b_0 = min(lb, max(0.0, -float(a)))
        c_0 = min(lb, b_0 + j * dt)
        a_l = t([-c_0 + c["lead"][k] * (A_MAX + c_0)])
        s, v, vl1 = sim_step(s, v, v_l, u, a_l, dt=dt)
        a, v_l = (vl1 - v_l) / dt, vl1
        assert _jh(s, v, v_l, a, tau_e, lb, dt, j) >= -TOL
        assert float(s - tau_e * v) >= -TOL and float(s) >= -TOL


@settings(max_examples=200, deadline=None)
@given(inside("jerk"), st.booleans())
def test_escape_headway_and_its_plain_jerk_limit(c, threat):
    """``tau_x = tau_e`` under a threat; without one, ``tau`` wherever ``h_J(.; tau) >= 0`` (the
    row is then the plain jerk row bit for bit), else the headway with ``h_J = 0``; at
    ``tau_e = tau`` every row is the jerk row whatever the threat."""
    s, v, v_l, a = t([c["s"]]), t([c["v"]]), t([c["v_l"]]), t([c["a"]])
    dt, lb, j = c["dt"], c["lb"], c["j"]
    th = torch.tensor([threat])
    plain = jerk_cav_row(s, v, v_l, a, **kw(lb, dt), lead_jerk=j)
    same = escape_cav_row(s, v, v_l, a, th, **kw(lb, dt), tau_e=TAU, lead_jerk=j)
    assert all(torch.equal(x, y) for x, y in zip(plain, same, strict=True))
    for shift in (0.0, -0.5, -2.0):  # inside the tau set, then on its outside
        s2 = s + shift
        hk = {**hkw(lb, dt), "lead_jerk": j}
        tau_x = float(escape_headway(s2, v, v_l, a, th, tau_e=TAU_E, **hk))
        h_tau = _jh(s2, v, v_l, a, TAU, lb, dt, j)
        if threat:
            assert tau_x == TAU_E
        elif h_tau >= 0:
            assert tau_x == TAU
            row = escape_cav_row(s2, v, v_l, a, th, **kw(lb, dt), tau_e=TAU_E, lead_jerk=j)
            ref = jerk_cav_row(s2, v, v_l, a, **kw(lb, dt), lead_jerk=j)
            assert all(torch.equal(x, y) for x, y in zip(ref, row, strict=True))
        elif _jh(s2, v, v_l, a, TAU_E, lb, dt, j) >= 0:
            assert TAU_E <= tau_x < TAU
            assert abs(_jh(s2, v, v_l, a, tau_x, lb, dt, j)) <= 1e-7
        else:  # outside every set: the headway only picks the row (tau_e where some e_m > 0 fails)
            assert TAU_E <= tau_x <= TAU


def test_escape_threat_of_each_qp_cav_and_the_config_field() -> None:
    """Default platoon (CAVs 2 and 4): HDV 5 inside its headway threatens CAV 4 and, making room,
    CAV 2, in both QPs; HDV 3 inside its headway threatens CAV 2 only; the field is off by
    default, and a value outside (0, tau] is refused in one line naming it."""
    pc = PlatoonConfig()
    assert build_config({}).safety.escape_tau is None
    sc = build_config({"safety": {"mode": "coop-cp", "cav_barrier": "jerk", "escape_tau": 0.05}}).safety
    layer = CBFLayer(pc, sc)
    assert layer.barrier.escape_tau == 0.05
    assert CBFLayer(pc, SafetyConfig(mode="coop-cp", cav_barrier="jerk")).barrier.escape_tau is None
    s = torch.full((3, pc.n), 20.0, dtype=D)
    v = torch.full((3, pc.n + 1), 15.0, dtype=D)
    s[1, 4], s[2, 2] = 4.0, 4.4  # HDV 5's spacing (4 m < 0.3 x 15 m/s); HDV 3's
    view = make_view(layer.layout, PlatoonState(s, v, torch.zeros_like(v), 0), pc.dt)
    th = layer._escape_threat(view)  # (B, m QPs, NC CAVs in window order: CAV 2, CAV 4)
    assert th.tolist() == [[[False, False]] * 2, [[True, True]] * 2, [[True, False]] * 2]
    for bad in (0.5, 0.31):
        with pytest.raises(ConfigError, match=r"^field 'safety.escape_tau': got .*; allowed: null or 0 < "
                                              r"escape_tau <= platoon.tau = 0.3$") as e:
            CBFLayer(pc, sc.model_copy(update={"escape_tau": bad}))
        assert "\n" not in str(e.value)
    for bad in (0, -1, "x"):
        with pytest.raises(ConfigError, match=r"^field 'safety.escape_tau'") as e:
            build_config({"safety": {"escape_tau": bad}})
        assert "\n" not in str(e.value)


def test_escape_wins_two_hdv_accel_reference_cells_and_keeps_the_brake_cells() -> None:
    """M5's policy behind the jerk layer collides in the reference grid's hdv-accel cells (3, 6)
    and (4, 5), where the clairvoyant reference saves both; with ``escape_tau = 0.05`` it saves
    them, relaxes nowhere, and still saves the brake grid's worst cells (magnitude 8, durations 1
    and 8, and 4.18 x 4.18)."""
    from safeplatoon.commands.regions import build_controllers
    from safeplatoon.evaluation.reference_regions import load_reference
    from safeplatoon.evaluation.regions import safety_regions
    from safeplatoon.methods import resolve_method

    ref = load_reference()
    mags, durs = ref.magnitudes, ref.durations
    got = {}
    for tau_e in (None, 0.05):
        cfg = build_config({"safety": {"cav_barrier": "jerk", "escape_tau": tau_e}})
        ctrls = build_controllers([resolve_method("m5", "jerk", "controllers")], cfg)
        r = safety_regions(cfg, ctrls, "hdv-accel", mags[[3, 4]], durs[[6, 5]])["m5-jerk"]
        got[tau_e] = (r.safe.diagonal().tolist(), float(r.relaxed_steps.sum()))
        if tau_e is not None:
            b = safety_regions(cfg, ctrls, "brake", mags[[11, 5]], durs[[0, 11, 5]])["m5-jerk"]
            assert bool(b.safe.all()) and float(b.relaxed_steps.sum()) == 0.0
    assert got == {None: ([False, False], 0.0), 0.05: ([True, True], 0.0)}
