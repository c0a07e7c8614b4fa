"""Coverage of a conformal bound on a controller's own fresh rollouts, against closed forms."""

from __future__ import annotations

import statistics

import pytest
import torch

from safeplatoon.config import build_config
from safeplatoon.conformal import ConformalPredictor, load_default_predictor
from safeplatoon.conformal.threshold import score_mask
from safeplatoon.evaluation.coverage import own_coverage
from safeplatoon.evaluation.statistics import normal_quantile
from safeplatoon.evaluation.uncertainty import DEPLOYED_KEYS, deployed_coverage
from safeplatoon.loop.controllers import CarFollowingController
from safeplatoon.loop.view import KIND_CAV, Layout

SIGMA = 0.3  # m/s^2, Gaussian acceleration noise of every HDV
ENVS, STEPS = 4, 200


def _noisy():
    cfg = build_config({"platoon": {"hdv_noise_std": SIGMA, "steps": STEPS}})
    return cfg, load_default_predictor(cfg.platoon)


def _with_bound(base: ConformalPredictor, cfg, C: float, n: int = 200) -> ConformalPredictor:
    """``base``'s nets with ``n`` calibration scores all equal to ``C``."""
    return ConformalPredictor(cfg.platoon, base.hdv_net, base.cav_net, base.share,
                              torch.full((n,), C, dtype=torch.float64), 0.01)


def test_coverage_of_gaussian_driver_noise_matches_its_closed_form() -> None:
    """Deterministic FVD HDVs plus N(0, sigma^2) noise, M1 CAVs (both predicted to ~1e-4 by
    default.pt's nets): a CAV's score is the largest |noise| of its k HDV neighbours, so
    P(R <= C) = (2 Phi(C / sigma) - 1)^k, here k = 5 for both CAVs."""
    cfg, base = _noisy()
    C = 2 * SIGMA
    pred = _with_bound(base, cfg, C)
    assert pred.threshold == pytest.approx(C)
    lay = Layout.from_config(cfg.platoon)
    k = (score_mask(lay) & (lay.kind != KIND_CAV)).sum(dim=1).tolist()
    assert k == [5, 5]
    q = 2 * statistics.NormalDist().cdf(C / SIGMA) - 1
    closed = sum(q**ki for ki in k) / len(k)  # 0.7923
    rep = own_coverage(cfg, CarFollowingController(cfg.platoon), pred, envs=ENVS, steps=STEPS, seed=3,
                       level=0.9999)
    assert rep["n"] == ENVS * STEPS * 2 and rep["collided_rollouts"] == 0
    assert rep["coverage"] == rep["covered"] / rep["n"]
    lo, hi = rep["wilson"]
    assert lo < closed < hi and hi - lo < 0.09
    assert rep["coverage"] == pytest.approx(closed, abs=0.02)
    assert rep["threshold_C"] == pytest.approx(C) and rep["mean_bound"] == pytest.approx(C)
    # a bound one sigma lower covers far less, as the closed form says (0.24)
    low = own_coverage(cfg, CarFollowingController(cfg.platoon), _with_bound(base, cfg, SIGMA), envs=ENVS,
                       steps=STEPS, seed=3, level=0.9999)
    q1 = 2 * statistics.NormalDist().cdf(1.0) - 1
    assert low["wilson"][0] < q1**5 < low["wilson"][1]


def test_the_trivial_bound_covers_every_step_with_the_exact_wilson_ends() -> None:
    """Fewer than 1 / eps - 1 calibration scores: the rank is past N, C is the trivial bound
    a_max - a_min, every score is covered; Wilson at k = n: [n / (n + z^2), 1]."""
    cfg, base = _noisy()
    pred = _with_bound(base, cfg, 0.1, n=50)
    assert pred.threshold == 10.0
    rep = own_coverage(cfg, CarFollowingController(cfg.platoon), pred, envs=2, steps=50, seed=1)
    n = 2 * 50 * 2
    z = normal_quantile(0.95)
    assert (rep["covered"], rep["n"], rep["coverage"]) == (n, n, 1.0)
    assert rep["wilson"] == [pytest.approx(n / (n + z * z)), 1.0]
    assert rep["rollout_sd"] == 0.0


def test_deployed_coverage_is_own_coverage_without_the_new_fields() -> None:
    cfg, base = _noisy()
    pred = _with_bound(base, cfg, 2 * SIGMA)
    ctrl = CarFollowingController(cfg.platoon)
    own = own_coverage(cfg, ctrl, pred, envs=2, steps=50, seed=5)
    dep = deployed_coverage(cfg, ctrl, pred, envs=2, steps=50, seed=5)
    assert tuple(dep) == DEPLOYED_KEYS
    assert dep == {k: own[k] for k in DEPLOYED_KEYS}
    assert set(own) - set(dep) == {"covered", "wilson", "level", "mean_return"}
