"""Training over platoon layouts: the drawn placements and the layout-group environment."""

from __future__ import annotations

import pytest
import torch

from safeplatoon.config import ConfigError, build_config
from safeplatoon.config.layouts import LayoutsConfig
from safeplatoon.platoon.population import derive_seed
from safeplatoon.rl.env import PlatoonVecEnv
from safeplatoon.rl.layouts import LayoutMixEnv, draw_layouts
from safeplatoon.rl.neighbours import STATE_FEATURES, obs_dim


def test_draw_layouts_distinct_sorted_and_seeded() -> None:
    lc = LayoutsConfig(n=7, cavs=2, groups=21)
    got = draw_layouts(lc, 0)
    assert len(got) == 21 and len({tuple(c) for _, c in got}) == 21  # all 21 placements of 2 in 7
    assert all(n == 7 and c == sorted(c) and 1 <= c[0] < c[1] <= 7 for n, c in got)
    sized = draw_layouts(LayoutsConfig(n=4, n_max=12, cavs=2, groups=20), 0)
    ns = [n for n, _ in sized]
    assert min(ns) >= 4 and max(ns) <= 12 and len(set(ns)) >= 5 and all(max(c) <= n for n, c in sized)
    assert draw_layouts(LayoutsConfig(n=7, cavs=2, groups=4), 0) == draw_layouts(LayoutsConfig(groups=4), 0)
    assert draw_layouts(LayoutsConfig(groups=4), 0) != draw_layouts(LayoutsConfig(groups=4), 1)


@pytest.mark.parametrize(("mappo", "field"), [
    ({"observation": "neighbours", "layouts": {"n": 3, "cavs": 4}}, "mappo.layouts.cavs"),
    ({"observation": "neighbours", "layouts": {"n": 3, "cavs": 1, "groups": 4}}, "mappo.layouts.groups"),
    ({"observation": "neighbours", "layouts": {"n": 1}}, "mappo.layouts.n"),
    ({"observation": "neighbours", "layouts": {"groups": 3}}, "mappo.layouts"),  # 3 does not divide 16
    ({"observation": "neighbours", "layouts": {"share": 0.2}}, "mappo.layouts.share"),
    ({"observation": "neighbours", "layouts": {"n": 7, "n_max": 5}}, "mappo.layouts.n_max"),
    ({"observation": "neighbours", "layouts": {"adv_norm": "env"}}, "mappo.layouts.adv_norm"),
    ({"observation": "neighbours", "layouts": {"n": 2, "n_max": 3, "cavs": 2, "groups": 8}},
     "mappo.layouts.groups"),  # 1 + 3 layouts of 2 CAVs in 2..3 vehicles
])
def test_bad_layouts_are_refused_naming_the_field(mappo: dict[str, object], field: str) -> None:
    with pytest.raises(ConfigError, match=rf"^field '{field}': .*(allowed|unknown field|greater)"):
        build_config({"mappo": mappo})


def test_layout_mix_env_concatenates_its_groups() -> None:
    """Each group is the env of its own layout (same observations, rewards, collisions as that
    env alone with the group's seed), the batch is the groups' in order."""
    cfg = build_config({"platoon": {"steps": 20}, "mappo": {
        "observation": "neighbours", "envs": 4, "batch_size": 64, "layouts": {"groups": 2}}})
    mix = LayoutMixEnv(cfg, 4, seed=5)
    obs, state, view = mix.reset()
    assert obs.shape == (4, 2, obs_dim(3)) and state.shape == (4, 7 * STATE_FEATURES)
    assert view.s.shape == (4, 2, 13)
    assert [(e.pc.n, e.pc.cavs) for e in mix.envs] == mix.layouts and mix.layouts[0] != mix.layouts[1]
    pc1 = cfg.platoon.model_copy(update={"cavs": mix.layouts[1][1]})
    alone = PlatoonVecEnv(cfg.model_copy(update={"platoon": pc1}), 2, seed=derive_seed(5, "layouts", 1))
    alone.reset()
    u = torch.linspace(-2, 2, 8).reshape(4, 2)
    for _ in range(25):  # through an auto-reset at 20 steps
        es, ea = mix.step(u), alone.step(u[2:])
        torch.testing.assert_close(es.reward[2:], ea.reward, rtol=0, atol=0)
        torch.testing.assert_close(es.obs[2:], ea.obs, rtol=0, atol=0)
        parts = [e.sim.state for e in mix.envs]
        torch.testing.assert_close(mix.sim.state.v, torch.cat([p.v for p in parts]), rtol=0, atol=0)
    assert es.obs.shape == (4, 2, obs_dim(3)) and es.reward.shape == (4,)
    # a group on its own layout gives what the mix gives for its rows
    g1 = mix.envs[1]
    torch.testing.assert_close(es.state[2:], g1._obs(g1.sim.state)[1], rtol=0, atol=0)
    assert mix.t.tolist() == [5, 5, 5, 5]
    mix.t = torch.tensor([1, 2, 3, 4])
    assert mix.envs[1].t.tolist() == [3, 4]


