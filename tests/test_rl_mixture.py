"""The robust training mix (``train_mix``, :mod:`safeplatoon.rl.mixture`): paper unchanged, draws
reproducible / per environment / batch-size independent, held-out tuples excluded exactly,
every component against the scenario (or closed form) it stands for, redraws at episode resets,
exact resume, one-line refusals, and ``train`` with the robust mix from the CLI."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from cli_helpers import assert_refused, safeplatoon
from safeplatoon.config import ConfigError, build_config
from safeplatoon.config.train_mix import COMPONENTS, TrainMixConfig
from safeplatoon.platoon.scenarios import Scenario, make_scenario
from safeplatoon.platoon.simulator import PlatoonSimulator
from safeplatoon.rl.env import PlatoonVecEnv
from safeplatoon.rl.mixture import (
    BRAKE,
    CRUISE,
    HDV_ACCEL,
    PAPER,
    SINE,
    MixtureScenario,
    _excluding,
    build_training_mix,
    held_out,
)

D = torch.float64
ROBUST = {"train_mix": {"name": "robust"}}


def _mix(B: int, seed: int = 0, **tm: object) -> MixtureScenario:
    cfg = build_config({"train_mix": {"name": "robust", **tm}})
    return MixtureScenario(cfg.train_mix, cfg.platoon, B, seed=seed, head_noise_std=0.2)


def test_paper_builds_nothing_and_the_env_is_the_old_loop() -> None:
    """Default: no mix, a plain training scenario, and the env's states are those of simulator +
    make_scenario stepped by hand with the same seed (nothing else draws random numbers)."""
    cfg = build_config({})
    assert cfg.train_mix.name == "paper" and build_training_mix(cfg, 4, 0, D) is None
    env = PlatoonVecEnv(cfg, 4, seed=5)
    assert type(env.scenario) is Scenario and env.sim._source is None
    sim = PlatoonSimulator(cfg.platoon, 4, seed=5)
    scen = make_scenario(cfg.scenario, cfg.platoon, 4, generator=sim.generator)
    env.reset()
    sim.reset(v0=scen.initial_head_velocity())
    u = torch.full((4, 2), 0.3)
    for _ in range(50):
        env.step(u)
        sim.step(u.to(D), scen)
        assert torch.equal(env.sim.state.s, sim.state.s) and torch.equal(env.sim.state.v, sim.state.v)
    assert "train_mix" not in env.extra_state()


def test_draws_reproducible_per_env_and_batch_size_independent() -> None:
    a, b, c = _mix(64, seed=1), _mix(64, seed=1), _mix(16, seed=1)
    for j in (0, 3):
        pa, pb, pc = a.draw(j), b.draw(j), c.draw(j)
        for k in pa:
            assert torch.equal(pa[k], pb[k]) and torch.equal(pa[k][:16], pc[k])
    assert not torch.equal(a.draw(0)["onset"], a.draw(1)["onset"])
    assert not torch.equal(a.draw(0)["onset"], _mix(64, seed=2).draw(0)["onset"])


def test_component_and_population_frequencies_follow_the_weights() -> None:
    B = 20000
    weights = {"w_paper": 1.0, "w_brake": 2.0, "w_sine": 0.0, "w_hdv_accel": 3.0, "w_cruise": 4.0}
    comp = _mix(B, **weights).draw(0)["component"]
    p = torch.tensor([1.0, 2.0, 0.0, 3.0, 4.0]) / 10
    for i in range(len(COMPONENTS)):
        f = float((comp == i).double().mean())
        assert abs(f - float(p[i])) <= 4 * math.sqrt(float(p[i] * (1 - p[i])) / B) + 1e-12
    cfg = build_config(ROBUST)
    mix = build_training_mix(cfg, B, 0, D)
    assert mix is not None
    mix.population(0)
    pick = mix.population.last_pick
    assert pick is not None
    for i, name in enumerate(mix.population.names):
        q = cfg.train_mix.population_weights[name]
        assert abs(float((pick == i).double().mean()) - q) <= 4 * math.sqrt(q * (1 - q) / B)


@settings(max_examples=200, deadline=None)
@given(u=st.floats(0.0, 1.0, exclude_max=True), lo=st.floats(0.0, 2.0), width=st.floats(1.0, 6.0),
       centre=st.floats(0.0, 8.0), radius=st.floats(0.01, 0.5))
def test_excluding_never_lands_in_the_open_interval(u: float, lo: float, width: float, centre: float,
                                                    radius: float) -> None:
    r = (lo, lo + width)
    if centre - radius <= lo and lo + width <= centre + radius:
        return  # the interval covers the range: refused by check_train_mix
    x = float(_excluding(r, centre, radius, torch.tensor([u], dtype=D), torch.tensor([True]))[0])
    assert r[0] <= x <= r[1] + 1e-12
    assert abs(x - centre) >= radius - 1e-12


def test_held_out_tuples_are_never_drawn() -> None:
    """The Table I sine (A=2, T=10) and the case studies (brake 3/4, hdv-accel 2.5/4.5): a large
    draw never falls in their open boxes, and the plain-uniform preimage of each exact tuple is
    mapped out of it."""
    ho = held_out()
    assert ho == {"brake": (3.0, 4.0), "hdv_accel": (2.5, 4.5), "sine": (2.0, 10.0)}
    tm = TrainMixConfig(name="robust")
    p = _mix(200_000).draw(0)
    ev = (tm.holdout_magnitude_radius, tm.holdout_duration_radius)
    for (a, d), (ca, cd), (ra, rd) in (
        ((p["brake_a"], p["brake_d"]), ho["brake"], ev),
        ((p["hdv_a"], p["hdv_d"]), ho["hdv_accel"], ev),
        ((p["sine_A"], p["sine_T"]), ho["sine"], (tm.holdout_amplitude_radius, tm.holdout_period_radius)),
    ):
        inside = ((a - ca).abs() < ra) & ((d - cd).abs() < rd)
        assert not bool(inside.any())
        band = (d - cd).abs() < rd
        assert int(band.sum()) > 1000  # the band itself is visited, just not the box
        # uniform on the rest of the magnitude range inside the band: mass below the box
        lo, hi = {"brake": tm.brake_magnitude, "hdv_accel": tm.hdv_magnitude, "sine": tm.sine_amplitude}[
            next(k for k, v in ho.items() if v == (ca, cd))]
        frac = (ca - ra - lo) / (hi - lo - 2 * ra)
        got = float((a[band] < ca).double().mean())
        assert abs(got - frac) < 4 * math.sqrt(frac * (1 - frac) / int(band.sum()))
    # the exact tuple's plain-uniform preimage
    u = torch.tensor([(3.0 - 1.0) / 4.0], dtype=D)
    assert abs(float(_excluding((1.0, 5.0), 3.0, 0.25, u, torch.tensor([True]))[0]) - 3.0) >= 0.25


def _trace(scen: Scenario, B: int, steps: int, cfg_steps: int = 1000) -> tuple[torch.Tensor, torch.Tensor]:
    cfg = build_config({"platoon": {"steps": cfg_steps}})
    sim = PlatoonSimulator(cfg.platoon, B, seed=0)
    scen.begin_episodes(None, 0)
    v, s = [], []
    u = torch.zeros(B, 2, dtype=D)
    for _ in range(steps):
        sim.step(u, scen)
        v.append(sim.state.v.clone())
        s.append(sim.state.s.clone())
    return torch.stack(v), torch.stack(s)


def _force(mix: MixtureScenario, comp: int) -> MixtureScenario:
    orig = mix.draw

    def draw(j: int) -> dict[str, torch.Tensor]:
        p = orig(j)
        p["component"] = torch.full_like(p["component"], comp)
        return p

    mix.draw = draw  # type: ignore[method-assign]
    mix.begin_episodes(None, 0)
    return mix


def test_brake_sine_hdv_components_are_the_scenarios_they_stand_for() -> None:
    """Every environment of a forced component reproduces, bitwise up to 1e-12, the existing
    scenario with the same drawn parameters (start = onset)."""
    cfg = build_config({})
    pc, B, T = cfg.platoon, 6, 600
    for comp in (BRAKE, SINE, HDV_ACCEL):
        mix = _force(_mix(B, seed=4), comp)
        v_mix, s_mix = _trace(mix, B, T)
        P = mix.params
        for b in range(B):
            one = {k: v[b : b + 1] for k, v in P.items()}
            if comp == BRAKE:
                ref = Scenario("brake", pc, 1, magnitude=one["brake_a"], duration=one["brake_d"],
                               start=one["onset"])
            elif comp == SINE:
                ref = Scenario("sine", pc, 1, magnitude=one["sine_A"], period=float(one["sine_T"]),
                               start=one["onset"], sine_phase="cos" if bool(one["sine_cos"]) else "sin")
            else:
                ref = Scenario("hdv-accel", pc, 1, magnitude=one["hdv_a"], duration=one["hdv_d"],
                               start=one["onset"], vehicle=int(one["hdv_vehicle"]))
            v_ref, s_ref = _trace(ref, 1, T)
            torch.testing.assert_close(v_mix[:, b], v_ref[:, 0], atol=1e-12, rtol=0)
            torch.testing.assert_close(s_mix[:, b], s_ref[:, 0], atol=1e-12, rtol=0)
        if comp == HDV_ACCEL:
            assert set(P["hdv_vehicle"].tolist()) <= set(pc.hdvs)


def test_cruise_component_ramps_to_the_new_speed_and_holds() -> None:
    B, T = 8, 1000
    mix = _force(_mix(B, seed=7), CRUISE)
    v, _ = _trace(mix, B, T)
    P = mix.params
    t = torch.arange(1, T + 1, dtype=D)[:, None] * 0.1  # v[k-1] is the head speed at t = k dt
    dv = P["cruise_v"] - 15.0
    elapsed = torch.where(t - 0.1 + 1e-9 >= P["onset"], (torch.floor((t - P["onset"]) / 0.1 + 1e-6)) * 0.1,
                          torch.zeros_like(t))
    expect = 15.0 + torch.sign(dv) * torch.minimum(P["cruise_rate"] * elapsed, dv.abs())
    torch.testing.assert_close(v[:, :, 0], expect, atol=1e-9, rtol=0)
    assert torch.allclose(v[-1, :, 0], P["cruise_v"], atol=1e-9)  # reached and held within 100 s
    assert float(P["cruise_v"].min()) >= 11.0 and float(P["cruise_v"].max()) <= 20.0


def test_paper_component_is_the_paper_disturbance() -> None:
    mix = _force(_mix(5, seed=2), PAPER)
    sim = PlatoonSimulator(build_config({}).platoon, 5, seed=9)
    mix.generator = sim.generator
    ref_gen = torch.Generator().manual_seed(9)
    for _ in range(20):
        sim.step(torch.zeros(5, 2, dtype=D), mix)
        w = torch.randn(5, generator=ref_gen, dtype=D)
        assert torch.equal(sim.state.v[:, 0], 15.0 + 0.2 * w)


def test_env_redraws_at_each_reset_and_restarts_the_clock() -> None:
    """With 50-step episodes, at every reset event the mix takes its next draw for the environments
    that reset (and keeps the others' rows) and restarts their clocks at the simulator's step."""
    cfg = build_config({"platoon": {"steps": 50}, "train_mix": {"name": "robust", "onset": [0.0, 2.0]}})
    env = PlatoonVecEnv(cfg, 6, seed=3)
    env.reset()
    mix = env.scenario
    assert isinstance(mix, MixtureScenario) and mix._draws == 0
    resets = 0
    for _ in range(150):
        before = {k: v.clone() for k, v in mix.params.items()}
        es = env.step(torch.zeros(6, 2))
        done = es.terminated | es.truncated
        if bool(done.any()):
            resets += 1
            assert mix._draws == resets
            fresh = mix.draw(mix._draws)
            for k in fresh:
                assert torch.equal(mix.params[k][done], fresh[k][done])
                assert torch.equal(mix.params[k][~done], before[k][~done])
            assert bool((mix.k0[done] == env.sim.state.k).all())
            assert bool((mix.local_time(env.sim.state.k)[done] == 0).all())
    assert resets >= 3


def test_resume_from_extra_state_is_exact() -> None:
    cfg = build_config({"platoon": {"steps": 60}, "train_mix": {"name": "robust", "onset": [0.0, 3.0]}})
    a = PlatoonVecEnv(cfg, 3, seed=1)
    a.reset()
    u = torch.full((3, 2), -0.2)
    for _ in range(90):
        a.step(u)
    b = PlatoonVecEnv(cfg, 3, seed=1)
    b.reset()
    b.sim.state = a.sim.state.clone()
    b.sim.generator.set_state(a.sim.generator.get_state())
    b.t = a.t.clone()
    b.load_extra_state(a.extra_state())
    assert "train_mix" in a.extra_state()
    for _ in range(70):
        ea, eb = a.step(u), b.step(u)
        assert torch.equal(ea.reward, eb.reward) and torch.equal(a.sim.state.v, b.sim.state.v)


@pytest.mark.parametrize(("data", "needle"), [
    ({**ROBUST, "scenario": {"name": "brake"}}, "field 'scenario.name'"),
    ({**ROBUST, "drivers": {"population": "mixed"}}, "field 'drivers.population'"),
    ({"train_mix": {"name": "robust", "population_weights": {"holdout": 1.0}}},
     "field 'train_mix.population_weights'"),
    ({"train_mix": {"name": "robust", "onset": [0.0, 200.0]}}, "field 'train_mix.onset'"),
    ({"train_mix": {"name": "robust", "sine_amplitude": [1.9, 2.1]}}, "field 'train_mix.sine_amplitude'"),
    ({"train_mix": {"name": "robust", "brake_duration": [5.0, 2.0]}}, "field 'train_mix.brake_duration'"),
    ({"train_mix": {"name": "robust", "w_paper": 0, "w_brake": 0, "w_sine": 0, "w_hdv_accel": 0,
                    "w_cruise": 0}}, "field 'train_mix.w_paper'"),
    ({"train_mix": {"name": "fancy"}}, "field 'train_mix.name'"),
    ({"train_mix": {"name": "robust", "start_prob": 0.5, "start_spacing": 20.0}},
     "field 'train_mix.start_spacing'"),
    ({"train_mix": {"name": "robust", "start_prob": 0.5, "start_velocity": 15.0}},
     "field 'train_mix.start_velocity'"),
])
def test_bad_mixes_are_refused_with_one_line(data: dict, needle: str) -> None:
    with pytest.raises(ConfigError, match=needle.replace(".", r"\.")) as err:
        PlatoonVecEnv(build_config(data), 2)
    assert "\n" not in str(err.value)


@pytest.mark.slow
def test_cli_train_with_the_robust_mix_is_reproducible_and_refuses_bad_input(tmp_path: Path) -> None:
    cfgf = tmp_path / "robust.toml"
    cfgf.write_text('[platoon]\nsteps = 128\n[train_mix]\nname = "robust"\nonset = [0.0, 5.0]\n'
                    '[mappo]\nbatch_size = 128\ntensorboard = false\n')
    outs = []
    for i in range(2):
        out = tmp_path / f"run{i}"
        res = safeplatoon("train", "--method", "m2", "--episodes", "4", "--envs", "2", "--config", str(cfgf),
                          "--out", str(out))
        assert res.returncode == 0, res.stderr
        outs.append(torch.load(out / "policy.pt", weights_only=False))
    for k, t in outs[0]["actor"].items():
        assert torch.equal(t, outs[1]["actor"][k])
    bad = tmp_path / "bad.toml"
    bad.write_text('[train_mix]\nname = "robust"\n[scenario]\nname = "sine"\n')
    assert_refused(safeplatoon("train", "--method", "m2", "--config", str(bad), "--out", str(tmp_path / "x")),
                   "scenario.name")
    assert not (tmp_path / "x").exists()


# ------------------------------------------------------------------ off-equilibrium starts
def _start_env(B: int, **tm: object) -> PlatoonVecEnv:
    mix = {"name": "robust", "w_paper": 1.0, "w_brake": 0.0, "w_sine": 0.0, "w_hdv_accel": 0.0,
           "w_cruise": 0.0, "population_weights": {"paper": 1.0}, "onset": [0.0, 0.2], **tm}
    return PlatoonVecEnv(build_config({"platoon": {"steps": 5}, "train_mix": mix}), B, seed=3)


def test_off_equilibrium_starts_are_drawn_per_episode_within_their_ranges() -> None:
    """``train_mix.start_prob``: that share of the episodes starts with every follower's spacing in
    ``s* +- start_spacing`` and speed in ``v_0 +- start_velocity`` (the head at ``v*``), the others
    at the equilibrium; a masked reset moves only the environments that reset; the same seed gives
    the same starts; ``start_prob = 0`` (default) starts every episode at the equilibrium and the
    episodes are those of a mix without the field."""
    pc = build_config({}).platoon
    env = _start_env(400, start_prob=0.5, start_spacing=6.0, start_velocity=1.5)
    env.reset()
    st = env.sim.state.clone()
    moved = (st.s != pc.s_star).any(dim=1)
    assert 150 < int(moved.sum()) < 250  # Binomial(400, 0.5)
    assert bool((st.s - pc.s_star).abs().max() <= 6.0) and float((st.s - pc.s_star).abs().max()) > 5.5
    assert bool((st.v[:, 1:] - pc.v_star).abs().max() <= 1.5) and bool((st.v[:, 0] == pc.v_star).all())
    assert bool((st.v[~moved] == pc.v_star).all()) and bool((st.v[moved, 1:] != pc.v_star).all())
    again = _start_env(400, start_prob=0.5, start_spacing=6.0, start_velocity=1.5)
    again.reset()
    assert torch.equal(again.sim.state.s, st.s) and torch.equal(again.sim.state.v, st.v)
    # a masked reset: only the environments that reset get a new start
    env.sim.state.s[:2] += 100.0  # mark rows 0, 1: they must keep their (marked) state
    done = torch.zeros(400, dtype=torch.bool)
    done[2:] = True
    env.sim.reset(mask=done, v0=env.scenario.initial_head_velocity())
    env.scenario.begin_episodes(done, env.sim.state.k)
    before = env.sim.state.s[:2].clone()
    env.scenario.start_episodes(env.sim.state, done)
    assert torch.equal(env.sim.state.s[:2], before) and bool((before > 100).all())
    assert not torch.equal(env.sim.state.s[2:], st.s[2:])  # redrawn
    plain, off = _start_env(8), _start_env(8, start_prob=0.0, start_spacing=6.0)
    for e in (plain, off):
        e.reset()
        assert bool((e.sim.state.s == pc.s_star).all())
    u = torch.full((8, 2), 0.2)
    for _ in range(12):  # through two resets
        a, b = plain.step(u), off.step(u)
        assert torch.equal(a.reward, b.reward) and torch.equal(plain.sim.state.s, off.sim.state.s)
