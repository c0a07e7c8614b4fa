"""``safeplatoon.platoon.scenarios``: the head-velocity profiles (cruise steps, stop-and-go, the
normalised ECE-15 urban and EUDC highway cycles): the head meets each table's breakpoints within
its acceleration bound, parameters differ per environment, bad ones are refused."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from safeplatoon.config import PROFILES, SCENARIO_DEFAULTS, ConfigError, PlatoonConfig, ScenarioConfig
from safeplatoon.platoon.scenarios import (
    ECE15,
    EUDC,
    HIGHWAY_CYCLE,
    URBAN_CYCLE,
    make_scenario,
    profile_length,
    stack_profiles,
)

PC = PlatoonConfig()


def head_velocity(scen, steps: int, pc: PlatoonConfig = PC) -> torch.Tensor:  # type: ignore[no-untyped-def]
    """``(steps + 1, B)`` head velocities as the simulator integrates :meth:`Scenario.head`
    (accelerations clipped to the actuator bounds, velocity floored at 0)."""
    v = scen.initial_head_velocity()
    out = [v]
    for k in range(steps):
        cmd = scen.head(k, v)
        assert cmd.mode == "accel"
        v = (v + pc.dt * cmd.value.clamp(pc.a_min, pc.a_max)).clamp_min(0.0)
        out.append(v)
    return torch.stack(out)


def _table(name: str) -> list[tuple[float, float]]:
    """Each default profile's breakpoints ``(t s, v m/s)``, written out by hand from its definition."""
    vs = PC.v_star
    if name == "cruise-up":  # ramp at 1 m/s^2 from 10 s to v* + 5
        return [(0, vs), (10, vs), (15, vs + 5)]
    if name == "cruise-down":
        return [(0, vs), (10, vs), (15, vs - 5)]
    if name == "stop-and-go":  # down at 1 m/s^2 to 5 m/s (10 s), hold 10 s, back up (10 s)
        return [(0, vs), (10, vs), (20, 5.0), (30, 5.0), (40, vs)]
    # the cycles: v = 5 + (15 - 5) v_c / v_c(t_c0)
    if name == "urban":  # ECE-15 from its 50 km/h cruise at 143 s, wrapping at 195 s
        pts = [(t - 143, v) for t, v in ECE15 if t >= 143] + [(t + 52, v) for t, v in ECE15 if 0 < t <= 143]
        ref = 50.0
    else:  # EUDC from 251 s (70 km/h) to its end
        pts = [(t - 251, v) for t, v in EUDC if t >= 251]
        ref = 70.0
    return [(t, 5.0 + 10.0 * v / ref) for t, v in pts]


@pytest.mark.parametrize("name", PROFILES)
def test_head_meets_every_breakpoint_within_its_acceleration_bound(name: str) -> None:
    scen = make_scenario(ScenarioConfig(name=name), PC, 1)  # type: ignore[arg-type]
    table = _table(name)
    steps = round(table[-1][0] / PC.dt) + 50  # then held
    v = head_velocity(scen, steps)[:, 0].numpy()
    for t, vt in table:
        assert v[round(t / PC.dt)] == pytest.approx(vt, abs=1e-9), (name, t)
    # between the breakpoints: the table's line, at every step
    tt, vv = np.array([p[0] for p in table]), np.array([p[1] for p in table])
    grid = np.arange(steps + 1) * PC.dt
    assert np.abs(v - np.interp(grid, tt, vv)).max() < 1e-9
    a = np.diff(v) / PC.dt
    bound = SCENARIO_DEFAULTS[name]["magnitude"]
    assert np.abs(a).max() <= bound + 1e-9
    assert v[0] == PC.v_star  # the platoon starts at its equilibrium
    assert profile_length(name, PC) == pytest.approx(table[-1][0])


def test_cycle_tables_match_their_source() -> None:
    # UNECE R83: ECE-15 195 s, 60 s idling, 50 km/h at most; EUDC 400 s, 120 km/h, 6.955 km
    for tab, T, vmax in ((ECE15, 195, 50), (EUDC, 400, 120)):
        t = np.array([p[0] for p in tab], float)
        assert t[-1] == T and max(p[1] for p in tab) == vmax and np.all(np.diff(t) > 0)
    t = np.array([p[0] for p in ECE15], float)
    v = np.array([p[1] for p in ECE15], float)
    assert np.diff(t)[(v[:-1] == 0) & (v[1:] == 0)].sum() == 60
    te, ve = np.array([p[0] for p in EUDC], float), np.array([p[1] for p in EUDC], float) / 3.6
    assert np.trapezoid(ve, te) == pytest.approx(6955, abs=1)
    assert URBAN_CYCLE.duration == 195 and HIGHWAY_CYCLE.duration == 149
    assert URBAN_CYCLE.v_ref * 3.6 == pytest.approx(50) and HIGHWAY_CYCLE.v_ref * 3.6 == pytest.approx(70)
    # ECE-15 accelerates at 1.04 m/s^2 at most (0 -> 15 km/h in 4 s); EUDC brakes at 1.39 (50 -> 0 in 10 s)
    assert URBAN_CYCLE.steepest() == pytest.approx(15 / 3.6 / 4)
    assert HIGHWAY_CYCLE.steepest() == pytest.approx(50 / 3.6 / 10)


