"""Tests of safety/barriers.py: the braking-aware CAV barrier against the simulator it is built for,
and behind the layer (``safety.cav_barrier = "braking"``).

The rows: every next state comes from the project's own :class:`PlatoonSimulator` (forward Euler,
clip, velocity floor): vehicle 0 (the head, acceleration-driven) is the vehicle ahead, CAV 1 the ego.

Behind the layer, as a rollout uses it:

* property (hypothesis): any layout and communication range, any state inside the braking-aware
  safe set (``h_B,j >= 0`` for every CAV, velocities down to the floor 0), any head / HDV
  acceleration within ``[-lead_brake, a_max]``, arbitrary nominal actions, predictions and gains
  (beyond ``1 / dt`` too): the layer's QPs are all optimal with no relaxation, and after the real
  simulator step every CAV is still inside the set and has the paper's ``h >= 0``;
* counter-test: at states of that set the paper's barrier needs the relaxation;
* both paths (tensor, fused numba) give the same numbers and gradients to the last bit;
* the gains are capped at ``1 / dt`` for the braking barrier only; the gradient through the QP
  (w.r.t. ``u_nom`` and both gains) agrees with finite differences;
* the config fields ``safety.cav_barrier`` / ``safety.lead_brake`` that select it.
"""

from __future__ import annotations

import contextlib
import math

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.errors import NoSuchExample
from torch import Tensor

from reference_layer import random_inputs
from safeplatoon.config import PlatoonConfig, build_config
from safeplatoon.loop.prediction import OraclePredictor, Prediction
from safeplatoon.loop.view import KIND_CAV, make_view
from safeplatoon.platoon.scenarios import HeadCommand
from safeplatoon.platoon.simulator import PlatoonSimulator, PlatoonState
from safeplatoon.safety import CBFLayer, SafetyConfig
from safeplatoon.safety.barriers import (
    BrakingBarrier,
    braking_cav_row,
    braking_h,
    braking_spacing,
    cap_gamma,
    cav_row_fn,
    paper_cav_row,
)
from safety_support import gather_slots, set_gains

D = torch.float64
TAU, A_MIN, A_MAX, DT = 0.3, -5.0, 5.0, 0.1
TOL = 1e-9  # metres; the proofs are exact, floating point leaves a few ulps (the layer's relax_tol
# is 1e-6 m/s)


class _Head:
    """Scenario stand-in, no follower override. ``mode="accel"``: the head applies ``a0 (B,)``
    (the simulator clips it to [a_min, a_max]); ``mode="velocity"``: the head's next velocity is
    ``max(0, v0 + dt a0)`` unclipped (a velocity-driven head, so ``a0 < a_min`` is possible)."""

    def __init__(self, a0: torch.Tensor, mode: str = "accel", dt: float = DT) -> None:
        self.a0, self.mode, self.dt = a0, mode, dt

    def head(self, k: int, v0: torch.Tensor) -> HeadCommand:
        a0 = self.a0.to(v0.dtype)
        if self.mode == "velocity":
            return HeadCommand("velocity", (v0 + self.dt * a0).clamp_min(0.0))
        return HeadCommand("accel", a0)

    def override(self, k: int, v: torch.Tensor) -> None:
        return None


def sim_step(s, v, v_l, u, a_l, *, dt=DT, dtype="float64", mode="velocity"):
    """One step of the real simulator for ``B`` platoons of (head, CAV 1, dummy CAV 2); the head
    (the vehicle ahead) at acceleration ``a_l`` (``mode`` as in :class:`_Head`)."""
    cfg = PlatoonConfig(n=2, cavs=[1, 2], dt=dt, a_min=A_MIN, a_max=A_MAX, tau=TAU, dtype=dtype)
    B = s.shape[0]
    sim = PlatoonSimulator(cfg, B)
    td = sim.dtype
    zero = torch.zeros(B, dtype=td)
    sim.state = PlatoonState(
        torch.stack([s.to(td), torch.full((B,), 100.0, dtype=td)], 1),
        torch.stack([v_l.to(td), v.to(td), v.to(td)], 1), torch.zeros(B, 3, dtype=td), 0,
    )
    nxt = sim.step(torch.stack([u.to(td), zero], 1), _Head(a_l, mode, dt))
    return nxt.s[:, 0], nxt.v[:, 1], nxt.v[:, 0]


