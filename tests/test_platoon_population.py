"""Driver populations (safeplatoon.config.drivers / safeplatoon.platoon.population) against
independent references."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from cli_helpers import assert_refused, safeplatoon
from safeplatoon.config import Config, ConfigError, PlatoonConfig, build_config
from safeplatoon.config.drivers import DriversConfig
from safeplatoon.loop.controllers import CarFollowingController
from safeplatoon.loop.rollout import run
from safeplatoon.loop.view import Layout, make_view
from safeplatoon.platoon import population
from safeplatoon.platoon.models import MODEL_KINDS, build_params, hdv_acceleration
from safeplatoon.platoon.population import build_hdv_params, check_config
from safeplatoon.platoon.scenarios import Scenario, make_scenario
from safeplatoon.platoon.simulator import PlatoonSimulator
from safeplatoon.rl.env import PlatoonVecEnv

D = torch.float64
DRAWN = ("heterogeneous", "mixed", "holdout")


def _cfg(pop: str, **extra: object) -> Config:
    data: dict[str, object] = {"drivers": {"population": pop}}
    data.update(extra)
    return build_config(data)


def _old_run(cfg: Config, B: int, T: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Today's loop, written out with the HDV parameters built the old way (build_params)."""
    pc = cfg.platoon
    sim = PlatoonSimulator(pc, B, seed=cfg.seed)
    sim.params = build_params(pc, D)
    scen = make_scenario(cfg.scenario, pc, B, generator=sim.generator, dtype=D)
    lay = Layout.from_config(pc)
    sim.reset(v0=scen.initial_head_velocity())
    ctrl = CarFollowingController(pc)
    ss, vs = [], []
    for _ in range(T):
        ss.append(sim.state.s)
        vs.append(sim.state.v)
        sim.step(ctrl.act(make_view(lay, sim.state, pc.dt)), scen)
    return torch.stack(ss), torch.stack(vs)


# ---------------------------------------------------------------- paper: bit for bit, nothing drawn
def test_paper_rollout_bit_for_bit_and_draws_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    def boom(*a: object, **k: object) -> None:
        raise AssertionError("paper must draw nothing")

    monkeypatch.setattr(population, "draw_params", boom)
    monkeypatch.setattr(population, "derive_seed", boom)
    # HDV noise on, so the simulator's own random stream matters too
    cfg = _cfg("paper", platoon={"hdv_noise_std": 0.2}, seed=5)
    s_old, v_old = _old_run(cfg, 3, 150)
    res = run(cfg, CarFollowingController(cfg.platoon), batch_size=3, steps=150, record=True)
    assert res.trajectory is not None
    assert torch.equal(res.trajectory.s, s_old) and torch.equal(res.trajectory.v, v_old)
    sim = PlatoonSimulator(cfg.platoon, 3, drivers=cfg.drivers)
    assert sim.drivers is None and sim.params.kind.shape == (cfg.platoon.n,)


def test_noisy_is_paper_with_the_simulators_noise_path() -> None:
    cfg = _cfg("noisy", seed=3)
    ref = build_config({"platoon": {"hdv_noise_std": cfg.drivers.noise_std}, "seed": 3})
    a = run(cfg, CarFollowingController(cfg.platoon), batch_size=4, steps=100, record=True).trajectory
    b = run(ref, CarFollowingController(ref.platoon), batch_size=4, steps=100, record=True).trajectory
    assert a is not None and b is not None
    assert torch.equal(a.s, b.s) and torch.equal(a.v, b.v)
    assert not torch.equal(a.v[-1, :, 1:], torch.full_like(a.v[-1, :, 1:], 15.0))


