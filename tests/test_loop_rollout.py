"""``rollout``: the one loop over time steps (``closed_loop``) and trajectory slicing/joining."""

from __future__ import annotations

import torch

from safeplatoon.config import build_config
from safeplatoon.loop.controllers import CarFollowingController
from safeplatoon.loop.rollout import closed_loop, join_trajectories, run
from safeplatoon.platoon.scenarios import make_scenario
from safeplatoon.platoon.simulator import PlatoonSimulator


def test_closed_loop_stopped_early_freezes_the_recording() -> None:
    """A loop told to stop after step 4 (as a SUMO episode at its first collision) holds the last
    state with a = 0 for the remaining steps; its first steps equal the full run's."""
    cfg = build_config({"platoon": {"steps": 10}, "scenario": {"name": "sine"}})
    pc = cfg.platoon
    sim = PlatoonSimulator(pc, 2, seed=0, drivers=cfg.drivers)
    scen = make_scenario(cfg.scenario, pc, 2)
    sim.reset(v0=scen.initial_head_velocity())
    acc, rec = closed_loop(cfg, sim, CarFollowingController(pc), scen, None, batch_size=2, steps=10,
                           record=True, stop=lambda: sim.state.k >= 4)
    assert len(rec.s) == 4 and sim.state.k == 4
    assert acc.summary(pc.dt)["min_h"].shape == (2,)
    tr = rec.trajectory(sim.state, pc.dt, 10)
    assert tr.s.shape == (10, 2, pc.n) and torch.equal(tr.s[4:], sim.state.s.expand(6, 2, pc.n))
    assert torch.equal(tr.a[4:], torch.zeros(6, 2, pc.n + 1, dtype=tr.a.dtype))
    full = run(cfg, CarFollowingController(pc), batch_size=2, scenario=make_scenario(cfg.scenario, pc, 2),
               record=True, seed=0)
    assert full.trajectory is not None and torch.equal(tr.s[:4], full.trajectory.s[:4])
    assert not torch.equal(tr.v[4:], full.trajectory.v[4:])  # the full run went on


def test_batch_slice_and_join_are_inverse() -> None:
    cfg = build_config({"platoon": {"steps": 6}, "v2v": {"delay_steps": 1}})
    res = run(cfg, CarFollowingController(cfg.platoon), batch_size=5, record=True)
    tr = res.trajectory
    assert tr is not None and tr.obs_s is not None
    parts = [tr.batch_slice(0, 2), tr.batch_slice(2, 5)]
    assert parts[1].s.shape[1] == 3 and parts[1].obs_a is not None and parts[1].final_v.shape[0] == 3
    back = join_trajectories(parts)
    for f in ("s", "v", "a", "final_s", "final_v", "obs_s", "obs_v", "obs_a"):
        assert torch.equal(getattr(back, f), getattr(tr, f)), f
