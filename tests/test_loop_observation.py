"""V2V / sensing imperfections (safeplatoon.loop.observation): exact delay and hold semantics,
frequencies and noise statistics within binomial / chi-square tolerances, truth untouched."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from cli_helpers import assert_refused, safeplatoon
from safeplatoon.config import ConfigError, build_config
from safeplatoon.config.drivers import NOISE_STD_S_MAX, NOISE_STD_V_MAX, V2VConfig
from safeplatoon.loop.controllers import CarFollowingController
from safeplatoon.loop.observation import ObservationFilter, make_observation_filter
from safeplatoon.loop.rollout import run
from safeplatoon.loop.view import CAVView, Layout, make_view
from safeplatoon.methods import resolve_method
from safeplatoon.platoon.simulator import PlatoonState
from safeplatoon.rl.env import PlatoonVecEnv, global_state

D = torch.float64
V2V_KEYS = {"v2v_delayed_steps", "v2v_dropped", "v2v_noisy", "v2v_clamped"}


def _random_states(T: int, B: int, n: int, seed: int = 0) -> list[PlatoonState]:
    g = torch.Generator().manual_seed(seed)
    return [
        PlatoonState(
            torch.rand((B, n), generator=g, dtype=D) * 30,
            torch.rand((B, n + 1), generator=g, dtype=D) * 20,
            torch.randn((B, n + 1), generator=g, dtype=D),
            k,
        )
        for k in range(T)
    ]


class OpenLoop:
    """Ignores what it observes (except the clock): a fixed acceleration schedule."""

    name = "open-loop"

    def reset(self, batch_size: int) -> None:
        self.B = batch_size

    def act(self, view: CAVView) -> torch.Tensor:
        return torch.full((view.s.shape[0], view.layout.m), 0.8 * math.sin(0.05 * view.k), dtype=D)

    def stats(self) -> dict[str, torch.Tensor]:
        return {}


def test_default_is_off_and_reports_no_new_keys() -> None:
    cfg = build_config({})
    assert make_observation_filter(cfg.v2v, 2, 7) is None
    res = run(cfg, CarFollowingController(cfg.platoon), batch_size=2, steps=10, record=True)
    assert not V2V_KEYS & set(res.metrics)
    assert res.trajectory is not None and res.trajectory.obs_s is None


@settings(max_examples=15, deadline=None)
@given(d=st.integers(0, 8))
def test_delay_is_the_true_state_d_steps_ago_exactly(d: int) -> None:
    states = _random_states(20, 3, 5)
    f = ObservationFilter(V2VConfig(delay_steps=d), 3, 5)
    seen = [f.reset(states[0])]
    seen += [f.observe(s) for s in states[1:]]
    for k, ob in enumerate(seen):
        ref = states[max(k - d, 0)]  # before d steps have passed: the initial state is held
        assert torch.equal(ob.s, ref.s) and torch.equal(ob.v, ref.v) and torch.equal(ob.a, ref.a)
        assert ob.k == k
    assert f.counts()["v2v_delayed_steps"].tolist() == [19 * (d > 0)] * 3


def test_delay_in_a_closed_loop_rollout() -> None:
    d = 4
    cfg = build_config({"v2v": {"delay_steps": d}, "platoon": {"hdv_noise_std": 0.3}})
    res = run(cfg, CarFollowingController(cfg.platoon), batch_size=3, steps=60, record=True)
    tr = res.trajectory
    assert tr is not None and tr.obs_s is not None and tr.obs_v is not None and tr.obs_a is not None
    a_last = torch.cat([torch.zeros_like(tr.a[:1]), tr.a[:-1]])
    for k in range(60):
        j = max(k - d, 0)
        assert torch.equal(tr.obs_s[k], tr.s[j]) and torch.equal(tr.obs_v[k], tr.v[j])
        assert torch.equal(tr.obs_a[k], a_last[j])
    assert res.metrics["v2v_delayed_steps"].tolist() == [59] * 3


def test_packet_loss_holds_the_last_received_values_and_drops_at_rate_p() -> None:
    p, T, B, n = 0.3, 200, 20, 6
    states = _random_states(T, B, n, seed=1)
    f = ObservationFilter(V2VConfig(loss_prob=p), B, n, seed=3)
    prev = f.reset(states[0])
    held_total = 0
    for st_ in states[1:]:
        before = f.counts()["v2v_dropped"]
        ob = f.observe(st_)
        got = ob.v == st_.v  # continuous random states: equal only if received
        held = ob.v == prev.v
        assert bool((got ^ held).all())  # every packet is either received or held, exactly
        assert torch.equal(ob.a, torch.where(got, st_.a, prev.a))
        assert torch.equal(ob.s, torch.where(got[:, 1:], st_.s, prev.s))
        assert torch.equal(f.counts()["v2v_dropped"] - before, held.sum(dim=1))
        held_total += int(held.sum())
        prev = ob
    N = (T - 1) * B * (n + 1)
    lo, hi = stats.binom.ppf([1e-6, 1 - 1e-6], N, p)
    assert lo <= held_total <= hi
    assert int(f.counts()["v2v_dropped"].sum()) == held_total


@pytest.mark.parametrize(("std_s", "std_v"), [(0.5, 0.0), (0.0, 0.2), (1.0, 0.3)])
def test_sensor_noise_statistics(std_s: float, std_v: float) -> None:
    B, n, T = 400, 7, 30
    f = ObservationFilter(V2VConfig(noise_std_s=std_s, noise_std_v=std_v), B, n, seed=7)
    truth = _random_states(1, B, n, seed=2)[0]
    assert torch.equal(f.reset(truth).s, truth.s)  # episode start: the correct picture
    es, ev = [], []
    for k in range(1, T):
        ob = f.observe(PlatoonState(truth.s, truth.v, truth.a, k))
        assert torch.equal(ob.a, truth.a)  # accelerations are not noised
        es.append(ob.s - truth.s)
        ev.append(ob.v - truth.v)
    for err, std in ((torch.stack(es).reshape(-1), std_s), (torch.stack(ev).reshape(-1), std_v)):
        if std == 0:
            assert bool((err == 0).all())
            continue
        N = err.numel()
        lo, hi = stats.chi2.ppf([1e-6, 1 - 1e-6], N - 1) / (N - 1)
        assert lo < float(err.var()) / std**2 < hi
        assert abs(float(err.mean())) < 5 * std / math.sqrt(N)
    assert f.counts()["v2v_noisy"].tolist() == [(T - 1) * (n + 1)] * B


def test_lost_packets_hold_their_noise_and_the_delay_still_holds() -> None:
    cfg = V2VConfig(delay_steps=2, loss_prob=0.4, noise_std_s=0.5, noise_std_v=0.5)
    states = _random_states(50, 8, 4, seed=4)
    f = ObservationFilter(cfg, 8, 4, seed=1)
    prev = f.reset(states[0])
    n_held = 0
    for k in range(1, 50):
        ob = f.observe(states[k])
        ref = states[max(k - 2, 0)]
        if k <= 2:  # the delayed packet still carries the initial state: held == received
            assert torch.equal(ob.a, states[0].a)
            prev = ob
            continue
        held = ob.a == prev.a
        got = ob.a == ref.a
        assert bool((held | got).all())
        # a held packet repeats the previous observation, noise included; a received one is the
        # delayed truth plus fresh noise (never equal to the truth or the previous value)
        assert torch.equal(torch.where(held, ob.v, prev.v), prev.v)
        assert bool((ob.v[~held] != ref.v[~held]).all())
        n_held += int(held.sum())
        prev = ob
    assert n_held > 0


def test_truth_untouched_when_the_controller_ignores_observations() -> None:
    base = {"platoon": {"hdv_noise_std": 0.2}, "scenario": {"name": "training"}, "seed": 3}
    on = build_config(base | {"v2v": {"delay_steps": 5, "loss_prob": 0.2, "noise_std_s": 1.0,
                                      "noise_std_v": 0.5}})
    off = build_config(base)
    a = run(on, OpenLoop(), batch_size=4, steps=120, record=True)
    b = run(off, OpenLoop(), batch_size=4, steps=120, record=True)
    assert a.trajectory is not None and b.trajectory is not None
    assert torch.equal(a.trajectory.s, b.trajectory.s) and torch.equal(a.trajectory.v, b.trajectory.v)
    assert a.trajectory.obs_s is not None and not torch.equal(a.trajectory.obs_s, a.trajectory.s)
    for k in ("collision", "min_h", "aave", "avg_time_headway", "episode_return"):
        assert torch.equal(a.metrics[k], b.metrics[k])
    assert bool((a.metrics["v2v_dropped"] > 0).all())
    # M1 reads its own observation (s, v, v_prev of the ego): the imperfections reach it
    m1_on = run(on, CarFollowingController(on.platoon), batch_size=4, steps=120).metrics["aave"]
    m1_off = run(off, CarFollowingController(off.platoon), batch_size=4, steps=120).metrics["aave"]
    assert not torch.equal(m1_on, m1_off)


def test_observations_reproducible_from_the_seed() -> None:
    cfg = build_config({"v2v": {"loss_prob": 0.3, "noise_std_v": 0.3}})
    tr = [run(cfg, OpenLoop(), batch_size=2, steps=30, record=True, seed=s).trajectory for s in (1, 1, 2)]
    assert all(t is not None and t.obs_v is not None for t in tr)
    assert torch.equal(tr[0].obs_v, tr[1].obs_v)  # type: ignore[union-attr]
    assert not torch.equal(tr[0].obs_v, tr[2].obs_v)  # type: ignore[union-attr]


def test_env_policy_input_and_view_are_observed_critic_is_truth() -> None:
    d = 3
    cfg = build_config({"v2v": {"delay_steps": d}, "platoon": {"steps": 8}})
    env = PlatoonVecEnv(cfg, 2, seed=0)
    env.reset()
    lay = Layout.from_config(cfg.platoon)
    truths = [env.sim.state.clone()]
    u = torch.tensor([[1.0, -1.0], [0.5, 0.2]])
    for k in range(1, 12):
        es = env.step(u)
        if k < 8:
            truths.append(env.sim.state.clone())
            ref = truths[max(k - d, 0)]
            assert torch.equal(es.view.s, make_view(lay, ref, 0.1).s)
            assert torch.equal(es.view.v, make_view(lay, ref, 0.1).v)
            assert torch.equal(es.state, global_state(env.sim.state, 20.0, 15.0))
        elif k == 8:  # both truncated and reset: the new episode starts with the correct picture
            assert bool(es.truncated.all())
            assert torch.equal(es.view.s, make_view(lay, env.sim.state, 0.1).s)
            truths = [env.sim.state.clone()]
        else:
            truths.append(env.sim.state.clone())
            assert torch.equal(es.view.v, make_view(lay, truths[0], 0.1).v)  # k - 8 < d: held


@pytest.mark.parametrize(
    ("data", "needle"),
    [
        ({"delay_steps": 51}, "v2v.delay_steps"),
        ({"delay_steps": -1}, "v2v.delay_steps"),
        ({"loss_prob": 1.0}, "v2v.loss_prob"),
        ({"loss_prob": -0.1}, "v2v.loss_prob"),
        ({"loss_prob": float("nan")}, "v2v.loss_prob"),
        ({"noise_std_s": -1.0}, "v2v.noise_std_s"),
        ({"noise_std_v": float("inf")}, "v2v.noise_std_v"),
        ({"noise_std_s": 20.5}, "v2v.noise_std_s"),
        ({"noise_std_v": 15.5}, "v2v.noise_std_v"),
        ({"noise_std_v": 1e308}, "v2v.noise_std_v"),
        ({"jitter": 1}, "v2v.jitter"),
    ],
)
def test_bad_values_refused_with_one_line(data: dict[str, object], needle: str) -> None:
    with pytest.raises(ConfigError) as e:
        build_config({"v2v": data})
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"field '{needle}'"), msg


def test_cli_refuses_bad_delay(tmp_path: Path) -> None:
    cfgf = tmp_path / "c.toml"
    cfgf.write_text("[v2v]\ndelay_steps = 99\n")
    out = tmp_path / "never"
    res = safeplatoon("simulate", "--config", str(cfgf), "--out", str(out))
    assert_refused(res, "v2v.delay_steps", "50")
    assert not out.exists()


def test_env_extra_state_resumes_drivers_and_filter_exactly() -> None:
    cfg = build_config({"drivers": {"population": "mixed"}, "platoon": {"steps": 5, "hdv_noise_std": 0.1},
                        "v2v": {"delay_steps": 2, "loss_prob": 0.3, "noise_std_v": 0.2}})
    a = PlatoonVecEnv(cfg, 3, seed=1)
    a.reset()
    u = torch.full((3, 2), 0.3)
    for _ in range(7):  # across one auto-reset (redraw)
        a.step(u)
    b = PlatoonVecEnv(cfg, 3, seed=1)
    b.reset()
    b.sim.state = a.sim.state.clone()
    b.t = a.t.clone()
    b.sim.generator.set_state(a.sim.generator.get_state())
    b.load_extra_state(a.extra_state())
    for _ in range(6):
        ea, eb = a.step(u), b.step(u)
        assert torch.equal(ea.obs, eb.obs) and torch.equal(ea.state, eb.state)
    assert torch.equal(a.sim.params["alpha"], b.sim.params["alpha"])


# ------------------------------------------------------------- impossible observations
@settings(max_examples=40, deadline=None)
@given(
    delay=st.integers(0, 50), loss=st.floats(0.0, 0.99), std_s=st.floats(0.0, NOISE_STD_S_MAX),
    std_v=st.floats(0.0, NOISE_STD_V_MAX), seed=st.integers(0, 2**32 - 1),
)
def test_observed_velocities_are_never_negative(
    delay: int, loss: float, std_s: float, std_v: float, seed: int
) -> None:
    """Whatever the valid settings, a velocity reading is finite and >= 0 (a noisy reading below 0
    is read as 0 and counted); without velocity noise every reading is a true (past) value."""
    B, n, T = 6, 4, 12
    states = _random_states(T, B, n, seed=seed % 1000)
    for st_ in states[::3]:
        st_.v[:, ::2] = 0.0  # stopped vehicles: noise takes their readings below 0 half the time
    f = ObservationFilter(V2VConfig(delay_steps=delay, loss_prob=loss, noise_std_s=std_s, noise_std_v=std_v),
                          B, n, seed=seed)
    f.reset(states[0])
    for k in range(1, T):
        ob = f.observe(states[k])
        assert bool(torch.isfinite(ob.s).all() and torch.isfinite(ob.v).all())
        assert bool((ob.v >= 0).all())
        if std_v == 0:
            true_v = torch.stack([s.v for s in states[: k + 1]])
            assert bool((ob.v[None] == true_v).any(0).all())
    clamped = f.counts()["v2v_clamped"]
    assert bool((clamped >= 0).all())
    if std_v == 0:
        assert int(clamped.sum()) == 0


def test_negative_velocity_readings_are_read_as_zero_and_counted() -> None:
    """One received, noised packet per vehicle: the reading is ``max(0, v + noise)`` with the
    filter's own draws, and the counter holds exactly the readings that were below 0."""
    B, n, std = 50, 5, 2.0
    truth = _random_states(1, B, n, seed=9)[0]
    truth.v[:, 1::2] = 0.0
    f = ObservationFilter(V2VConfig(noise_std_v=std), B, n, seed=4)
    f.reset(truth)
    g = torch.Generator().manual_seed(f.generator.initial_seed())
    ob = f.observe(PlatoonState(truth.s, truth.v, truth.a, 1))
    noisy = truth.v + std * torch.randn((B, n + 1), generator=g, dtype=D)
    assert torch.equal(ob.v, noisy.clamp_min(0.0))
    assert torch.equal(f.counts()["v2v_clamped"], (noisy < 0).sum(dim=1))
    assert int((noisy < 0).sum()) > B  # the stopped vehicles' readings did go below 0
    assert torch.equal(ob.s, truth.s)  # no spacing noise configured