def test_noisy_noise_std_matches_config() -> None:
    std = 0.3
    cfg = _cfg("noisy", drivers={"population": "noisy", "noise_std": std})
    pc = cfg.platoon
    B = 4000
    sim = PlatoonSimulator(pc, B, seed=11, drivers=cfg.drivers)
    scen = Scenario("brake", pc, B)  # magnitude 0: nothing overrides
    a = sim.follower_acceleration(scen, noise=True) - sim.follower_acceleration(scen, noise=False)
    x = a[:, torch.tensor(pc.hdvs) - 1].reshape(-1)  # CAV columns carry u, not noise
    N = x.numel()
    var = float(x.var(unbiased=True))
    lo, hi = stats.chi2.ppf([1e-6, 1 - 1e-6], N - 1) / (N - 1)
    assert lo < var / std**2 < hi
    assert abs(float(x.mean())) < 5 * std / math.sqrt(N)


# ---------------------------------------------------------------- draws: reproducible, per env, ranges
@pytest.mark.parametrize("pop", DRAWN)
def test_draws_reproducible_per_env_and_batch_size_independent(pop: str) -> None:
    d = DriversConfig(population=pop)
    pc = PlatoonConfig()
    a = build_hdv_params(d, pc, 8, seed=4, draw=2)
    b = build_hdv_params(d, pc, 8, seed=4, draw=2)
    c = build_hdv_params(d, pc, 3, seed=4, draw=2)
    other = build_hdv_params(d, pc, 8, seed=5, draw=2)
    nxt = build_hdv_params(d, pc, 8, seed=4, draw=3)
    hdv = torch.tensor(pc.hdvs) - 1
    key = "T" if pop == "holdout" else "alpha"
    for k in a.values:
        assert torch.equal(a[k], b[k]) and torch.equal(a[k][:3], c[k])
    assert torch.equal(a.kind, b.kind) and torch.equal(a.kind[:3], c.kind)
    assert not torch.equal(a[key][:, hdv], other[key][:, hdv])
    assert not torch.equal(a[key][:, hdv], nxt[key][:, hdv])
    # environments differ from each other
    assert len({tuple(r) for r in a[key][:, hdv].tolist()}) == 8


def _in_range(p: population.CarFollowingParams, d: DriversConfig, pc: PlatoonConfig) -> None:
    hdv = torch.tensor(pc.hdvs) - 1
    models = population.population_models(d)
    kinds = p.kind[:, hdv]
    assert set(kinds.reshape(-1).tolist()) <= {MODEL_KINDS.index(m) for m in models}
    for m in models:
        r = population.population_ranges(d, m)
        sel = kinds == MODEL_KINDS.index(m)
        for f in population._RANGED[m]:
            lo, hi = getattr(r, f)
            x = p[f][:, hdv][sel]
            assert bool(((x >= lo) & (x <= hi)).all()), (m, f, lo, hi)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**40), pop=st.sampled_from(DRAWN), model=st.sampled_from(("fvd", "ovm", "idm")))
def test_drawn_parameters_lie_in_their_ranges(seed: int, pop: str, model: str) -> None:
    d = DriversConfig(population=pop, heterogeneous_model=model)
    pc = PlatoonConfig()
    p = build_hdv_params(d, pc, 16, seed=seed, draw=seed % 7)
    _in_range(p, d, pc)


def test_mixed_model_frequencies_are_uniform() -> None:
    d = DriversConfig(population="mixed")
    pc = PlatoonConfig()
    p = build_hdv_params(d, pc, 2000, seed=1)
    kinds = p.kind[:, torch.tensor(pc.hdvs) - 1].reshape(-1)
    N = kinds.numel()
    for k in range(3):
        c = int((kinds == k).sum())
        lo, hi = stats.binom.ppf([1e-6, 1 - 1e-6], N, 1 / 3)
        assert lo <= c <= hi
    # several models inside one platoon
    per_env = torch.stack([(p.kind[:, torch.tensor(pc.hdvs) - 1] == k).any(dim=1) for k in range(3)])
    assert bool((per_env.sum(dim=0) >= 2).float().mean() > 0.9)


