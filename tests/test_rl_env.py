"""The batched RL environment and the PettingZoo wrapper."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from pettingzoo.test import parallel_api_test

from safeplatoon.config import Config, build_config
from safeplatoon.loop.metrics import reward
from safeplatoon.loop.view import Layout, make_view
from safeplatoon.platoon.simulator import PlatoonState
from safeplatoon.rl.env import PlatoonVecEnv, equilibrium_spacing, global_state, observation
from safeplatoon.rl.pettingzoo_env import PlatoonParallelEnv


def test_pettingzoo_parallel_api() -> None:
    env = PlatoonParallelEnv(build_config({"platoon": {"steps": 60}}))
    parallel_api_test(env, num_cycles=80)
    assert env.possible_agents == ["cav_2", "cav_4"]


def test_truncation_and_autoreset() -> None:
    cfg = build_config({"platoon": {"steps": 30}})
    env = PlatoonVecEnv(cfg, 3)
    env.reset()
    for k in range(30):
        r = env.step(torch.zeros(3, 2))
        assert bool(r.truncated.all()) == (k == 29)
    assert not r.terminated.any()
    # after auto-reset every platoon is back at equilibrium
    assert torch.allclose(r.state, torch.zeros_like(r.state))
    assert not torch.allclose(r.final_state, torch.zeros_like(r.final_state))


def test_collision_terminates_only_that_env() -> None:
    cfg = build_config({"platoon": {"steps": 1000}})
    env = PlatoonVecEnv(cfg, 2)
    env.reset()
    u = torch.tensor([[5.0, 0.0], [0.0, 0.0]])  # env 0: CAV 2 accelerates into HDV 1
    for _ in range(200):
        r = env.step(u)
        if r.terminated.any():
            break
    assert r.terminated.tolist() == [True, False]
    assert not r.truncated.any()
    assert env.t.tolist()[0] == 0 and env.t.tolist()[1] > 0


def test_reward_hand_computed() -> None:
    cfg = Config()
    s = torch.full((1, 7), 20.0, dtype=torch.float64)
    v = torch.full((1, 8), 15.0, dtype=torch.float64)
    s[0, 1] = 45.0  # CAV 2: TH = 3 >= 2.5 -> r_eff = -1
    v[0, 1] = 14.0  # HDV 1 (ahead of the first CAV)
    v[0, 4] = 17.0  # CAV 4 closing in on HDV 3 at 2 m/s: TTC = 20 / 2 = 10 > 4 -> 0
    s[0, 3] = 6.0  # now TTC = 3 -> log(3/4)
    v[0, 6] = 13.0  # HDV 6 behind the first CAV
    st = PlatoonState(s, v, torch.zeros_like(v), 0)
    r, rg, rl = reward(st, cfg.platoon, cfg.reward)
    ref = 14.0
    r_glob = -((15.0 - ref) ** 2) - sum((x - ref) ** 2 for x in [15.0, 15.0, 13.0, 15.0])
    r_loc = -1.0 + 0.0 + math.log(3.0 / 4.0)
    assert rg.item() == r_glob
    assert abs(rl.item() - r_loc) < 1e-12
    assert abs(r.item() - (0.1 * r_glob + 0.9 * r_loc)) < 1e-12


def test_view_window_and_comm_range() -> None:
    cfg = build_config({"platoon": {"comm_ahead": 1, "comm_behind": 2}})
    lay = Layout.from_config(cfg.platoon)
    assert lay.W == 4 and lay.ego_slot == 1
    assert lay.idx.tolist() == [[1, 2, 3, 4], [3, 4, 5, 6]]
    full = Layout.from_config(Config().platoon)
    assert full.W == 13 and full.mask.sum(dim=1).tolist() == [7, 7]
    st = PlatoonState(
        torch.arange(1, 8, dtype=torch.float64)[None],
        torch.arange(8, dtype=torch.float64)[None] + 10,
        torch.zeros(1, 8, dtype=torch.float64),
        0,
    )
    view = make_view(lay, st, 0.1)
    assert view.s[0, 0].tolist() == [1, 2, 3, 4] and view.v[0, 1].tolist() == [13, 14, 15, 16]
    assert view.v_prev[0, 0].tolist() == [10, 11, 12, 13]


# ---------------------------------------------------------------------------- observation kinds
_SHIFT_LAYOUTS = {"full": {}, "window": {"comm_ahead": 1, "comm_behind": 2}}


def _both(cfg: Config, s: torch.Tensor, v: torch.Tensor, kind: str) -> tuple[torch.Tensor, torch.Tensor]:
    pc, h = cfg.platoon, cfg.mappo.relative_headway
    lay = Layout.from_config(pc)
    state = PlatoonState(s, v, torch.zeros_like(v), 0)
    obs = observation(lay, make_view(lay, state, pc.dt), pc.s_star, pc.v_star, kind, h)  # type: ignore[arg-type]
    return obs, global_state(state, pc.s_star, pc.v_star, kind, h)  # type: ignore[arg-type]


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    shift=st.floats(0.5, 8.0) | st.floats(-8.0, -0.5),
    layout=st.sampled_from(sorted(_SHIFT_LAYOUTS)),
    equilibrium=st.booleans(),
    kind=st.sampled_from(["relative", "predecessor"]),
)
def test_relative_observation_ignores_the_cruise_speed(
    seed: int, shift: float, layout: str, equilibrium: bool, kind: str
) -> None:
    """Shifting every vehicle by ``(T_h dv, dv)`` (from an equilibrium ``(s_eq(v), v)`` of the CAV's
    rule to another, or any state by the same amount) leaves the ``relative`` and ``predecessor``
    observations and critic states unchanged; the ``paper`` ones move with the shift."""
    cfg = build_config({"platoon": _SHIFT_LAYOUTS[layout]})
    pc, h = cfg.platoon, cfg.mappo.relative_headway
    g = torch.Generator().manual_seed(seed)
    if equilibrium:
        v = torch.full((3, pc.n + 1), pc.v_star, dtype=torch.float64)
        s = equilibrium_spacing(v[:, 1:], pc.s_star, pc.v_star, h)
    else:
        v = 10.0 + 10.0 * torch.rand(3, pc.n + 1, generator=g, dtype=torch.float64)
        s = 8.0 + 30.0 * torch.rand(3, pc.n, generator=g, dtype=torch.float64)
    s2, v2 = s + h * shift, v + shift
    o1, x1 = _both(cfg, s, v, kind)
    o2, x2 = _both(cfg, s2, v2, kind)
    torch.testing.assert_close(o2, o1, atol=1e-5, rtol=0)
    torch.testing.assert_close(x2, x1, atol=1e-5, rtol=0)
    if equilibrium:  # at an equilibrium of the rule every deviation is zero
        lay = Layout.from_config(pc)
        assert float(o2[..., : 2 * lay.W].abs().max()) < 1e-5
        assert float(o2[..., 3 * lay.W].abs().max()) < 1e-5  # v_prev of the ego
    p1, y1 = _both(cfg, s, v, "paper")
    p2, y2 = _both(cfg, s2, v2, "paper")
    assert float((p2 - p1).abs().max()) >= 0.5 * abs(shift) - 1e-6
    assert float((y2 - y1).abs().max()) >= abs(shift) - 1e-6


def test_relative_observation_by_hand() -> None:
    """One state: ``v_ref`` = the mean velocity of the window, spacings against ``s_eq(v_ref)``."""
    cfg = build_config({"platoon": {"comm_ahead": 1, "comm_behind": 1}})
    h = cfg.mappo.relative_headway
    s = torch.tensor([[20.0, 22.0, 18.0, 21.0, 20.0, 19.0, 20.0]], dtype=torch.float64)
    v = torch.tensor([[16.0, 15.0, 14.0, 13.0, 12.0, 15.0, 15.0, 15.0]], dtype=torch.float64)
    obs, x = _both(cfg, s, v, "relative")
    # CAV 2 sees vehicles 1, 2, 3 (v = 15, 14, 13): v_ref = 14, s_eq = 20 + 1.1 (14 - 15) = 18.9
    v_ref, s_ref = 14.0, 20.0 + h * (14.0 - 15.0)
    W = 3
    assert obs[0, 0, :W].tolist() == pytest.approx([20.0 - s_ref, 22.0 - s_ref, 18.0 - s_ref], abs=1e-5)
    assert obs[0, 0, W : 2 * W].tolist() == pytest.approx([1.0, 0.0, -1.0], abs=1e-6)
    assert float(obs[0, 0, 3 * W]) == pytest.approx(15.0 - v_ref, abs=1e-6)  # v_prev of CAV 2 = v_1
    vm = float(v.mean())  # the critic: the whole platoon, head included
    assert x[0].tolist() == pytest.approx(
        [*(float(a) - 20.0 - h * (vm - 15.0) for a in s[0]), *(float(b) - vm for b in v[0])], abs=1e-5)
    with pytest.raises(ValueError, match=r"mappo\.observation"):
        _both(cfg, s, v, "absolute")


def test_predecessor_observation_by_hand() -> None:
    """The same state under ``predecessor``: each CAV's ``v_ref`` is its predecessor's velocity
    ``v_{j-1}``, the critic's the head's ``v_0``; spacings against ``s_eq(v_ref)``."""
    cfg = build_config({"platoon": {"comm_ahead": 1, "comm_behind": 1}})
    h = cfg.mappo.relative_headway
    s = torch.tensor([[20.0, 22.0, 18.0, 21.0, 20.0, 19.0, 20.0]], dtype=torch.float64)
    v = torch.tensor([[16.0, 15.0, 14.0, 13.0, 12.0, 15.0, 15.0, 15.0]], dtype=torch.float64)
    obs, x = _both(cfg, s, v, "predecessor")
    W = 3
    # CAV 2 (window: vehicles 1, 2, 3) follows vehicle 1 (v = 15); CAV 4 (3, 4, 5) follows 3 (v = 13)
    for j, (v_ref, sl, vl) in enumerate([(15.0, [20.0, 22.0, 18.0], [15.0, 14.0, 13.0]),
                                          (13.0, [18.0, 21.0, 20.0], [13.0, 12.0, 15.0])]):
        s_ref = 20.0 + h * (v_ref - 15.0)
        assert obs[0, j, :W].tolist() == pytest.approx([a - s_ref for a in sl], abs=1e-5)
        assert obs[0, j, W : 2 * W].tolist() == pytest.approx([b - v_ref for b in vl], abs=1e-5)
        assert float(obs[0, j, 3 * W]) == pytest.approx(0.0, abs=1e-6)  # v_prev - v_ref = 0 by definition
    assert x[0].tolist() == pytest.approx(
        [*(float(a) - 20.0 - h * (16.0 - 15.0) for a in s[0]), *(float(b) - 16.0 for b in v[0])], abs=1e-5)


def test_env_uses_the_configured_observation() -> None:
    """At the paper's equilibrium both kinds agree (zero deviations); once the head has moved the
    platoon to another speed they differ, and the env follows ``mappo.observation``."""
    out = {}
    for kind in ("paper", "relative"):
        env = PlatoonVecEnv(build_config({"mappo": {"observation": kind}}), 2, seed=3)
        obs0, state0, _ = env.reset()
        out[kind] = (obs0, state0)
        assert env.obs_kind == kind
    torch.testing.assert_close(out["paper"][0], out["relative"][0])
    torch.testing.assert_close(out["paper"][1], out["relative"][1])
    env = PlatoonVecEnv(build_config({"mappo": {"preset": "candidate"}}), 1, seed=0)
    assert env.obs_kind == "relative"
    st0 = env.sim.state
    shifted = PlatoonState(st0.s + 1.1 * 2.0, st0.v + 2.0, st0.a, 0)
    rel = env._obs(shifted)
    env_p = PlatoonVecEnv(Config(), 1, seed=0)
    pap = env_p._obs(shifted)
    assert float(rel[0][..., :26].abs().max()) < 1e-5 and float(pap[0][..., :26].abs().max()) > 1.0


def test_env_component_is_the_mix_component_of_each_episode() -> None:
    """``PlatoonVecEnv.component``: 0 (paper) for every environment without a robust mix; under it
    the component each environment's current episode drew, redrawn at its reset."""
    env = PlatoonVecEnv(build_config({"platoon": {"steps": 5}}), num_envs=3, seed=0)
    env.reset()
    assert env.component().tolist() == [0, 0, 0]
    mix = {"name": "robust", "w_paper": 0.0, "w_brake": 0.0, "w_sine": 1.0, "w_hdv_accel": 0.0,
           "w_cruise": 1.0, "population_weights": {"paper": 1.0}, "onset": [0.0, 0.2]}
    env = PlatoonVecEnv(build_config({"platoon": {"steps": 5}, "train_mix": mix}), num_envs=64, seed=0)
    env.reset()
    c = env.component()
    assert set(c.tolist()) == {2, 4}  # sine and cruise only
    assert torch.equal(c, env.scenario.params["component"])
    for _ in range(5):
        env.step(torch.zeros(64, env.m))
    assert not torch.equal(env.component(), c)  # every episode ended after 5 steps and redrew
