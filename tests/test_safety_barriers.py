"""Tests of safety/barriers.py: the braking-aware CAV barrier against the simulator it is built for.

Every next state comes from the project's own :class:`PlatoonSimulator` (forward Euler, clip,
velocity floor): vehicle 0 (the head, acceleration-driven) is the vehicle ahead, CAV 1 the ego.
"""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.errors import NoSuchExample

from safeplatoon.config import PlatoonConfig
from safeplatoon.platoon.scenarios import HeadCommand
from safeplatoon.platoon.simulator import PlatoonSimulator, PlatoonState
from safeplatoon.safety.barriers import (
    braking_cav_row,
    braking_h,
    braking_spacing,
    cap_gamma,
    cav_row_fn,
    paper_cav_row,
)

D = torch.float64
TAU, A_MIN, A_MAX, DT = 0.3, -5.0, 5.0, 0.1
TOL = 1e-9  # metres; the proofs are exact, floating point leaves a few ulps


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