# every v2v setting alone and all together, at their documented maxima and at realistic values
_V2V_SETTINGS = [
    {"delay_steps": 50}, {"loss_prob": 0.99}, {"noise_std_s": NOISE_STD_S_MAX}, {"noise_std_v": 0.5},
    {"noise_std_v": NOISE_STD_V_MAX},
    {"delay_steps": 5, "loss_prob": 0.3, "noise_std_s": 1.0, "noise_std_v": 0.5},
    {"delay_steps": 50, "loss_prob": 0.99, "noise_std_s": NOISE_STD_S_MAX, "noise_std_v": NOISE_STD_V_MAX},
]


class _Recording:
    """A controller that records what the wrapped one outputs."""

    def __init__(self, inner: object) -> None:
        self.inner, self.outputs = inner, []
        self.name = getattr(inner, "name", "recording")

    def reset(self, batch_size: int) -> None:
        self.inner.reset(batch_size)  # type: ignore[attr-defined]

    def act(self, view: CAVView) -> torch.Tensor:
        u = self.inner.act(view)  # type: ignore[attr-defined]
        self.outputs.append(u.detach().clone())
        return u

    def stats(self) -> dict[str, torch.Tensor]:
        return self.inner.stats()  # type: ignore[attr-defined]


@pytest.mark.parametrize("barrier", ["paper", "braking", "jerk-aware"])
@pytest.mark.parametrize("v2v", _V2V_SETTINGS, ids=lambda d: ",".join(f"{k}={v}" for k, v in d.items()))
def test_layered_controllers_cope_with_every_v2v_setting(v2v: dict[str, float], barrier: str) -> None:
    """M5 behind its layer (``m5-braking`` with the braking barrier, ``m5-jerk`` with
    ``safety.v2v_aware``) on episodes where the head brakes to a standstill: nothing raises and
    every action the layer outputs is finite and within the actuator bounds."""
    from safeplatoon.evaluation.controllers import make_controller

    safety: dict[str, object] = {"cav_barrier": barrier}
    if barrier == "jerk-aware":
        barrier, safety = "jerk", {"cav_barrier": "jerk", "v2v_aware": True}
    cfg = build_config({"v2v": v2v, "safety": safety, "platoon": {"steps": 60},
                        "scenario": {"name": "brake", "magnitude": 5.0, "duration": 6.0, "start": 1.0}})
    ctrl = _Recording(make_controller(resolve_method("m5", barrier), cfg))
    res = run(cfg, ctrl, batch_size=4, steps=60, seed=2, record=True)
    u = torch.stack(ctrl.outputs)
    assert u.shape == (60, 4, len(cfg.platoon.cavs)) and bool(torch.isfinite(u).all())
    assert bool((u >= cfg.platoon.a_min - 1e-9).all() and (u <= cfg.platoon.a_max + 1e-9).all())
    assert V2V_KEYS <= set(res.metrics)
    tr = res.trajectory
    assert tr is not None and tr.obs_v is not None and bool((tr.obs_v >= 0).all())
    if v2v.get("noise_std_v", 0) > 0 and v2v.get("delay_steps", 0) < 50:
        assert bool((res.metrics["v2v_clamped"] > 0).all())  # negative readings did occur
    for k in ("collision", "min_h", "aave", "avg_time_headway"):
        assert bool(torch.isfinite(res.metrics[k].double()).all()), k


