"""``scenario.sine_phase``: the head's velocity under forward Euler for both readings of the sine
(SPEC section 2 note), against the closed-form sums of sin / cos."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st

from safeplatoon.config import ConfigError, PlatoonConfig, ScenarioConfig, build_config
from safeplatoon.platoon.scenarios import Scenario, make_scenario
from safeplatoon.platoon.simulator import PlatoonSimulator


def euler_head_velocity(
    v_star: float, A: float, T: float, dt: float, k: np.ndarray, phase: str
) -> np.ndarray:
    """``v_0(k dt) = v* + dt A sum_{j<k} wave(j theta)``, ``theta = 2 pi dt / T``, in closed form:
    ``sum sin(j theta) = sin(k theta/2) sin((k-1) theta/2) / sin(theta/2)`` and the same with
    ``cos((k-1) theta / 2)`` for the cosine (Lagrange's identities)."""
    th = 2 * math.pi * dt / T
    lead = np.sin(k * th / 2) / math.sin(th / 2)
    tail = np.sin((k - 1) * th / 2) if phase == "sin" else np.cos((k - 1) * th / 2)
    return v_star + dt * A * lead * tail


def head_trace(phase: str, A: list[float], T: float, steps: int) -> np.ndarray:
    pc = PlatoonConfig(n=3, cavs=[2], steps=steps)
    sim = PlatoonSimulator(pc, len(A), seed=0)
    scen = make_scenario(ScenarioConfig(name="sine", period=T, sine_phase=phase), pc, len(A),
                         magnitude=torch.tensor(A, dtype=torch.float64))
    v0 = [sim.state.v[:, 0].clone()]
    for _ in range(steps):
        sim.step(torch.zeros(len(A), 1, dtype=torch.float64), scen)
        v0.append(sim.state.v[:, 0].clone())
    return torch.stack(v0).numpy()  # (steps + 1, B)


@settings(max_examples=15, deadline=None)
@given(phase=st.sampled_from(["sin", "cos"]), A=st.floats(0.1, 4.0), T=st.floats(2.0, 30.0))
@example(phase="cos", A=4.0, T=30.0)  # v_0 would go below 0: the simulator floors it
def test_head_velocity_matches_the_euler_closed_form(phase: str, A: float, T: float) -> None:
    steps = 400
    v = head_trace(phase, [A, A / 2], T, steps)
    k = np.arange(steps + 1)
    for b, amp in enumerate([A, A / 2]):
        free = euler_head_velocity(15.0, amp, T, 0.1, k, phase)
        if free.min() < 0.0:  # the closed form ignores the velocity floor: check the floor instead
            assert v[:, b].min() == 0.0 and (v[:, b] >= 0.0).all()
            continue
        np.testing.assert_allclose(v[:, b], euler_head_velocity(15.0, amp, T, 0.1, k, phase), atol=1e-9)


def test_cos_oscillates_around_v_star_and_sin_shifts_the_mean() -> None:
    A, T, steps = 2.0, 10.0, 1000  # Table I sine, 10 full periods
    v_sin = head_trace("sin", [A], T, steps)[:-1, 0]
    full = head_trace("cos", [A], T, steps)[:, 0]
    v_cos = full[:-1]
    # cos: back at v* after every whole period (the cosine sums to 0 over a period) ...
    np.testing.assert_allclose(full[:: int(T / 0.1)], 15.0, atol=1e-9)
    # ... and the mean is v* up to Euler's half-step bias: the partial sums of cos(j theta) are
    # 1/2 + sin((2k-1) theta/2) / (2 sin(theta/2)), whose mean over a period is 1/2
    assert v_cos.mean() - 15.0 == pytest.approx(0.1 * A / 2, abs=1e-9)
    # sin: mean rise of the Euler sum = dt A / 2 * cot(theta / 2), -> A T / (2 pi) = 3.18 as dt -> 0
    th = 2 * math.pi * 0.1 / T
    assert v_sin.mean() - 15.0 == pytest.approx(0.1 * A / 2 / math.tan(th / 2), abs=1e-9)
    assert v_sin.mean() - 15.0 == pytest.approx(A * T / (2 * math.pi), abs=0.11)


def test_default_phase_is_the_papers_sin() -> None:
    assert ScenarioConfig().sine_phase == "sin"
    pc = PlatoonConfig()
    a = make_scenario(ScenarioConfig(name="sine"), pc, 1).head(7, torch.tensor([15.0])).value
    assert float(a) == 2.0 * math.sin(2 * math.pi * 0.7 / 10.0)


def test_bad_phase_is_refused_with_one_line() -> None:
    with pytest.raises(ConfigError, match=r"field 'scenario.sine_phase'.*'tan'"):
        build_config({"scenario": {"name": "sine", "sine_phase": "tan"}})
    with pytest.raises(ConfigError, match=r"scenario\.sine_phase"):
        Scenario("sine", PlatoonConfig(), 1, sine_phase="tan")