def kw(lead_brake=-A_MIN, tau=TAU, dt=DT):
    return {"tau": tau, "a_min": A_MIN, "a_max": A_MAX, "lead_brake": lead_brake, "dt": dt}


def hkw(lead_brake=-A_MIN, tau=TAU, dt=DT):
    return {"tau": tau, "a_min": A_MIN, "lead_brake": lead_brake, "dt": dt}


def t(x, dtype=D):
    return torch.as_tensor(x, dtype=dtype)


def u_upper(row, gamma):
    """Largest u in [a_min, a_max] the row allows (Lg < 0: the row is u <= -(Lf + gamma h) / Lg)."""
    return (-(row.Lf + gamma * row.h) / row.Lg).clamp(A_MIN, A_MAX)


vel = st.one_of(st.just(0.0), st.floats(0.0, 30.0), st.sampled_from([0.25, 0.5, 1.5, 15.0, 30.0]))
margin = st.one_of(st.just(0.0), st.floats(0.0, 1.0), st.floats(0.0, 20.0))
brake = st.one_of(st.just(5.0), st.floats(1.0, 10.0))


@st.composite
def inside(draw):
    """A state inside the braking set, a leader acceleration in [-lead_brake, a_max], a gain
    with gamma dt <= 1, and a fraction picking u in the row's admissible interval."""
    lb = draw(brake)
    dt = draw(st.sampled_from([0.1, 0.1, 0.05, 0.2]))
    v, v_l, mar = draw(vel), draw(vel), draw(margin)
    s = float(braking_spacing(t(v), t(v_l), **hkw(lb, dt=dt))) + mar
    a_l = draw(st.one_of(st.sampled_from([-lb, A_MAX, 0.0]), st.floats(-lb, A_MAX)))
    gamma = draw(st.one_of(st.sampled_from([0.0, 1.0, 1.0 / dt]), st.floats(0.0, 1.0 / dt)))
    frac = draw(st.one_of(st.sampled_from([0.0, 1.0]), st.floats(0.0, 1.0)))
    return {"s": s, "v": v, "v_l": v_l, "lb": lb, "dt": dt, "a_l": a_l, "gamma": gamma, "frac": frac}


@settings(max_examples=300, deadline=None)
@given(inside())
def test_row_feasible_and_set_invariant_under_simulator(c):
    """(i) feasible at a_min (no relaxation), (ii) h_B(next) >= (1 - gamma dt) h_B >= 0 for every
    admissible u satisfying the row, (iii) the paper's h(next) >= 0."""
    s, v, v_l = t([c["s"]]), t([c["v"]]), t([c["v_l"]])
    k = kw(c["lb"], dt=c["dt"])
    row = braking_cav_row(s, v, v_l, **k)
    g = c["gamma"]
    assert float(row.h) >= -TOL
    assert float(row.Lg) < 0
    assert float(row.Lf + row.Lg * A_MIN + g * row.h) >= -TOL  # delta = 0: no relaxation
    u_hi = u_upper(row, g)
    u = A_MIN + c["frac"] * (u_hi - A_MIN)
    assert float(row.Lf + row.Lg * u + g * row.h) >= -TOL
    s1, v1, vl1 = sim_step(s, v, v_l, u, t([c["a_l"]]), dt=c["dt"])
    hb1 = braking_h(s1, v1, vl1, **hkw(c["lb"], dt=c["dt"]))
    assert float(hb1) >= (1 - g * c["dt"]) * float(row.h) - TOL
    assert float(hb1) >= -TOL
    assert float(s1 - TAU * v1) >= -TOL  # paper h
    assert float(s1) >= -TOL  # no collision