def test_cli_stress_braking_barrier_with_velocity_noise_completes(tmp_path: Path) -> None:
    """``stress --controllers m5-braking,m5-jerk,m5-informed`` (the barriers that read the
    velocities' braking distances) with ``v2v.noise_std_v: 0.5`` on episodes where the platoon
    comes to a standstill (so noisy velocity readings go below 0): exit 0, results."""
    cfgf = tmp_path / "c.yaml"
    cfgf.write_text(
        "stress:\n  scenario: brake\n  steps: 60\n  bootstrap: 100\n  onset: [1.0, 1.0]\n"
        "  brake_magnitude: [5.0, 5.0]\n  brake_duration: [6.0, 6.0]\n  brake_vehicles: [0]\n"
        "v2v:\n  noise_std_v: 0.5\n"
    )
    out = tmp_path / "out"
    res = safeplatoon("stress", "--controllers", "m5-braking,m5-jerk,m5-informed", "--episodes", "3",
                      "--config", str(cfgf), "--out", str(out))
    assert res.returncode == 0, res.stderr[-2000:]
    assert "Traceback" not in res.stderr
    import json

    for name in ("m5-braking", "m5-jerk", "m5-informed"):
        assert json.loads((out / "stress.json").read_text())[name]["episodes"] == 3, name
    rows = (out / "stress.csv").read_text().splitlines()
    assert len(rows) == 1 + 3 * 3, rows  # a row per episode and controller