def test_every_parameter_may_differ_per_environment() -> None:
    mag = torch.tensor([0.5, 1.0, 2.0], dtype=torch.float64)
    speed = torch.tensor([5.0, 5.0, 2.0], dtype=torch.float64)
    start = torch.tensor([0.0, 10.0, 5.0], dtype=torch.float64)
    scen = make_scenario(ScenarioConfig(name="cruise-up"), PC, 3, magnitude=mag, speed=speed, start=start)
    v = head_velocity(scen, 400)
    # env 0: 15 -> 20 at 0.5 from 0 s (there at 10 s); env 1: at 1 from 10 s (15 s); env 2: to 17 at
    # 2 from 5 s
    assert v[50].tolist() == pytest.approx([17.5, 15.0, 15.0], abs=1e-9)
    assert v[60].tolist() == pytest.approx([18.0, 15.0, 17.0], abs=1e-9)
    assert v[100].tolist() == pytest.approx([20.0, 15.0, 17.0], abs=1e-9)
    assert v[150].tolist() == pytest.approx([20.0, 20.0, 17.0], abs=1e-9)
    sg = make_scenario(ScenarioConfig(name="stop-and-go"), PC, 2,
                       duration=torch.tensor([0.0, 20.0], dtype=torch.float64))
    w = head_velocity(sg, 600)
    assert w[200].tolist() == pytest.approx([5.0, 5.0]) and w[300].tolist() == pytest.approx([15.0, 5.0])
    low = torch.tensor([5.0, 0.0], dtype=torch.float64)
    urb = make_scenario(ScenarioConfig(name="urban"), PC, 2, speed=low)
    u = head_velocity(urb, 500)
    assert u[450].tolist() == pytest.approx([5.0, 0.0], abs=1e-9)  # the first standstill of the cycle
    assert u[200].tolist() == pytest.approx([12.0, 10.5], abs=1e-9)  # 35 km/h: 5 + 10 * 35/50; 15 * 35/50


def test_stacked_profiles_drive_each_environment_as_alone() -> None:
    parts = [make_scenario(ScenarioConfig(name=n), PC, 1) for n in PROFILES]  # type: ignore[arg-type]
    both = stack_profiles(parts, blocks=2)
    assert both.B == 2 * len(PROFILES)
    v = head_velocity(both, 1300)
    for i, p in enumerate(parts):
        alone = head_velocity(p, 1300)[:, 0]
        assert torch.equal(v[:, i], alone) and torch.equal(v[:, len(PROFILES) + i], alone)


@pytest.mark.parametrize(
    ("cfg", "field", "allowed"),
    [
        ({"name": "urban", "magnitude": 0.5}, "scenario.magnitude", "0.75"),  # below the table's slope
        ({"name": "highway", "magnitude": 0.5}, "scenario.magnitude", "0.7143"),
        ({"name": "cruise-up", "magnitude": 0.0}, "scenario.magnitude", "0 (exclusive)"),
        ({"name": "stop-and-go", "magnitude": 6.0}, "scenario.magnitude", ".. 5 m/s^2"),
        ({"name": "cruise-down", "speed": 16.0}, "scenario.speed", "0..15 m/s"),
        ({"name": "stop-and-go", "speed": 15.5}, "scenario.speed", "0..15 m/s"),
    ],
)
def test_bad_profile_parameters_are_refused_naming_the_field(cfg: dict, field: str, allowed: str) -> None:
    with pytest.raises(ConfigError) as err:
        make_scenario(ScenarioConfig(**cfg), PC, 1)
    msg = str(err.value)
    assert msg.startswith(f"field '{field}': got ") and "allowed" in msg and allowed in msg
    assert "\n" not in msg


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "safeplatoon.cli", *args], capture_output=True, text=True,
                          timeout=300)


def test_cli_simulate_a_cycle_writes_the_fuel_metric_and_refuses_a_bad_speed(tmp_path: Path) -> None:
    out = tmp_path / "urban"
    res = _cli("simulate", "--scenario", "urban", "--steps", "60", "--out", str(out))
    assert res.returncode == 0, res.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["scenario"] == "urban" and m["collision"] is False
    # 6 s of cruise at v* with M1 (FVD) followers at equilibrium: 1.2216 mL/s each (loop.metrics)
    assert m["fuel_rate"] == pytest.approx(0.444 + 0.09 * (0.333 + 0.00108 * 225) * 15, abs=1e-6)
    bad = tmp_path / "bad"
    res = _cli("simulate", "--scenario", "cruise-down", "--speed", "16", "--out", str(bad))
    assert res.returncode == 2 and not bad.exists()
    assert res.stderr.strip() == ("safeplatoon: error: field 'scenario.speed': got 16; allowed for "
                                  "cruise-down: 0..15 m/s (v*)")
    res = _cli("simulate", "--scenario", "stop-and-go", "--speed", "-1", "--out", str(bad))
    assert res.returncode == 2 and not bad.exists() and "scenario.speed" in res.stderr


def test_one_environment_of_a_profile_batch_for_the_sumo_backend() -> None:
    from safeplatoon.backends.sumo import scenario_row

    mag = torch.tensor([0.5, 1.0, 2.0], dtype=torch.float64)
    batch = make_scenario(ScenarioConfig(name="stop-and-go"), PC, 3, magnitude=mag)
    for b in range(3):
        one = scenario_row(batch, b, seed=0)
        assert one.B == 1 and one._table_t is not None and one._table_t.shape[0] == 1
        assert torch.equal(head_velocity(one, 500)[:, 0], head_velocity(batch, 500)[:, b])
