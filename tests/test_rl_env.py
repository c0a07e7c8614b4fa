"""The batched RL environment and the PettingZoo wrapper."""

from __future__ import annotations

import math

import torch
from pettingzoo.test import parallel_api_test

from safeplatoon.config import Config, build_config
from safeplatoon.loop.metrics import reward
from safeplatoon.loop.view import Layout, make_view
from safeplatoon.platoon.simulator import PlatoonState
from safeplatoon.rl.env import PlatoonVecEnv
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