@settings(max_examples=15, deadline=None)
@given(d=st.integers(0, 6), p=st.sampled_from([0.0, 0.3, 0.9]))
def test_readings_age_and_own_values(d: int, p: float) -> None:
    """The filter's :class:`Readings`: a received value is ``min(k, d)`` steps old, a held one a
    step older each step; each vehicle's own readings are its current truth (no noise set); at a
    masked reset both restart for those environments only."""
    T, B, n = 25, 4, 5
    states = _random_states(T, B, n, seed=2)
    f = ObservationFilter(V2VConfig(delay_steps=d, loss_prob=p), B, n, seed=1)
    f.reset(states[0])
    r = f.readings()
    assert torch.equal(r.age, torch.zeros(B, n + 1, dtype=torch.long)) and (r.std_s, r.std_v) == (0.0, 0.0)
    age = torch.zeros(B, n + 1, dtype=torch.long)
    for k in range(1, T):
        ob = f.observe(states[k])
        got = ob.v == states[max(k - d, 0)].v  # continuous random states: equal only if received
        if d > 0 and k - d > 0:
            assert not bool((ob.v == states[k].v).any())  # nothing fresher than d steps arrives
        age = torch.where(got, min(k, d), age + 1)
        r = f.readings()
        assert torch.equal(r.age, age), k
        assert torch.equal(r.own_s, states[k].s) and torch.equal(r.own_v, states[k].v)
    mask = torch.tensor([True, False, True, False])
    f.reset(states[0], mask=mask)
    r = f.readings()
    assert torch.equal(r.age[mask], torch.zeros(2, n + 1, dtype=torch.long))
    assert torch.equal(r.age[~mask], age[~mask]) and torch.equal(r.own_v[mask], states[0].v[mask])
    f.observe(states[1])
    assert torch.equal(f.readings().age[mask], torch.full((2, n + 1), min(1, d)).where(
        f.observed.v[mask] == states[0].v[mask] if d else f.observed.v[mask] == states[1].v[mask],
        torch.ones(2, n + 1, dtype=torch.long)))