def _ref_accel(kind: int, q: dict[str, float], s: float, v: float, vp: float) -> float:
    """Scalar reference of the three models, written independently of safeplatoon.platoon.models."""
    if kind in (0, 1):
        if s <= q["s_st"]:
            V = 0.0
        elif s >= q["s_go"]:
            V = q["v_max"]
        else:
            V = q["v_max"] / 2 * (1 - math.cos(math.pi * (s - q["s_st"]) / (q["s_go"] - q["s_st"])))
        a = q["alpha"] * (V - v) + q["beta"] * (vp - v)
        if kind == 1:
            a = min(max(a, q["a_lo"]), q["a_hi"])
            if (v * v - vp * vp) / (2 * s) > -q["a_lo"]:
                a = q["a_lo"]
        return a
    s_des = q["s0"] + max(0.0, v * q["T"] + v * (v - vp) / (2 * math.sqrt(q["a"] * q["b"])))
    return q["a"] * (1 - (v / q["v0"]) ** q["delta"] - (s_des / s) ** 2)


def test_mixed_per_vehicle_model_matches_scalar_reference() -> None:
    d = DriversConfig(population="mixed")
    pc = PlatoonConfig()
    B = 64
    p = build_hdv_params(d, pc, B, seed=9)
    g = torch.Generator().manual_seed(0)
    s = 3.0 + 40.0 * torch.rand((B, pc.n), generator=g, dtype=D)
    v = 25.0 * torch.rand((B, pc.n), generator=g, dtype=D)
    vp = 25.0 * torch.rand((B, pc.n), generator=g, dtype=D)
    F = hdv_acceleration(s, v, vp, p)
    seen = set()
    for b, i in [(b, i) for b in range(0, B, 5) for i in (0, 2, 4, 5, 6)]:  # HDV columns
        kind = int(p.kind[b, i])
        seen.add(kind)
        q = {k: float(t[b, i]) for k, t in p.values.items()}
        ref = _ref_accel(kind, q, float(s[b, i]), float(v[b, i]), float(vp[b, i]))
        assert float(F[b, i]) == pytest.approx(ref, rel=1e-12, abs=1e-12)
    assert seen == {0, 1, 2}


# ---------------------------------------------------------------- equilibrium and resets
def _bisect_root(kind: int, q: dict[str, float], v: float) -> float:
    lo, hi = 0.5, 200.0  # F(lo) < 0 < F(hi) for every drawn driver at v = v*
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _ref_accel(kind, q, mid, v, v) < 0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


@pytest.mark.parametrize(("pop", "model"), [("heterogeneous", "fvd"), ("heterogeneous", "ovm"),
                                            ("heterogeneous", "idm"), ("mixed", "fvd"), ("holdout", "idm")])
def test_episodes_start_at_the_drawn_equilibrium_which_is_a_fixed_point(pop: str, model: str) -> None:
    cfg = build_config({"drivers": {"population": pop, "heterogeneous_model": model}})
    pc = cfg.platoon
    B = 6
    sim = PlatoonSimulator(pc, B, seed=2, drivers=cfg.drivers)
    sim.reset()
    s0 = sim.state.s.clone()
    p = sim.params
    for b in range(B):
        for i in range(pc.n):
            if i + 1 in pc.cavs:
                assert float(s0[b, i]) == pc.s_star
                continue
            q = {k: float(t[b, i]) for k, t in p.values.items()}
            assert float(s0[b, i]) == pytest.approx(_bisect_root(int(p.kind[b, i]), q, pc.v_star), abs=1e-9)
    scen = Scenario("brake", pc, B)  # magnitude 0: head keeps v*
    u = torch.zeros(B, len(pc.cavs), dtype=D)
    for _ in range(200):
        sim.step(u, scen)
    assert torch.allclose(sim.state.s, s0, atol=1e-8)
    assert torch.allclose(sim.state.v, torch.full_like(sim.state.v, pc.v_star), atol=1e-9)


def test_masked_reset_redraws_only_the_reset_envs() -> None:
    cfg = _cfg("heterogeneous")
    sim = PlatoonSimulator(cfg.platoon, 5, seed=1, drivers=cfg.drivers)
    before = sim.params["alpha"].clone()
    mask = torch.tensor([True, False, True, False, False])
    sim.reset(mask=mask)
    after = sim.params["alpha"]
    hdv = torch.tensor(cfg.platoon.hdvs) - 1
    assert torch.equal(after[~mask], before[~mask])
    assert bool((after[mask][:, hdv] != before[mask][:, hdv]).all())
    assert torch.equal(sim.state.s[mask], sim.equilibrium().s[mask])


