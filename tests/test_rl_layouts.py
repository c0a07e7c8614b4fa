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
    assert len(got) == 21 and len({tuple(c) for c in got}) == 21  # all 21 placements of 2 in 7
    assert all(c == sorted(c) and 1 <= c[0] < c[1] <= 7 for c in got)
    assert draw_layouts(LayoutsConfig(n=7, cavs=2, groups=4), 0) == draw_layouts(LayoutsConfig(groups=4), 0)
    assert draw_layouts(LayoutsConfig(groups=4), 0) != draw_layouts(LayoutsConfig(groups=4), 1)


@pytest.mark.parametrize(("mappo", "field"), [
    ({"observation": "neighbours", "layouts": {"n": 3, "cavs": 4}}, "mappo.layouts.cavs"),
    ({"observation": "neighbours", "layouts": {"n": 3, "cavs": 1, "groups": 4}}, "mappo.layouts.groups"),
    ({"observation": "neighbours", "layouts": {"n": 1}}, "mappo.layouts.n"),
    ({"observation": "neighbours", "layouts": {"groups": 3}}, "mappo.layouts"),  # 3 does not divide 16
    ({"layouts": {"groups": 4}}, "mappo.layouts"),  # the paper observation exists for one layout only
    ({"observation": "neighbours", "layouts": {"share": 0.2}}, "mappo.layouts.share"),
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
    assert [e.pc.cavs for e in mix.envs] == mix.layouts and mix.layouts[0] != mix.layouts[1]
    pc1 = cfg.platoon.model_copy(update={"cavs": mix.layouts[1]})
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