def test_own_readings_spacing_noisy_speed_exact_packets_draws_unchanged() -> None:
    """Own spacing readings carry the sensor noise (std within chi-square bounds, independent of
    the packets' noise) from their own generator, own speeds are exact: the packets' observed
    values are those of a filter whose readings nobody reads."""
    B, n, T, sv, ss = 300, 6, 20, 0.5, 1.0
    states = _random_states(T, B, n, seed=5)
    cfg = V2VConfig(delay_steps=2, loss_prob=0.2, noise_std_s=ss, noise_std_v=sv)
    f, g = ObservationFilter(cfg, B, n, seed=9), ObservationFilter(cfg, B, n, seed=9)
    f.reset(states[0]), g.reset(states[0])
    es = []
    for k in range(1, T):
        ob, og = f.observe(states[k]), g.observe(states[k])
        r = f.readings()
        assert torch.equal(ob.s, og.s) and torch.equal(ob.v, og.v) and torch.equal(ob.a, og.a)
        assert torch.equal(r.own_v, states[k].v) and (r.std_s, r.std_v) == (ss, sv)
        es.append((r.own_s - states[k].s).reshape(-1))
    e = torch.cat(es)
    lo, hi = stats.chi2.ppf([1e-6, 1 - 1e-6], e.numel())
    assert lo <= float((e**2).sum()) / ss**2 <= hi
    h = ObservationFilter(V2VConfig(noise_std_s=ss), B, n, seed=9)  # no delay, no loss
    h.reset(states[0])
    prod = torch.cat([((h.observe(st_).s - st_.s) * (h.readings().own_s - st_.s)).reshape(-1)
                      for st_ in states[1:]])
    assert abs(float(prod.mean())) < 6 * ss * ss / math.sqrt(prod.numel())  # uncorrelated draws