def test_env_redraws_at_every_episode_and_rollouts_at_every_run() -> None:
    cfg = build_config({"drivers": {"population": "heterogeneous"}, "platoon": {"steps": 3}})
    env = PlatoonVecEnv(cfg, 4, seed=0)
    env.reset()
    first = env.sim.params["beta"].clone()
    u = torch.zeros(4, 2)
    for _ in range(3):
        es = env.step(u)
    assert bool(es.truncated.all())
    assert not torch.equal(env.sim.params["beta"], first)
    # the new episodes start at the new drivers' equilibrium
    assert torch.equal(env.sim.state.s, env.sim.equilibrium().s)
    ctrl = CarFollowingController(cfg.platoon)
    r1 = run(cfg, ctrl, batch_size=3, steps=20, seed=1).metrics["aave"]
    r1b = run(cfg, ctrl, batch_size=3, steps=20, seed=1).metrics["aave"]
    r2 = run(cfg, ctrl, batch_size=3, steps=20, seed=2).metrics["aave"]
    assert torch.equal(r1, r1b) and not torch.equal(r1, r2)


# ---------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("data", "needle"),
    [
        ({"population": "wild"}, "drivers.population"),
        ({"noise_std": -0.1}, "drivers.noise_std"),
        ({"noise_std": float("nan")}, "drivers.noise_std"),
        ({"noise_std": float("inf")}, "drivers.noise_std"),
        ({"fvd": {"alpha": [0.8, 0.4]}}, "drivers.fvd.alpha"),
        ({"fvd": {"alpha": [0.0, 0.4]}}, "drivers.fvd.alpha"),
        ({"ovm": {"a_lo": [-5.0, 1.0]}}, "drivers.ovm.a_lo"),
        ({"fvd": {"s_go": [4.0, 40.0]}}, "drivers.fvd.s_go"),
        ({"idm": {"T": [1.0, float("inf")]}}, "drivers.idm.T"),
        ({"mixed_models": ["idm"]}, "drivers.mixed_models"),
        ({"holdout_idm": {}}, "drivers.holdout_idm"),
        ({"extra": 1}, "drivers.extra"),
    ],
)
def test_bad_values_refused_with_one_line(data: dict[str, object], needle: str) -> None:
    with pytest.raises(ConfigError) as e:
        build_config({"drivers": data})
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"field '{needle}"), msg


@pytest.mark.parametrize(
    ("data", "needle"),
    [
        ({"drivers": {"population": "noisy"}, "platoon": {"hdv_noise_std": 0.1}}, "platoon.hdv_noise_std"),
        ({"drivers": {"population": "mixed"}, "platoon": {"hdv_params": {"1": {"alpha": 0.5}}}},
         "platoon.hdv_params"),
        ({"drivers": {"population": "heterogeneous", "fvd": {"v_max": [14.0, 30.0]}}}, "drivers.fvd.v_max"),
        ({"drivers": {"population": "holdout", "holdout_idm": {"v0": [10.0, 30.0], "T": [0.5, 0.6]}}},
         "drivers.holdout_idm.v0"),
    ],
)
def test_cross_section_checks_refused_before_any_step(data: dict[str, object], needle: str) -> None:
    cfg = build_config(data)
    for call in (lambda: check_config(cfg), lambda: PlatoonSimulator(cfg.platoon, 2, drivers=cfg.drivers)):
        with pytest.raises(ConfigError) as e:
            call()
        assert "\n" not in str(e.value) and f"'{needle}'" in str(e.value)


def test_cli_refuses_unknown_population(tmp_path: Path) -> None:
    cfgf = tmp_path / "c.yaml"
    cfgf.write_text("drivers:\n  population: martians\n")
    out = tmp_path / "never"
    res = safeplatoon("simulate", "--config", str(cfgf), "--out", str(out))
    assert_refused(res, "drivers.population", "martians", "heterogeneous")
    assert not out.exists()
