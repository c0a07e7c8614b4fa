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


# --------------------------------------------------------------------------- fuel (Bowyer et al. 1985)
@pytest.mark.parametrize(
    ("v", "a", "expected"),
    [
        # R = 0.333 + 0.00108 v^2 + 1.2 a; f = 0.444 + 0.09 R v + 0.054 max(a, 0)^2 v, by hand
        (15.0, 0.0, 0.444 + 0.09 * (0.333 + 0.243) * 15),  # 1.2216 mL/s: cruise at v*
        (15.0, 1.0, 0.444 + 0.09 * (0.333 + 0.243 + 1.2) * 15 + 0.054 * 15),  # 3.6516
        (10.0, 0.5, 0.444 + 0.09 * (0.333 + 0.108 + 0.6) * 10 + 0.054 * 0.25 * 10),  # 1.5159
        (20.0, -0.5, 0.444 + 0.09 * (0.333 + 0.432 - 0.6) * 20),  # R = 0.165 > 0, no a^2 term: 0.741
        (0.0, 0.0, 0.444),  # standing: the idle rate
        (15.0, -1.0, 0.444),  # R = -0.624 <= 0: the idle rate
        (5.0, -5.0, 0.444),  # R = -5.64 <= 0
    ],
)
def test_fuel_rate_is_the_closed_form(v: float, a: float, expected: float) -> None:
    from safeplatoon.loop.metrics import fuel_rate

    got = fuel_rate(torch.tensor([v], dtype=torch.float64), torch.tensor([a], dtype=torch.float64))
    assert float(got[0]) == pytest.approx(expected, abs=1e-12)


def test_fuel_rate_values_spelt_out() -> None:
    from safeplatoon.loop.metrics import fuel_rate

    v = torch.tensor([[15.0, 15.0], [10.0, 20.0]], dtype=torch.float64)
    a = torch.tensor([[0.0, 1.0], [0.5, -0.5]], dtype=torch.float64)
    assert fuel_rate(v, a).flatten().tolist() == pytest.approx([1.2216, 3.6516, 1.5159, 0.741], abs=1e-12)


def test_fuel_metric_pairs_each_state_with_the_step_it_starts_and_stops_at_the_collision() -> None:
    from safeplatoon.loop.metrics import fuel_rate

    cfg = build_config({"platoon": {"steps": 400}, "scenario": {"name": "training"}})
    pc = cfg.platoon
    safe = CarFollowingController(pc)
    ks = []
    for ctrl in (FullThrottle(safe, 20), FullThrottle(safe, 10**9)):  # collides / does not
        r = run(cfg, ctrl, batch_size=1, record=True, seed=3)
        tr = r.trajectory
        assert tr is not None
        fct = float(r.metrics["first_collision_time"][0])
        k = int(fct / pc.dt + 0.5) if fct >= 0 else pc.steps  # states before the first collision
        # state j's speeds with the acceleration applied from j to j + 1 (tr.a[j]), followers 1..n
        per_state = fuel_rate(tr.v[:k, 0, 1:], tr.a[:k, 0, 1:]).mean(dim=1)
        assert float(r.metrics["fuel_rate"][0]) == pytest.approx(float(per_state.mean()), rel=1e-12)
        # not the head's, nor an off-by-one pairing with the acceleration that led to the state
        shifted = fuel_rate(tr.v[1:k, 0, 1:], tr.a[: k - 1, 0, 1:]).mean(dim=1).mean()
        assert float(r.metrics["fuel_rate"][0]) != pytest.approx(float(shifted), rel=1e-6)
        ks.append(k)
    assert 20 < ks[0] < pc.steps == ks[1]  # the means of the first run stop at its collision