def _consistent_states(T: int, B: int, n: int, dt: float, seed: int = 0) -> list[PlatoonState]:
    """States whose ``a`` (slowly changing) is the velocity increment over ``dt`` (as the
    simulator's), v >= 10 throughout."""
    g = torch.Generator().manual_seed(seed)
    v = 15.0 + torch.rand((B, n + 1), generator=g, dtype=D) * 5
    out = [PlatoonState(torch.rand((B, n), generator=g, dtype=D) * 30, v, torch.zeros(B, n + 1, dtype=D), 0)]
    a = torch.zeros(B, n + 1, dtype=D)
    for k in range(1, T):
        a = (a + 0.3 * torch.randn((B, n + 1), generator=g, dtype=D)).clamp(-3.0, 3.0)  # slowly changing
        v = v + dt * a
        out.append(PlatoonState(torch.rand((B, n), generator=g, dtype=D) * 30, v, a, k))
    return out


@pytest.mark.parametrize("d", [0, 3])
def test_velocity_estimate_fuses_samples_and_bridges_losses(d: int) -> None:
    """``v_hat``: exact (std 0) from the noise-free reset while no packet is lost; across lost
    packets its variance grows by ``(dt GAP_ACCEL_STD)^2`` per lost increment and every received
    sample shrinks it by the Kalman update ``var R / (var + R)``; with accelerations that change
    slowly (interpolation errors below ``GAP_ACCEL_STD``) its normalised errors are no larger
    than standard normal ones (chi-square upper bound) and it beats the raw readings."""
    from safeplatoon.loop.observation import GAP_ACCEL_STD

    dt, sv, T, B, n = 0.1, 0.5, 40, 200, 4
    states = _consistent_states(T, B, n, dt, seed=3)
    f = ObservationFilter(V2VConfig(delay_steps=d, noise_std_v=sv), B, n, seed=2, dt=dt)
    f.reset(states[0])
    for k in range(1, T):
        f.observe(states[k])
        r = f.readings()
        truth = states[max(k - d, 0)].v
        assert float((r.v_hat - truth).abs().max()) < 1e-9 and float(r.v_sd.max()) == 0.0
    f = ObservationFilter(V2VConfig(delay_steps=d, noise_std_v=sv, loss_prob=0.5), B, n, seed=2, dt=dt)
    ob = f.reset(states[0])
    ts = torch.zeros(B, n + 1, dtype=torch.long)
    var = torch.zeros(B, n + 1, dtype=D)
    z2, cnt, raw2, est2 = 0.0, 0, 0.0, 0.0
    for k in range(1, T):
        ob = f.observe(states[k])
        r = f.readings()
        new_ts = k - r.age
        got = new_ts != ts
        pri = var + (new_ts - ts - 1).clamp_min(0).to(D) * (dt * GAP_ACCEL_STD) ** 2
        var = torch.where(got, pri * sv**2 / (pri + sv**2), var)
        ts = new_ts
        assert torch.allclose(r.v_sd, var.sqrt(), rtol=1e-9, atol=1e-12), k
        truth = torch.stack([states[int(t_)].v[b] for b, t_ in enumerate(ts[:, 0])])[:, 0]
        sel = var[:, 0] > 0
        z2 += float((((r.v_hat[:, 0] - truth) / r.v_sd[:, 0])[sel] ** 2).sum())
        cnt += int(sel.sum())
        est2 += float(((r.v_hat[:, 0] - truth)[sel] ** 2).sum())
        raw2 += float(((ob.v[:, 0] - truth)[sel] ** 2).sum())
    assert cnt > 1000 and z2 <= stats.chi2.ppf(1 - 1e-6, cnt)
    assert est2 < 0.5 * raw2  # the fused estimate's error is well below the readings'


