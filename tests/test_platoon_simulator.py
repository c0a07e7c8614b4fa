"""Simulator, models and scenarios against closed forms and independent computations."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from safeplatoon.config import HDVParams, PlatoonConfig, ScenarioConfig, build_config
from safeplatoon.loop.controllers import CarFollowingController
from safeplatoon.loop.rollout import run
from safeplatoon.platoon.models import IDM_DEFAULTS, build_params, hdv_acceleration, optimal_velocity
from safeplatoon.platoon.scenarios import Scenario, make_scenario
from safeplatoon.platoon.simulator import PlatoonSimulator

D = torch.float64


def _zero_u(sim: PlatoonSimulator) -> torch.Tensor:
    return torch.zeros(sim.B, len(sim.cfg.cavs), dtype=D)


@pytest.mark.parametrize("model", ["fvd", "ovm", "idm"])
def test_equilibrium_is_fixed_point(model: str) -> None:
    pc = PlatoonConfig(hdv_model=model)
    sim = PlatoonSimulator(pc, 3)
    scen = Scenario("brake", pc, 3)  # magnitude 0: the head keeps v*
    u = torch.zeros(3, 2, dtype=D)
    for _ in range(200):
        sim.step(u, scen)
    tol = 1e-12 if model != "idm" else 1e-9
    assert torch.allclose(sim.state.s, torch.full_like(sim.state.s, 20.0), atol=tol * 1e3)
    assert torch.allclose(sim.state.v, torch.full_like(sim.state.v, 15.0), atol=tol * 1e3)
    assert sim.model_acceleration().abs().max() < tol


def test_fvd_values_at_known_points() -> None:
    pc = PlatoonConfig()
    p = build_params(pc)
    s = torch.tensor([[5.0, 35.0, 20.0, 12.5, 2.0, 50.0, 20.0]], dtype=D)
    V = optimal_velocity(s, p["s_st"], p["s_go"], p["v_max"])
    expect = [0.0, 30.0, 15.0, 15.0 * (1 - math.cos(math.pi / 4)), 0.0, 30.0, 15.0]
    np.testing.assert_allclose(V[0].numpy(), expect, atol=1e-12)
    v = torch.tensor([[0.0, 30.0, 15.0, 10.0, 3.0, 20.0, 10.0]], dtype=D)
    vp = torch.tensor([[0.0, 30.0, 15.0, 10.0, 3.0, 20.0, 15.0]], dtype=D)
    F = hdv_acceleration(s, v, vp, p)
    # alpha (V - v) + beta (vp - v) with alpha 0.6, beta 0.9
    exp_F = [
        0.6 * (e - vv) + 0.9 * (pp - vv)
        for e, vv, pp in zip(expect, v[0].tolist(), vp[0].tolist(), strict=True)
    ]
    np.testing.assert_allclose(F[0].numpy(), exp_F, atol=1e-12)
    assert F[0, 6].item() == pytest.approx(0.6 * 5 + 0.9 * 5)


def test_ovm_saturation_and_emergency_braking() -> None:
    pc = PlatoonConfig(n=2, cavs=[], hdv_model="ovm")
    p = build_params(pc)
    # large gap: FVD wants a big acceleration, OVM saturates at a_hi = 2
    s = torch.tensor([[60.0, 20.0]], dtype=D)
    v = torch.tensor([[5.0, 15.0]], dtype=D)
    vp = torch.tensor([[5.0, 0.0]], dtype=D)
    a = hdv_acceleration(s, v, vp, p)
    assert a[0, 0].item() == pytest.approx(2.0)
    # second: (15^2 - 0)/(2*20) = 5.625 > 5 -> emergency braking at a_lo = -5
    assert a[0, 1].item() == pytest.approx(-5.0)


def test_idm_matches_formula() -> None:
    pc = PlatoonConfig(hdv_model="idm")
    p = build_params(pc)
    s, v, vp = 25.0, 12.0, 14.0
    d = IDM_DEFAULTS
    s_des = d["s0"] + max(0.0, v * d["T"] + v * (v - vp) / (2 * math.sqrt(d["a"] * d["b"])))
    expect = d["a"] * (1 - (v / d["v0"]) ** d["delta"] - (s_des / s) ** 2)
    t = torch.full((1, 7), 0.0, dtype=D)
    a = hdv_acceleration(t + s, t + v, t + vp, p)
    assert a[0, 0].item() == pytest.approx(expect, rel=1e-12)


def test_heterogeneous_and_mixed_models() -> None:
    pc = PlatoonConfig(hdv_params={1: HDVParams(alpha=0.3), 3: HDVParams(model="idm")})
    p = build_params(pc)
    assert p["alpha"][0].item() == 0.3 and p["alpha"][2].item() == 0.6
    assert p.kind.tolist() == [0, 0, 2, 0, 0, 0, 0]
    s = torch.full((2, 7), 25.0, dtype=D)
    v = torch.full((2, 7), 12.0, dtype=D)
    a = hdv_acceleration(s, v, v, p)
    pi = build_params(PlatoonConfig(hdv_model="idm"))
    assert a[0, 2].item() == pytest.approx(hdv_acceleration(s, v, v, pi)[0, 2].item())
    assert a[0, 0].item() != pytest.approx(a[0, 1].item())


def test_constant_head_deceleration_matches_closed_form() -> None:
    """CAV 1 coasting (u = 0) behind a head braking at -a: with forward Euler,
    v_0(k) = v* - a dt (k - k0) and s_1(k) = s* - a dt^2 (k - k0)(k - k0 - 1)/2 exactly."""
    a, dt = 1.5, 0.1
    pc = PlatoonConfig(n=2, cavs=[1, 2], dt=dt)
    sim = PlatoonSimulator(pc, 1)
    scen = Scenario("brake", pc, 1, magnitude=a, duration=5.0, start=1.0)
    k0 = 10
    for k in range(60):
        st = sim.state
        if k >= k0:
            j = k - k0
            assert st.v[0, 0].item() == pytest.approx(15.0 - a * dt * j, abs=1e-12)
            assert st.s[0, 0].item() == pytest.approx(20.0 - a * dt * dt * j * (j - 1) / 2, abs=1e-10)
        sim.step(_zero_u(sim), scen)
    # and the continuous-time limit s(t) = s* - a t^2 / 2 within O(dt)
    t = (60 - k0) * dt
    assert sim.state.s[0, 0].item() == pytest.approx(20.0 - a * t * t / 2, abs=a * t * dt)


def test_sine_head_velocity() -> None:
    pc = PlatoonConfig(n=2, cavs=[1])
    sim = PlatoonSimulator(pc, 1)
    scen = Scenario("sine", pc, 1, magnitude=2.0, period=10.0)
    v0 = 15.0
    for k in range(150):
        assert sim.state.v[0, 0].item() == pytest.approx(v0, abs=1e-10)
        v0 += 0.1 * 2.0 * math.sin(2 * math.pi * k * 0.1 / 10.0)
        sim.step(torch.zeros(1, 1, dtype=D), scen)


def test_physical_limits_clip_and_floor() -> None:
    pc = PlatoonConfig(n=3, cavs=[1])
    sim = PlatoonSimulator(pc, 2)
    scen = Scenario("brake", pc, 2, magnitude=8.0, duration=5.0, start=0.0)
    sim.step(torch.tensor([[9.0], [-20.0]], dtype=D), scen)
    assert sim.state.a[0, 1].item() == pytest.approx(5.0)  # CAV command clipped
    assert sim.state.a[1, 1].item() == pytest.approx(-5.0)
    assert sim.state.a[0, 0].item() == pytest.approx(-5.0)  # head command clipped too
    for _ in range(60):
        sim.step(torch.full((2, 1), -5.0, dtype=D), scen)
    assert (sim.state.v >= 0).all()
    assert sim.state.v[:, 1].max().item() == 0.0
    # recorded accelerations are the effective ones: v(k+1) = v(k) + dt a(k)
    v_before = sim.state.v.clone()
    sim.step(torch.full((2, 1), -5.0, dtype=D), scen)
    assert torch.allclose(sim.state.v, v_before + 0.1 * sim.state.a)


def test_gaussian_noise_statistics() -> None:
    pc = PlatoonConfig(hdv_noise_std=0.3)
    sim = PlatoonSimulator(pc, 20000, seed=3)
    scen = Scenario("brake", pc, 20000)
    sim.step(torch.zeros(20000, 2, dtype=D), scen)
    a = sim.state.a[:, 1:][:, [0, 2, 4, 5, 6]]  # HDV columns, at equilibrium F = 0
    assert abs(a.mean().item()) < 0.01
    assert a.std().item() == pytest.approx(0.3, rel=0.02)
    assert sim.state.a[:, 2].abs().max().item() == 0.0  # CAV 2 had u = 0, no noise


def test_hdv_accel_override_and_collision_time() -> None:
    cfg = build_config({"scenario": {"name": "hdv-accel"}})
    res = run(cfg, CarFollowingController(cfg.platoon), record=True)
    tr = res.trajectory
    assert tr is not None
    # HDV 5 applies +2.5 from t = 1 s for 4.5 s (steps 10..54), ignoring its model
    assert torch.allclose(tr.a[10:55, 0, 5], torch.full((45,), 2.5, dtype=D))
    assert tr.a[9, 0, 5].abs().item() < 1e-12
    # collision time equals the first step with s <= 0 at or behind the first CAV
    s_all = torch.cat([tr.s[:, 0], tr.final_s], dim=0)[:, 1:]
    k = int(torch.nonzero((s_all <= 0).any(dim=1))[0])
    assert res.metrics["collision"].item()
    assert res.metrics["first_collision_time"].item() == pytest.approx(k * 0.1)
    assert res.metrics["min_spacing"].item() == pytest.approx(s_all.min().item())


def test_metrics_definitions_on_recorded_run() -> None:
    cfg = build_config({"scenario": {"name": "sine"}, "platoon": {"steps": 300}})
    res = run(cfg, CarFollowingController(cfg.platoon), record=True)
    tr = res.trajectory
    assert tr is not None
    s, v = tr.s[:, 0], tr.v[:, 0]
    th = (s[:, [1, 3]] / v[:, [2, 4]]).mean()
    aave = (v[:, 1:] - v[:, :1]).abs().mean()
    assert res.metrics["avg_time_headway"].item() == pytest.approx(th.item(), rel=1e-12)
    assert res.metrics["aave"].item() == pytest.approx(aave.item(), rel=1e-12)
    h = torch.cat([s, tr.final_s], 0)[:, 1:] - 0.3 * torch.cat([v, tr.final_v], 0)[:, 2:]
    assert res.metrics["min_h"].item() == pytest.approx(h.min().item())


@settings(max_examples=15, deadline=None)
@given(
    n=st.integers(2, 9),
    data=st.data(),
    mags=st.lists(st.floats(0.0, 6.0), min_size=3, max_size=3),
)
def test_batch_equals_single_runs(n: int, data: st.DataObject, mags: list[float]) -> None:
    cavs = data.draw(st.lists(st.integers(1, n), min_size=1, max_size=n, unique=True))
    pc = PlatoonConfig(n=n, cavs=cavs, steps=120)
    cfg = build_config({"platoon": pc.model_dump(), "scenario": {"name": "brake"}})
    mag = torch.tensor(mags, dtype=D)
    dur = torch.tensor([1.0, 2.5, 4.0], dtype=D)
    batch = run(
        cfg,
        CarFollowingController(pc),
        batch_size=3,
        scenario=Scenario("brake", pc, 3, magnitude=mag, duration=dur, start=0.5),
        record=True,
    )
    for b in range(3):
        one = run(
            cfg,
            CarFollowingController(pc),
            batch_size=1,
            record=True,
            scenario=Scenario("brake", pc, 1, magnitude=mags[b], duration=float(dur[b]), start=0.5),
        )
        assert one.trajectory is not None and batch.trajectory is not None
        assert torch.equal(one.trajectory.s[:, 0], batch.trajectory.s[:, b])
        assert torch.equal(one.trajectory.v[:, 0], batch.trajectory.v[:, b])
        for key, val in one.metrics.items():
            assert torch.equal(val[0], batch.metrics[key][b]), key


def test_training_scenario_is_seeded_and_has_paper_statistics() -> None:
    pc = PlatoonConfig(steps=50)
    g1 = torch.Generator().manual_seed(5)
    g2 = torch.Generator().manual_seed(5)
    s1 = Scenario("training", pc, 4000, generator=g1)
    s2 = Scenario("training", pc, 4000, generator=g2)
    v = torch.stack([s1.head(k, torch.zeros(4000, dtype=D)).value for k in range(20)])
    w = torch.stack([s2.head(k, torch.zeros(4000, dtype=D)).value for k in range(20)])
    assert torch.equal(v, w)
    assert (v - 15.0).std().item() == pytest.approx(0.2, rel=0.02)
    assert abs((v - 15.0).mean().item()) < 0.005


def test_replay_trace(tmp_path) -> None:
    trace = tmp_path / "lead.csv"
    trace.write_text("t,v\n0,15\n2,13\n4,13\n10,16\n")
    pc = PlatoonConfig(steps=100)
    scen = make_scenario(ScenarioConfig(name="replay", trace=str(trace)), pc, 2)
    sim = PlatoonSimulator(pc, 2)
    sim.reset(v0=scen.initial_head_velocity())
    for k in range(100):
        expect = float(np.interp(k * 0.1, [0, 2, 4, 10], [15, 13, 13, 16]))
        assert sim.state.v[0, 0].item() == pytest.approx(expect, abs=1e-12)
        sim.step(torch.zeros(2, 2, dtype=D), scen)


def test_float32_runs_close_to_float64() -> None:
    c64 = build_config({"scenario": {"name": "brake"}, "platoon": {"steps": 300}})
    c32 = build_config({"scenario": {"name": "brake"}, "platoon": {"steps": 300, "dtype": "float32"}})
    r64 = run(c64, CarFollowingController(c64.platoon))
    r32 = run(c32, CarFollowingController(c32.platoon))
    assert r32.metrics["min_h"].dtype == torch.float32
    assert r32.metrics["min_h"].item() == pytest.approx(r64.metrics["min_h"].item(), abs=1e-3)
