"""``platoon.integrator`` (euler | semi-implicit) of the native simulator against closed forms."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from safeplatoon.config import ConfigError, PlatoonConfig, build_config
from safeplatoon.loop.controllers import CarFollowingController
from safeplatoon.loop.rollout import run
from safeplatoon.loop.view import Layout, make_view
from safeplatoon.platoon.scenarios import Scenario
from safeplatoon.platoon.simulator import PlatoonSimulator, PlatoonState

D = torch.float64


def _head_braking_run(
    integrator: str, a: float, dt: float, steps: int
) -> tuple[list[float], list[list[float]]]:
    """All-CAV platoon (n = 2, commanded 0) behind a head braking at ``-a`` from ``t = 0``."""
    pc = PlatoonConfig(n=2, cavs=[1, 2], dt=dt, steps=steps, integrator=integrator)  # type: ignore[arg-type]
    sim = PlatoonSimulator(pc, 1)
    scen = Scenario("brake", pc, 1, magnitude=a, duration=steps * dt + 1.0, start=0.0)
    u = torch.zeros(1, 2, dtype=D)
    v0 = [sim.state.v[0, 0].item()]
    s = [sim.state.s[0].tolist()]
    for _ in range(steps):
        st_ = sim.step(u, scen)
        v0.append(st_.v[0, 0].item())
        s.append(st_.s[0].tolist())
    return v0, s


@settings(max_examples=25, deadline=None)
@given(a=st.floats(0.5, 5.0), dt=st.sampled_from([0.05, 0.1, 0.2]))
def test_constant_deceleration_head_closed_forms(a: float, dt: float) -> None:
    """Head at ``-a`` from ``v* = 15``, followers at constant ``v*``: with ``K`` the last step
    before the head stops, ``v_0(k) = max(v* - a dt k, 0)`` and

    - euler:          ``s_1(k) = s* + dt sum_{j=0}^{k-1} (v_0(j) - v*)``
      (``= s* - a dt^2 k (k - 1) / 2`` while the head moves),
    - semi-implicit:  ``s_1(k) = s* + dt sum_{j=1}^{k} (v_0(j) - v*)``
      (``= s* - a dt^2 k (k + 1) / 2`` while the head moves);

    ``s_2`` stays ``s*``."""
    v_star, s_star = 15.0, 20.0
    steps = int(1.2 * v_star / (a * dt)) + 2  # past the head's stop
    for integ in ("euler", "semi-implicit"):
        v0, s = _head_braking_run(integ, a, dt, steps)
        v_ref = [v_star]
        for _ in range(steps):
            v_ref.append(max(v_ref[-1] - dt * a, 0.0))
        assert v0 == pytest.approx(v_ref, abs=1e-12)
        for k in range(steps + 1):
            js = range(k) if integ == "euler" else range(1, k + 1)
            expect = s_star + dt * sum(v_ref[j] - v_star for j in js)
            assert s[k][0] == pytest.approx(expect, abs=1e-9)
            assert s[k][1] == pytest.approx(s_star, abs=1e-12)
            if a * dt * k <= v_star - 1e-9:  # head still moving: the closed forms
                quad = k * (k - 1) if integ == "euler" else k * (k + 1)
                assert s[k][0] == pytest.approx(s_star - a * dt * dt * quad / 2, abs=1e-9)


@pytest.mark.parametrize("integrator", ["euler", "semi-implicit"])
@pytest.mark.parametrize("model", ["fvd", "ovm", "idm"])
def test_equilibrium_is_fixed_point_under_both(integrator: str, model: str) -> None:
    pc = PlatoonConfig(hdv_model=model, integrator=integrator)  # type: ignore[arg-type]
    sim = PlatoonSimulator(pc, 2)
    scen = Scenario("brake", pc, 2)  # magnitude 0: the head keeps v*
    ctrl = CarFollowingController(pc.model_copy(update={"m1_model": model}))
    layout = Layout.from_config(pc)
    for _ in range(300):
        sim.step(ctrl.act(make_view(layout, sim.state, pc.dt)), scen)
    assert (sim.state.s - 20.0).abs().max() < 1e-9
    assert (sim.state.v - 15.0).abs().max() < 1e-9


@pytest.mark.parametrize("integrator", ["euler", "semi-implicit"])
def test_drawn_idm_equilibrium_is_fixed_point_under_both(integrator: str) -> None:
    cfg = build_config({"platoon": {"integrator": integrator, "cavs": []},
                        "drivers": {"population": "heterogeneous", "heterogeneous_model": "idm"}})
    sim = PlatoonSimulator(cfg.platoon, 4, seed=3, drivers=cfg.drivers)
    sim.reset()
    s0 = sim.state.s.clone()
    assert (s0 - 20.0).abs().max() > 0.5  # drawn: not the paper's s*
    scen = Scenario("brake", cfg.platoon, 4)
    u = torch.zeros(4, 0, dtype=D)
    for _ in range(300):
        sim.step(u, scen)
    assert (sim.state.s - s0).abs().max() < 1e-9
    assert (sim.state.v - 15.0).abs().max() < 1e-9


def test_default_is_euler_and_semi_implicit_differs() -> None:
    base = {"scenario": {"name": "brake"}, "platoon": {"steps": 200}}
    cfg_def = build_config(base)
    assert cfg_def.platoon.integrator == "euler"
    cfg_eul = build_config(base | {"platoon": {"steps": 200, "integrator": "euler"}})
    cfg_semi = build_config(base | {"platoon": {"steps": 200, "integrator": "semi-implicit"}})
    ctrl = CarFollowingController(cfg_def.platoon)
    r_def = run(cfg_def, ctrl, record=True).trajectory
    r_eul = run(cfg_eul, ctrl, record=True).trajectory
    r_semi = run(cfg_semi, ctrl, record=True).trajectory
    assert r_def is not None and r_eul is not None and r_semi is not None
    assert torch.equal(r_def.s, r_eul.s) and torch.equal(r_def.v, r_eul.v)
    # same velocity rule, positions one step apart: the spacings differ by O(dt^2 a)
    assert (r_semi.s - r_eul.s).abs().max() > 1e-3


def test_semi_implicit_step_is_positions_with_new_velocities() -> None:
    """One step from an arbitrary state: ``s(k+1) - s(k) = dt (v_prev(k+1) - v(k+1))``."""
    pc = PlatoonConfig(integrator="semi-implicit", hdv_model="idm")
    sim = PlatoonSimulator(pc, 5)
    g = torch.Generator().manual_seed(0)
    s = 10.0 + 20.0 * torch.rand(5, pc.n, generator=g, dtype=D)
    v = 5.0 + 20.0 * torch.rand(5, pc.n + 1, generator=g, dtype=D)
    sim.reset(PlatoonState(s, v, torch.zeros_like(v), 0))
    u = torch.tensor([[1.0, -2.0]], dtype=D).expand(5, 2)
    new = sim.step(u, Scenario("brake", pc, 5))
    torch.testing.assert_close(new.s - s, pc.dt * (new.v[:, :-1] - new.v[:, 1:]), rtol=0, atol=1e-12)
    torch.testing.assert_close(new.v[:, [2, 4]], v[:, [2, 4]] + pc.dt * u, rtol=0, atol=1e-12)


def test_bad_integrator_is_refused_in_one_line() -> None:
    with pytest.raises(ConfigError) as ei:
        build_config({"platoon": {"integrator": "rk4"}})
    msg = str(ei.value)
    assert "\n" not in msg and msg.startswith("field 'platoon.integrator'")
    assert "euler" in msg and "semi-implicit" in msg