def test_velocity_estimate_is_never_negative_through_a_standstill() -> None:
    """Vehicles braking at 5 m/s^2 to a standstill (the floor: ``a`` jumps to 0), noisy readings,
    lost packets: the interpolated prior overshoots below 0, the estimate reads as 0 (no vehicle
    moves backwards), so a barrier reading it never sees a negative velocity."""
    dt, B, n, T = 0.1, 300, 3, 40
    g = torch.Generator().manual_seed(4)
    v = 1.0 + 2.0 * torch.rand(B, n + 1, generator=g, dtype=D)
    states = [PlatoonState(torch.full((B, n), 20.0, dtype=D), v, torch.zeros(B, n + 1, dtype=D), 0)]
    for k in range(1, T):
        v_new = (v - 5.0 * dt).clamp_min(0.0)
        states.append(PlatoonState(torch.full((B, n), 20.0, dtype=D), v_new, (v_new - v) / dt, k))
        v = v_new
    f = ObservationFilter(V2VConfig(noise_std_v=0.5, loss_prob=0.5), B, n, seed=1, dt=dt)
    f.reset(states[0])
    lowest = math.inf
    for st_ in states[1:]:
        f.observe(st_)
        lowest = min(lowest, float(f.readings().v_hat.min()))
    assert lowest == 0.0