@settings(max_examples=300, deadline=None)
@given(inside(), st.floats(0.0, 1.0))
def test_exact_row_at_its_gain(c, shrink):
    """The row built for the layer's gain (``gamma=``): feasible at a_min, admits exactly
    [a_min, u_bar] with phi(u_bar) = target (or u_bar = a_max), never less than the chord admits,
    and keeps the set invariant, also when applied with any smaller gain."""
    s, v, v_l = t([c["s"]]), t([c["v"]]), t([c["v_l"]])
    dt, g = c["dt"], c["gamma"]
    k = kw(c["lb"], dt=dt)
    row = braking_cav_row(s, v, v_l, **k, gamma=t([g]))
    chord = braking_cav_row(s, v, v_l, **k)
    assert torch.equal(row.h, chord.h) and float(row.Lg) < 0
    assert float(row.Lf + row.Lg * A_MIN + g * row.h) >= -TOL
    u_bar = u_upper(row, g)
    assert float(u_bar) >= float(u_upper(chord, g)) - 1e-9
    target = (1 - g * dt) * float(row.h)
    worst = t([-c["lb"]])
    if float(u_bar) < A_MAX - 1e-6 and float(u_bar) > max(A_MIN, -c["v"] / dt) + 1e-6:  # tight
        s1, v1, vl1 = sim_step(s, v, v_l, u_bar + 1e-6, worst, dt=dt)
        assert float(braking_h(s1, v1, vl1, **hkw(c["lb"], dt=dt))) < target
    g2 = g * shrink  # any smaller gain
    u = A_MIN + c["frac"] * (u_upper(row, g2) - A_MIN)
    s1, v1, vl1 = sim_step(s, v, v_l, u, t([c["a_l"]]), dt=dt)
    hb1 = float(braking_h(s1, v1, vl1, **hkw(c["lb"], dt=dt)))
    assert hb1 >= (1 - g2 * dt) * float(row.h) - TOL and hb1 >= -TOL
    assert float(s1 - TAU * v1) >= -TOL


def test_exact_row_matches_bisection_on_the_simulator():
    """Independent check of u_bar: bisection on phi(u) = h_B(simulated next state) >= target."""
    g = torch.Generator().manual_seed(11)
    B = 3000
    r = lambda lo, hi: lo + (hi - lo) * torch.rand(B, generator=g, dtype=D)  # noqa: E731
    v = r(0, 30)
    v[:300] = r(0, 0.6)[:300]
    v_l = (v - r(-3, 8)).clamp_min(0.0)
    s = braking_spacing(v, v_l, **hkw()) + r(0, 3)
    gamma = r(0, 1 / DT)
    row = braking_cav_row(s, v, v_l, **kw(), gamma=gamma)
    target = (1 - gamma * DT) * row.h
    worst = torch.full((B,), A_MIN, dtype=D)

    def phi(u):
        s1, v1, vl1 = sim_step(s, v, v_l, u, worst)
        return braking_h(s1, v1, vl1, **hkw())

    lo, hi = torch.full((B,), A_MIN, dtype=D), torch.full((B,), A_MAX, dtype=D)
    top = phi(hi) >= target
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        ok = phi(mid) >= target
        lo, hi = torch.where(ok, mid, lo), torch.where(ok, hi, mid)
    ref = torch.where(top, hi, lo)
    assert torch.allclose(u_upper(row, gamma), ref, atol=1e-9, rtol=0)