def test_layout_mix_env_of_several_sizes_pads_views_and_critic_rows() -> None:
    """Groups of 5 and 9 vehicles: one critic state of 9 rows each (zero rows past a group's n),
    views padded to the 17-slot window of 9 vehicles with the ego in column 8, and the padded
    simulator state round-trips (a resume)."""
    cfg = build_config({"platoon": {"steps": 20}, "mappo": {
        "observation": "neighbours", "envs": 4, "batch_size": 64,
        "layouts": {"n": 5, "n_max": 9, "cavs": 2, "groups": 2}}})
    mix = LayoutMixEnv(cfg, 4, seed=0)
    while len({n for n, _ in mix.layouts}) < 2:  # a seed whose two groups differ in size
        mix = LayoutMixEnv(cfg, 4, seed=int(torch.randint(1, 10**6, (1,))))
    obs, state, view = mix.reset()
    big = max(n for n, _ in mix.layouts)
    assert obs.shape == (4, 2, obs_dim(3)) and state.shape == (4, big * STATE_FEATURES)
    assert view.s.shape == (4, 2, 2 * big - 1) and mix.layout.ego_slot == big - 1
    rows = state.reshape(4, big, STATE_FEATURES)
    for g, (n, _) in enumerate(mix.layouts):
        assert rows[2 * g : 2 * g + 2, :n, 0].eq(1).all() and rows[2 * g : 2 * g + 2, n:].abs().sum() == 0
        torch.testing.assert_close(view.s[2 * g : 2 * g + 2, :, big - 1], mix.envs[g].sim.state.s[:, [
            c - 1 for c in mix.envs[g].pc.cavs]].float().to(view.s.dtype), rtol=0, atol=0)
    for _ in range(3):
        mix.step(torch.ones(4, 2))
    saved = mix.sim.state.clone()
    before = mix._obs(saved)[0]
    for _ in range(3):
        mix.step(torch.ones(4, 2))
    mix.sim.state = saved
    torch.testing.assert_close(mix._obs(mix.sim.state)[0], before, rtol=0, atol=0)


def test_layout_mix_env_of_several_cav_counts_pads_the_agents() -> None:
    """Groups of 1..3 CAVs: observations and views padded to the largest count with zero agents,
    ``agent_mask`` says which are real, and a group's step only reads its own agents' actions."""
    cfg = build_config({"platoon": {"steps": 20}, "mappo": {
        "observation": "neighbours", "envs": 6, "batch_size": 60,
        "layouts": {"n": 7, "cavs": 1, "cavs_max": 3, "groups": 3}}})
    seed = 0
    mix = LayoutMixEnv(cfg, 6, seed=seed)
    while len({len(c) for _, c in mix.layouts}) < 2:  # a seed whose groups differ in count
        seed += 1
        mix = LayoutMixEnv(cfg, 6, seed=seed)
    counts = [len(c) for _, c in mix.layouts]
    m = max(counts)
    obs, _, view = mix.reset()
    assert mix.m == m and obs.shape == (6, m, obs_dim(3)) and view.s.shape == (6, m, 13)
    want = torch.tensor([[j < c for j in range(m)] for c in counts for _ in range(2)])
    assert torch.equal(mix.agent_mask, want)
    assert obs[~want].abs().sum() == 0 and view.v[~want].abs().sum() == 0
    u = torch.zeros(6, m)
    u[~want] = 5.0  # actions of padded agents must not move anything
    es = mix.step(u)
    assert es.obs.shape == (6, m, obs_dim(3)) and es.final_obs[~want].abs().sum() == 0
    torch.testing.assert_close(es.state, mix._obs(mix.sim.state)[1], rtol=0, atol=0)
    for e in mix.envs:  # every real CAV applied its 0 (the padded agents' 5 m/s^2 went nowhere)
        assert float(e.sim.state.a[:, e.pc.cavs].abs().max()) == 0.0
    with pytest.raises(ConfigError,
                       match=r"^field 'mappo.layouts.cavs_max': 9 outside cavs..n; allowed: 1..7"):
        build_config({"mappo": {"observation": "neighbours", "layouts": {"n": 7, "cavs": 1, "cavs_max": 9}}})


def test_layout_mix_env_component_is_its_groups_components_in_order() -> None:
    """``LayoutMixEnv.component`` (read by ``mappo.adv_norm_groups = component``): each group env's
    own mix components, in the batch's order; all 0 without a robust mix."""
    mix_cfg = {"name": "robust", "w_paper": 0.0, "w_brake": 0.0, "w_sine": 1.0, "w_hdv_accel": 0.0,
               "w_cruise": 1.0, "population_weights": {"paper": 1.0}, "onset": [0.0, 0.2]}
    mappo = {"observation": "neighbours", "envs": 32, "batch_size": 64, "layouts": {"groups": 2}}
    plain = LayoutMixEnv(build_config({"platoon": {"steps": 5}, "mappo": mappo}), 32, seed=3)
    plain.reset()
    assert plain.component().tolist() == [0] * 32
    cfg = build_config({"platoon": {"steps": 5}, "mappo": mappo, "train_mix": mix_cfg})
    mix = LayoutMixEnv(cfg, 32, seed=3)
    mix.reset()
    c = mix.component()
    assert c.shape == (32,) and set(c.tolist()) == {2, 4}  # sine and cruise only
    assert torch.equal(c, torch.cat([e.scenario.params["component"] for e in mix.envs]))
