"""``safeplatoon.loop.metrics``: the means of a run that collided run up to the collision."""

from __future__ import annotations

import pytest
import torch

from safeplatoon.config import build_config
from safeplatoon.loop.controllers import CarFollowingController
from safeplatoon.loop.rollout import run
from safeplatoon.loop.view import CAVView


class FullThrottle:
    """Every CAV at full acceleration from step ``start``: it runs into the vehicle ahead."""

    name = "throttle"

    def __init__(self, inner: CarFollowingController, start: int) -> None:
        self.inner, self.start = inner, start

    def reset(self, batch_size: int) -> None:
        self.inner.reset(batch_size)

    def act(self, view: CAVView) -> torch.Tensor:
        u = self.inner.act(view)
        return torch.full_like(u, 5.0) if view.k >= self.start else u

    def stats(self) -> dict[str, torch.Tensor]:
        return {}


def test_means_of_a_run_that_collided_stop_at_the_collision() -> None:
    cfg = build_config({"platoon": {"steps": 400}, "scenario": {"name": "training"}})
    pc = cfg.platoon
    safe = CarFollowingController(pc)
    # environment 0 collides (full throttle from 2 s), environment 1 does not (no throttle in 400 steps)
    ctrl = [FullThrottle(safe, 20), FullThrottle(safe, 10**9)]
    res = [run(cfg, c, batch_size=1, record=True, seed=3) for c in ctrl]
    crash, calm = res
    assert bool(crash.metrics["collision"][0]) and not bool(calm.metrics["collision"][0])
    for r in res:
        tr = r.trajectory
        assert tr is not None
        cav = torch.tensor(pc.cavs)
        s_all = torch.cat([tr.s[:, 0], tr.final_s])  # (T + 1, n)
        hit = (s_all[:, pc.first_cav - 1:] <= 0).any(dim=1)
        k = int(hit.nonzero()[0]) if bool(hit.any()) else pc.steps  # states before the first collision
        th = (tr.s[:k, 0, cav - 1] / tr.v[:k, 0, cav].clamp_min(pc.th_v_min)).mean(dim=1)
        aave = (tr.v[:k, 0, 1:] - tr.v[:k, 0, :1]).abs().mean(dim=1)
        # the same sum in another order: equal to rounding
        assert float(r.metrics["avg_time_headway"][0]) == pytest.approx(float(th.mean()), rel=1e-12)
        assert float(r.metrics["aave"][0]) == pytest.approx(float(aave.mean()), rel=1e-12)
        assert float(r.metrics["avg_time_headway"][0]) > 0
    # the collided run: up to its collision, not over the whole run (whose spacing went negative)
    tr = crash.trajectory
    assert tr is not None
    k = int(crash.metrics["first_collision_time"][0] / pc.dt + 0.5)
    assert 20 < k < pc.steps
    cav = torch.tensor(pc.cavs)
    whole = (tr.s[:, 0, cav - 1] / tr.v[:, 0, cav].clamp_min(pc.th_v_min)).mean()
    assert float(whole) < float(crash.metrics["avg_time_headway"][0])
    assert float(tr.s[k:, 0, cav - 1].min()) < 0