@pytest.mark.parametrize("dtype,tol", [("float64", 1e-9), ("float32", 2e-3)])
def test_invariance_batched_random(dtype, tol):
    """The same three properties on 20000 random states at once (leading batch dims, both dtypes)."""
    g = torch.Generator().manual_seed(7)
    td = {"float64": torch.float64, "float32": torch.float32}[dtype]
    B = 20000
    r = lambda lo, hi: lo + (hi - lo) * torch.rand(B, generator=g, dtype=D)  # noqa: E731
    v, v_l = r(0, 30), r(0, 30)
    v[:500] = 0.0
    v_l[500:1000] = 0.0
    s = braking_spacing(v, v_l, **hkw()) + r(0, 5) * (torch.rand(B, generator=g) < 0.8)
    gamma, a_l = r(0, 1 / DT), r(-5, 5)
    s, v, v_l, gamma = (x.to(td) for x in (s, v, v_l, gamma))
    row = braking_cav_row(s, v, v_l, **kw())
    assert row.h.dtype == td and torch.isfinite(torch.stack(row)).all()
    assert (row.Lg < 0).all()
    assert (row.Lf + row.Lg * A_MIN + gamma * row.h >= -tol).all()
    u = A_MIN + r(0, 1).to(td) * (u_upper(row, gamma) - A_MIN)
    s1, v1, vl1 = sim_step(s, v, v_l, u, a_l, dtype=dtype, mode="accel")
    hb1 = braking_h(s1, v1, vl1, **hkw())
    assert (hb1 >= (1 - gamma * DT) * row.h - tol).all()
    assert (s1 - TAU * v1 >= -tol).all()
    if dtype == "float32":  # agrees with the float64 evaluation of the same state
        ref = braking_cav_row(s.double(), v.double(), v_l.double(), **kw())
        for a, b in zip(row, ref, strict=True):
            assert torch.allclose(a.double(), b, atol=5e-3, rtol=1e-4)


@settings(max_examples=200, deadline=None)
@given(vel, vel, margin, brake)
def test_chord_below_phi_and_exact_at_bounds(v, v_l, mar, lb):
    """The row is the chord of phi(u) = h_B(next state, vehicle ahead at -lead_brake) through
    u_0 = max(a_min, -v/dt) and a_max: below phi on [u_0, a_max] (concavity), equal to it at both
    ends; on [a_min, u_0] phi is constant (the floor) and >= h_B; phi is concave, non-increasing."""
    s = float(braking_spacing(t(v), t(v_l), **hkw(lb))) + mar
    row = braking_cav_row(t(s), t(v), t(v_l), **kw(lb))
    u_0 = max(A_MIN, -v / DT)
    u = torch.cat([torch.linspace(A_MIN, u_0, 41, dtype=D), torch.linspace(u_0, A_MAX, 201, dtype=D)])
    B = u.numel()
    s1, v1, vl1 = sim_step(t([s] * B), t([v] * B), t([v_l] * B), u, torch.full((B,), -lb, dtype=D))
    phi = braking_h(s1, v1, vl1, **hkw(lb))
    chord = row.h + DT * (row.Lf + row.Lg * u)
    lo, hi = phi[:41], phi[41:]
    assert ((lo - lo[0]).abs() <= TOL).all() and float(lo[0]) >= float(row.h) - TOL
    assert (chord[41:] <= hi + TOL).all()
    assert abs(float(chord[41] - hi[0])) <= TOL and abs(float(chord[-1] - hi[-1])) <= TOL
    assert (hi[2:] - 2 * hi[1:-1] + hi[:-2] <= TOL).all()  # concave (uniform grid)
    assert (phi[1:] <= phi[:-1] + TOL).all()  # non-increasing in u


@settings(max_examples=100, deadline=None)
@given(vel, margin, brake, st.floats(0.0, 1.0 / DT))
def test_standing_ego_may_stay_standing(v_l, mar, lb, gamma):
    """At v = 0 inside the set, u = 0 satisfies the row (the pivot u_0 = 0; a chord through a_min
    would demand braking at standstill when h_B is small)."""
    s = float(braking_spacing(t(0.0), t(v_l), **hkw(lb))) + mar
    row = braking_cav_row(t(s), t(0.0), t(v_l), **kw(lb))
    assert float(row.Lf + gamma * row.h) >= -TOL


