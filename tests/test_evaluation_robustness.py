"""evaluation.robustness: the unseen-episode and sine-grid measurements equal the runs they stand for."""

from __future__ import annotations

import pytest
import torch

from safeplatoon.config import ScenarioConfig, build_config
from safeplatoon.evaluation.robustness import paired_wins, sine_grid, summarise, unseen_training
from safeplatoon.loop.controllers import LinearController
from safeplatoon.loop.rollout import run
from safeplatoon.methods import get_method
from safeplatoon.platoon.scenarios import make_scenario


def test_unseen_training_is_the_readme_protocol_and_pairs_episodes() -> None:
    cfg = build_config({"platoon": {"steps": 200}})
    c = LinearController(cfg.platoon, cfg.linear)
    m = unseen_training(cfg, c, seeds=(1001, 1002), envs=3)
    ref = torch.cat([run(cfg, c, batch_size=3, seed=s).metrics["episode_return"] for s in (1001, 1002)])
    assert torch.equal(m["episode_return"], ref)
    res = run(cfg, c, batch_size=3, seed=1001, record=True)
    assert res.trajectory is not None
    tr = res.trajectory
    s_cav = torch.cat([tr.s[:, :, [1, 3]], tr.final_s[None][:, :, [1, 3]]])  # CAVs 2 and 4
    assert torch.equal(m["max_spacing"][:3], s_cav.amax(dim=(0, 2)))
    s = summarise(m)
    assert s["episodes"] == 6 and s["mean_return"] == float(ref.mean())
    assert paired_wins(m, m) == 0


def test_sine_grid_rows_are_single_runs() -> None:
    cfg = build_config({"platoon": {"steps": 150}})
    c = LinearController(cfg.platoon, cfg.linear)
    rows = sine_grid(cfg, c, (1.0, 2.5), (8.0,), ("cos",))
    assert [(r["phase"], r["period"], r["amplitude"]) for r in rows] == [("cos", 8.0, 1.0), ("cos", 8.0, 2.5)]
    sc = ScenarioConfig(name="sine", magnitude=2.5, period=8.0, sine_phase="cos")
    one = run(cfg.model_copy(update={"scenario": sc}), c, scenario=make_scenario(sc, cfg.platoon, 1))
    assert rows[1]["episode_return"] == float(one.metrics["episode_return"][0])
    assert rows[1]["avg_time_headway"] == float(one.metrics["avg_time_headway"][0])


def test_unseen_training_many_equals_one_by_one() -> None:
    """All controllers in one batched run per seed (blocks with the same head draws) give each
    controller the episodes unseen_training gives it alone."""
    from safeplatoon.config import Config
    from safeplatoon.evaluation.controllers import make_controller
    from safeplatoon.evaluation.robustness import (
        sine_grid,
        sine_grid_many,
        unseen_training,
        unseen_training_many,
    )
    from safeplatoon.loop.controllers import CarFollowingController, LinearController

    cfg = Config(platoon={"steps": 200})
    ctrls = {"m1": CarFollowingController(cfg.platoon), "linear": LinearController(cfg.platoon, cfg.linear),
             "m2": make_controller(get_method("m2"), cfg), "m5": make_controller(get_method("m5"), cfg)}
    grid = sine_grid_many(cfg, ctrls, (1.0, 3.5), (10.0, 20.0))
    for name, c in ctrls.items():
        for a, b in zip(grid[name], sine_grid(cfg, c, (1.0, 3.5), (10.0, 20.0)), strict=True):
            assert a.keys() == b.keys() and a["phase"] == b["phase"], name
            assert all(a[k] == pytest.approx(b[k], rel=1e-9) for k in a if k != "phase"), name
    many = unseen_training_many(cfg, ctrls, seeds=(1001, 1002), envs=3)
    for name, c in ctrls.items():
        one = unseen_training(cfg, c, seeds=(1001, 1002), envs=3)
        for k, v in one.items():
            assert v.shape == (6,)
            if v.dtype == torch.bool:
                assert torch.equal(many[name][k], v), (name, k)
            else:
                assert torch.allclose(many[name][k], v, rtol=1e-9, atol=1e-9), (name, k)
