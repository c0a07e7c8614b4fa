"""The classical CTH-ACC baseline (:class:`safeplatoon.loop.controllers.LinearController`): the closed
loop against the analytic solution of the discretised linear system, the equilibrium fixed point,
the actuator bounds, batched == single, and behind each safety layer."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import Tensor

from safeplatoon.config import Config, ConfigError, PlatoonConfig, build_config
from safeplatoon.config.linear import LinearConfig
from safeplatoon.loop.controllers import LinearController
from safeplatoon.loop.rollout import run
from safeplatoon.loop.view import Layout, make_view
from safeplatoon.platoon.scenarios import Scenario
from safeplatoon.platoon.simulator import PlatoonSimulator
from safeplatoon.safety.controller import SafeController, with_safety

D = torch.float64


def closed_loop(pc: PlatoonConfig, lc: LinearConfig, s1: Tensor, v1: Tensor, steps: int) -> tuple:
    """One CAV (vehicle 1) behind a head at constant v*; returns s_1, v_1 over ``steps + 1`` steps."""
    B = s1.shape[0]
    sim = PlatoonSimulator(pc, B, seed=0)
    sim.state.s[:, 0], sim.state.v[:, 1] = s1, v1
    scen = Scenario("brake", pc, B, magnitude=0.0)  # a_0 = 0: head at constant v*
    ctrl, lay = LinearController(pc, lc), Layout.from_config(pc)
    ss, vs = [sim.state.s[:, 0].clone()], [sim.state.v[:, 1].clone()]
    for _ in range(steps):
        sim.step(ctrl.act(make_view(lay, sim.state, pc.dt)), scen)
        ss.append(sim.state.s[:, 0].clone())
        vs.append(sim.state.v[:, 1].clone())
    return torch.stack(ss).numpy(), torch.stack(vs).numpy()


@settings(max_examples=12, deadline=None)
@given(
    k_s=st.floats(0.05, 1.0), k_v=st.floats(0.0, 1.0), T_h=st.floats(0.5, 1.3),
    dx=st.floats(-4.0, 4.0), dy=st.floats(-1.5, 1.5),
)
def test_response_is_the_discretised_second_order_system(
    k_s: float, k_v: float, T_h: float, dx: float, dy: float
) -> None:
    """Behind a constant-speed head, ``z_k = (s - s_des(v*), v - v*)`` obeys ``z_{k+1} = M z_k`` with
    ``M = I + dt A``, ``A = [[0, -1], [k_s, -(k_s T_h + k_v)]]``; its eigenvalues are
    ``1 + dt lambda`` with ``lambda`` the roots of ``lambda^2 + (k_s T_h + k_v) lambda + k_s``, and
    ``z_k = V diag(mu^k) V^-1 z_0`` (checked to 1e-9 as long as no bound is active)."""
    pc = PlatoonConfig(n=2, cavs=[1])
    lc = LinearConfig(k_s=k_s, k_v=k_v, time_headway=T_h)
    steps, dt = 300, pc.dt
    s, v = closed_loop(pc, lc, torch.tensor([20.0 + dx], dtype=D), torch.tensor([15.0 + dy], dtype=D), steps)
    lam = np.roots([1.0, k_s * T_h + k_v, k_s]).astype(complex)
    A = np.array([[0.0, -1.0], [k_s, -(k_s * T_h + k_v)]])
    if abs(lam[0] - lam[1]) < 1e-6:  # repeated root: no eigenbasis, use the matrix power
        z = np.stack([np.linalg.matrix_power(np.eye(2) + dt * A, k) @ [dx, dy] for k in range(steps + 1)])
    else:
        mu = 1.0 + dt * lam
        Vec = np.stack([[1.0, 1.0], -lam / 1.0], axis=0).astype(complex)  # A v = lam v: v = (1, -lam)
        np.testing.assert_allclose(A @ Vec, Vec * lam, atol=1e-12)
        c = np.linalg.solve(Vec, np.array([dx, dy], dtype=complex))
        k = np.arange(steps + 1)[:, None]
        z = ((mu[None, :] ** k) * c[None, :]) @ Vec.T
        assert np.abs(z.imag).max() < 1e-9
        z = z.real
    u = k_s * (z[:, 0] - T_h * z[:, 1]) - k_v * z[:, 1]
    if np.abs(u).max() > 5.0 or (15.0 + z[:, 1]).min() <= 0:
        return  # a bound would be active; the linear solution no longer applies
    np.testing.assert_allclose(s[:, 0] - 20.0, z[:, 0], atol=1e-9)
    np.testing.assert_allclose(v[:, 0] - 15.0, z[:, 1], atol=1e-9)


def test_default_gains_converge_with_the_characteristic_roots() -> None:
    """Milanés & Shladover's gains: continuous roots -0.1615 +- 0.4516i; the error decays with
    ``|1 + dt lambda|^k`` and oscillates with angle ``arg(1 + dt lambda)`` per step."""
    pc = PlatoonConfig(n=2, cavs=[1])
    s, _ = closed_loop(pc, LinearConfig(), torch.tensor([25.0], dtype=D), torch.tensor([15.0], dtype=D), 1000)
    lam = complex(-0.1615, math.sqrt(0.23 - 0.1615**2))
    mu = 1 + 0.1 * lam
    # x_k = 2 Re(c mu^k), c = x_0 (1 + i Re(mu - 1) / Im(mu)) / 2 from x_0 = 5, y_0 = 0 (x_1 = x_0)
    x = s[:, 0] - 20.0
    c = 5.0 * (1 + 1j * (mu.real - 1) / mu.imag) / 2
    k = np.arange(1001)
    np.testing.assert_allclose(x, 2 * (c * mu**k).real, atol=1e-6)  # 4-digit roots: 1e-6 over 100 s
    envelope = 2 * abs(c) * abs(mu) ** k
    assert np.all(np.abs(x) <= envelope + 1e-6) and envelope[-1] < 2e-6  # decays at |mu| per step
    # zero crossings of the error come every pi / arg(mu) steps
    cross = np.nonzero(np.diff(np.sign(x[:400])))[0]
    spacing = np.diff(cross).mean()
    assert spacing == pytest.approx(math.pi / np.angle(mu), abs=1.0)


def test_equilibrium_is_a_fixed_point_of_the_paper_platoon() -> None:
    """At (s*, v*) every CAV commands 0; with FVD HDVs and the head at v* nothing moves."""
    cfg = build_config({"scenario": {"name": "brake", "magnitude": 0.0}, "platoon": {"steps": 500}})
    ctrl = LinearController(cfg.platoon, cfg.linear)
    assert ctrl.s_0 == pytest.approx(20.0 - 1.1 * 15.0)
    res = run(cfg, ctrl, batch_size=2, record=True)
    tr = res.trajectory
    assert tr is not None
    assert torch.allclose(tr.s, torch.full_like(tr.s, 20.0), atol=1e-10)
    assert torch.allclose(tr.v, torch.full_like(tr.v, 15.0), atol=1e-10)


@settings(max_examples=30, deadline=None)
@given(
    s=st.lists(st.floats(0.1, 200.0), min_size=6, max_size=6),
    v=st.lists(st.floats(0.0, 40.0), min_size=6, max_size=6),
    vp=st.lists(st.floats(0.0, 40.0), min_size=6, max_size=6),
)
def test_actuator_bounds_and_the_law(s: list[float], v: list[float], vp: list[float]) -> None:
    pc = PlatoonConfig(n=2, cavs=[1], a_min=-3.0, a_max=2.0)
    ctrl = LinearController(pc, LinearConfig(k_s=0.5, k_v=0.3, time_headway=1.0, standstill=2.0))
    lay = Layout.from_config(pc)
    B = len(s)
    st_ = PlatoonSimulator(pc, B).state
    st_.s[:, 0] = torch.tensor(s, dtype=D)
    st_.v[:, 0], st_.v[:, 1] = torch.tensor(vp, dtype=D), torch.tensor(v, dtype=D)
    u = ctrl.act(make_view(lay, st_, pc.dt))[:, 0]
    for b in range(B):
        raw = 0.5 * (s[b] - 2.0 - 1.0 * v[b]) + 0.3 * (vp[b] - v[b])
        assert float(u[b]) == pytest.approx(min(max(raw, -3.0), 2.0), abs=1e-12)


def test_batched_equals_single() -> None:
    """Five platoons under different brake magnitudes, batched, equal the five runs alone, bitwise."""
    cfg = build_config({"scenario": {"name": "brake"}, "platoon": {"steps": 300}})
    mags = torch.tensor([0.5, 1.0, 3.0, 5.0, 8.0], dtype=D)
    pc = cfg.platoon

    def once(m: Tensor) -> Tensor:
        scen = Scenario("brake", pc, m.shape[0], magnitude=m, duration=4.0, start=1.0)
        return run(cfg, LinearController(pc, cfg.linear), batch_size=m.shape[0], scenario=scen,
                   record=True).trajectory.s  # type: ignore[union-attr]

    batched = once(mags)
    for b in range(5):
        assert torch.equal(batched[:, b], once(mags[b : b + 1])[:, 0])


@pytest.mark.parametrize("mode", ["noncoop", "coop", "coop-cp"])
def test_behind_each_safety_layer(mode: str) -> None:
    """``with_safety`` puts the baseline behind the layer: every step's ``u - u_safe`` is the
    baseline's own command, and the run stays finite (scenario 2, HDV 5 at +2.5 for 4.5 s)."""
    cfg = build_config({"scenario": {"name": "hdv-accel"}, "safety": {"mode": mode},
                        "platoon": {"steps": 200}})
    pc = cfg.platoon
    ctrl = with_safety(LinearController(pc, cfg.linear), cfg)
    assert isinstance(ctrl, SafeController) and ctrl.name == f"linear+{mode}"
    sim = PlatoonSimulator(pc, 3)
    scen = Scenario("hdv-accel", pc, 3, magnitude=torch.tensor([1.0, 2.5, 4.0], dtype=D),
                    duration=4.5, start=1.0, vehicle=5)
    lay, base = Layout.from_config(pc), LinearController(pc, cfg.linear)
    ctrl.reset(3)
    for _ in range(pc.steps):
        view = make_view(lay, sim.state, pc.dt)
        u = ctrl.act(view)
        assert ctrl.last is not None
        assert torch.allclose(ctrl.last.u - ctrl.last.u_safe, base.act(view), atol=1e-12)
        assert torch.isfinite(u).all()
        sim.step(u, scen)
    assert set(ctrl.stats()) >= {"relaxed_steps", "interventions", "qp_failures"}


def test_no_layer_leaves_it_alone_and_bad_headway_is_refused() -> None:
    cfg = Config()
    base = LinearController(cfg.platoon, cfg.linear)
    assert with_safety(base, cfg) is base
    with pytest.raises(ConfigError, match=r"field 'linear\.time_headway'"):
        LinearController(cfg.platoon, LinearConfig(time_headway=1.5))
    with pytest.raises(ConfigError, match=r"field 'linear\.k_s'"):
        build_config({"linear": {"k_s": -1.0}})
    assert LinearController(cfg.platoon, LinearConfig(time_headway=1.5, standstill=0.0)).s_0 == 0.0