def _simulated_braking_min(s, v, v_l, lb, steps):
    """Reference h_B: run the real simulator with the head at -lead_brake (clipped at a_min by the
    simulator, so only lb <= |a_min| here) and the ego at a_min; min of s - tau v over the run."""
    cfg = PlatoonConfig(n=2, cavs=[1, 2], dt=DT, a_min=A_MIN, a_max=A_MAX, tau=TAU)
    B = s.shape[0]
    sim = PlatoonSimulator(cfg, B)
    sim.state = PlatoonState(
        torch.stack([s, torch.full((B,), 1e3, dtype=D)], 1), torch.stack([v_l, v, v], 1),
        torch.zeros(B, 3, dtype=D), 0,
    )
    best = s - TAU * v
    head, u = _Head(torch.full((B,), -lb, dtype=D)), torch.full((B, 2), A_MIN, dtype=D)
    for _ in range(steps):
        st_ = sim.step(u, head)
        best = torch.minimum(best, st_.s[:, 0] - TAU * st_.v[:, 1])
    return best


@pytest.mark.parametrize("lb", [5.0, 3.0, 1.5])
def test_h_B_is_the_minimum_along_the_simulated_braking(lb):
    g = torch.Generator().manual_seed(3)
    B = 4000
    v, v_l = 30 * torch.rand(B, generator=g, dtype=D), 30 * torch.rand(B, generator=g, dtype=D)
    v[:100], v_l[100:200] = 0.0, 0.0
    s = 60 * torch.rand(B, generator=g, dtype=D)
    ref = _simulated_braking_min(s, v, v_l, lb, steps=math.ceil(30 / (lb * DT)) + 5)
    assert torch.allclose(braking_h(s, v, v_l, **hkw(lb)), ref, atol=1e-9, rtol=0)


@pytest.mark.parametrize("tau,dt", [(0.3, 0.1), (0.3, 0.05), (1.0, 0.1), (0.1, 0.1)])
@pytest.mark.parametrize("v", [0.0, 0.3, 0.5, 1.5, 1.7, 7.3, 15.0, 29.99])
def test_standing_leader_closed_form(v, tau, dt):
    """v_l = 0, ego at b = |a_min| (tau >= dt): the terms decrease while e_m > tau b and increase
    after, so the minimum is at m* = max(0, ceil((v - tau b) / (b dt))):
    h_B = s - dt (m* v - b dt m* (m* - 1) / 2) - tau (v - m* b dt)."""
    b, s = -A_MIN, 40.0
    ms = max(0, math.ceil((v - tau * b) / (b * dt) - 1e-12))
    expect = s - dt * (ms * v - b * dt * ms * (ms - 1) / 2) - tau * (v - ms * b * dt)
    got = braking_h(t(s), t(v), t(0.0), tau=tau, a_min=A_MIN, lead_brake=5.0, dt=dt)
    assert float(got) == pytest.approx(expect, abs=1e-10)
    # and the continuous-time limit s - v^2 / (2b) - tau^2 b / 2 (for v > tau b) to O(v dt)
    if v > tau * b:
        assert float(got) == pytest.approx(s - v * v / (2 * b) - tau * tau * b / 2, abs=v * dt)


@settings(max_examples=300, deadline=None)
@given(vel, vel, st.floats(0.0, 50.0), brake, st.floats(0.0, 5.0), st.floats(0.0, 5.0))
def test_h_B_bounds_and_monotonicity(v, v_l, s, lb, dvl, dv):
    """(P1) h_B <= h; h_B == h when the vehicle ahead is no slower and brakes as the ego can;
    (P2) non-decreasing in v_l, non-increasing in v, slope 1 in s."""
    hb = lambda s_, v_, vl_, b=lb: float(braking_h(t(s_), t(v_), t(vl_), **hkw(b)))  # noqa: E731
    h = s - TAU * v
    assert hb(s, v, v_l) <= h + TOL
    if v_l >= v:
        assert hb(s, v, v_l, -A_MIN) == pytest.approx(h, abs=TOL)
    assert hb(s, v, v_l + dvl) >= hb(s, v, v_l) - TOL
    assert hb(s, v + dv, v_l) <= hb(s, v, v_l) + TOL
    assert hb(s + 1.25, v, v_l) == pytest.approx(hb(s, v, v_l) + 1.25, abs=TOL)


def test_lead_brake_harder_than_ego_costs_gap_at_equilibrium():
    v = t(15.0)
    assert float(braking_spacing(v, v, **hkw(5.0))) == pytest.approx(TAU * 15.0, abs=1e-12)
    assert float(braking_spacing(v, v, **hkw(3.0))) == pytest.approx(TAU * 15.0, abs=1e-12)
    harder = float(braking_spacing(v, v, **hkw(8.0)))
    # By hand (dt = 0.1, b_e dt = 0.5, b_l dt = 0.8): the increment of s_m - tau e_m is
    # dt (w_m - e_m) + tau b_e dt while the ego moves, >= 0 iff e_m - w_m <= tau b_e = 1.5: up
    # for m < 6 (e - w = 0.3 m), then down. The leader stops after 19 steps (sum of w_i =
    # 19 * 15 - 0.8 * 171 = 148.2); then w = 0 and the increment is >= 0 from e_m <= 1.5, i.e.
    # m = 27 (sum_{i<27} e_i = 27 * 15 - 0.5 * 351 = 229.5). S_B = max(tau v, dt (229.5 - 148.2)
    # + tau * 1.5) = max(4.5, 8.13 + 0.45) = 8.58 (continuous time: v^2 / 2 (1/b_e - 1/b_l) = 8.44).
    assert harder == pytest.approx(8.58, abs=1e-12)


def test_rows_coincide_near_equilibrium_and_shapes():
    """At v = v_l >= b_e dt (b_l = b_e) the braking row is the paper's row; leading batch dims
    broadcast; Lf and Lg do not depend on s."""
    v = torch.linspace(0.5, 30.0, 60, dtype=D).reshape(3, 4, 5)
    s = 20.0 + torch.zeros_like(v)
    b, p = braking_cav_row(s, v, v, **kw()), paper_cav_row(s, v, v, **kw())
    for x, y in zip(b, p, strict=True):
        assert x.shape == (3, 4, 5)
        assert torch.allclose(x, y, atol=1e-12, rtol=0)
    v_l = torch.rand(3, 4, 5, dtype=D, generator=torch.Generator().manual_seed(0)) * 30
    r1, r2 = braking_cav_row(s, v, v_l, **kw()), braking_cav_row(s + 7.0, v, v_l, **kw())
    assert torch.equal(r1.Lf, r2.Lf) and torch.equal(r1.Lg, r2.Lg)
    assert torch.equal(r1.h, braking_h(s, v, v_l, **hkw()))
    r3 = braking_cav_row(t(20.0), v, t(10.0), **kw())  # scalar s and v_l broadcast
    assert r3.h.shape == (3, 4, 5)


def test_paper_barrier_needs_relaxation_inside_its_set():
    """Counter-test: states with h >= 0 where no u >= a_min satisfies the paper row, and from which
    the paper's h goes negative for every admissible u when the vehicle ahead brakes at a_min;
    the braking barrier puts such states outside its set (h_B < 0)."""
    s, v, v_l = t([4.5]), t([15.0]), t([10.0])  # h = 0, closing at 5 m/s
    p = paper_cav_row(s, v, v_l, **kw())
    assert float(p.h) == pytest.approx(0.0, abs=1e-12)
    assert float(p.Lf + p.Lg * A_MIN + 1.0 * p.h) < 0  # infeasible even at full braking
    u = torch.linspace(A_MIN, A_MAX, 11, dtype=D)
    s1, v1, _ = sim_step(s.expand(11), v.expand(11), v_l.expand(11), u, torch.full((11,), A_MIN, dtype=D))
    assert (s1 - TAU * v1 < 0).all()
    assert float(braking_h(s, v, v_l, **hkw())) < 0

    # hypothesis finds such states in the paper's set (h >= 0) for any gain in [0, 1/dt]
    from hypothesis import find

    def bad(x):
        sv, vv, vl, gg = x
        row = paper_cav_row(t(sv), t(vv), t(vl), **kw())
        return float(row.h) >= 0 and float(row.Lf + row.Lg * A_MIN + gg * row.h) < 0

    found = find(st.tuples(st.floats(0, 60), vel, vel, st.floats(0, 1 / DT)), bad,
                 settings=settings(max_examples=2000, database=None))
    assert bad(found)


def test_braking_barrier_has_no_such_state():
    """The complementary search: hypothesis finds no state of the braking set needing relaxation."""
    from hypothesis import find

    def bad(x):
        vv, vl, mar, gg, lb = x
        sv = float(braking_spacing(t(vv), t(vl), **hkw(lb))) + mar
        row = braking_cav_row(t(sv), t(vv), t(vl), **kw(lb))
        return float(row.Lf + row.Lg * A_MIN + gg * row.h) < -TOL

    with pytest.raises(NoSuchExample):
        find(st.tuples(vel, vel, margin, st.floats(0, 1 / DT), brake), bad,
             settings=settings(max_examples=500, database=None))


def test_gamma_dt_above_one_breaks_invariance_and_cap_restores_it():
    s = braking_spacing(t(15.0), t(10.0), **hkw()) + 1.0  # h_B = 1
    v, v_l = t(15.0), t(10.0)
    row = braking_cav_row(s, v, v_l, **kw())
    gamma = t(2.0 / DT)
    assert float(row.Lf + row.Lg * A_MIN + gamma * row.h) >= 0  # still feasible at a_min ...
    s1, v1, vl1 = sim_step(s[None], v[None], v_l[None], u_upper(row, gamma)[None], t([A_MIN]))
    assert float(braking_h(s1, v1, vl1, **hkw())) < 0  # ... but the set is left
    g_c = cap_gamma(gamma, DT)
    assert float(g_c) == pytest.approx(1 / DT)
    s1, v1, vl1 = sim_step(s[None], v[None], v_l[None], u_upper(row, g_c)[None], t([A_MIN]))
    assert float(braking_h(s1, v1, vl1, **hkw())) >= -TOL


def test_bad_input_is_refused_in_one_line():
    x = t([1.0])
    cases = [
        (lambda: braking_h(x, x, x, tau=0.0, a_min=-5.0, lead_brake=5.0, dt=0.1), "tau"),
        (lambda: braking_h(x, x, x, tau=0.3, a_min=5.0, lead_brake=5.0, dt=0.1), "a_min"),
        (lambda: braking_h(x, x, x, tau=0.3, a_min=-5.0, lead_brake=0.0, dt=0.1), "lead_brake"),
        (lambda: braking_h(x, x, x, tau=0.3, a_min=-5.0, lead_brake=5.0, dt=float("nan")), "dt"),
        (lambda: braking_cav_row(x, x, x, **{**kw(), "a_max": -1.0}), "a_max"),
        (lambda: braking_h(x, t([float("nan")]), x, **hkw()), "'v'"),
        (lambda: braking_h(x, x, t([-0.1]), **hkw()), "'v'"),
        (lambda: braking_h(x, t([1e9]), x, **hkw()), "'v'"),
        (lambda: cav_row_fn("cbf"), "safety.cav_barrier"),
    ]
    for fn, field in cases:
        with pytest.raises(ValueError) as ei:
            fn()
        msg = str(ei.value)
        assert field in msg and "\n" not in msg
    assert cav_row_fn("braking") is braking_cav_row and cav_row_fn("paper") is paper_cav_row
    empty = torch.zeros(0, dtype=D)
    assert braking_cav_row(empty, empty, empty, **kw()).h.shape == (0,)


# ----------------------------------------------------------------------------- behind the layer
LAYOUTS = [{}, {"n": 9, "cavs": [2, 4, 5, 8], "comm_ahead": 2, "comm_behind": 3}]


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
