"""The shipped predictors on the controller they protect: fresh rollouts of the shipped M5 behind
its layer under the training disturbance (seed 777, the seed of reproduce's coverage rollouts,
never a calibration seed), scoring each predictor's bound ``R <= C`` per (step, CAV).

What is true, pinned: ``default.pt`` (calibrated on M1 CAVs, the one M5 runs with) covers only
about 0.6 % of M5's own steps (full reproduce: 0.00590625 over 32000 scores; a known failure the
README reports), and ``paper-m5.pt`` (fitted on M5's own rollouts) covers ``1 - eps``. Tolerance:
3 binomial standard deviations over the (rollout, step) rows (the two CAVs of a step share most of
their neighbours, so a step counts once), for ``paper-m5.pt`` also of its calibration quantile.
"""

from __future__ import annotations

import math

import pytest
import torch

from safeplatoon.config import build_config
from safeplatoon.conformal import load_predictor
from safeplatoon.conformal.coverage import conformal_predictor_of
from safeplatoon.evaluation.claims import CLAIMS, Evidence
from safeplatoon.evaluation.controllers import make_controller
from safeplatoon.evaluation.uncertainty import deployed_coverage
from safeplatoon.methods import get_method
from safeplatoon.presets import population_predictor_path

ENVS, STEPS, SEED = 8, 500, 777
DEFAULT_ON_M5 = 0.00590625  # reproduce's uncertainty_paper_coverage (16 x 1000 steps, seed 777)


def _cfg():  # type: ignore[no-untyped-def]
    return build_config({"scenario": {"name": "training"}})


def _rows(n: int, m: int) -> float:
    return n / m


def test_shipped_thresholds_are_the_conformal_rank_of_their_scores() -> None:
    """``C`` is the ``ceil((N+1)(1-eps))``-th smallest calibration score (split conformal), for
    both shipped paper-driver predictors: recomputed here from the stored scores."""
    pc = _cfg().platoon
    for name, c in (("default.pt", 0.0015021088477489286), ("paper-m5.pt", 0.5538016036152804)):
        pred = load_predictor(population_predictor_path("paper").parent / name, pc)
        scores = torch.sort(pred.cal_scores.flatten().double()).values
        k = math.ceil((scores.numel() + 1) * (1 - pred.eps))
        assert float(pred.threshold) == pytest.approx(float(scores[k - 1]), abs=1e-15)
        assert float(pred.threshold) == pytest.approx(c, abs=1e-12)
        assert pred.eps == 0.01


@pytest.mark.slow
def test_default_predictor_does_not_cover_m5s_own_steps() -> None:
    cfg = _cfg()
    m5 = make_controller(get_method("m5"), cfg)
    pred = conformal_predictor_of(m5)  # the very predictor M5's layer uses: default.pt
    assert pred is not None and float(pred.threshold) == pytest.approx(0.0015021088477489286, abs=1e-12)
    rep = deployed_coverage(cfg, m5, pred, envs=ENVS, steps=STEPS, seed=SEED)
    m = len(cfg.platoon.cavs)
    assert rep["n"] == ENVS * STEPS * m and rep["collided_rollouts"] == 0
    p = DEFAULT_ON_M5
    tol = 3 * math.sqrt(p * (1 - p) / _rows(rep["n"], m))
    assert abs(rep["coverage"] - p) <= tol, (rep["coverage"], tol)
    assert rep["coverage"] < 0.05  # nowhere near 1 - eps = 0.99
    # the claim on this evidence: not reproduced, as in the full run's claims.json
    unc = {"paper": {"coverage": {**rep, "tolerance": tol, "within_tolerance": rep["coverage"] >= 0.99 - tol},
                     "predictor": "default.pt"}}
    ev = Evidence({}, {}, {}, {}, None, uncertainty=unc)
    claim = next(c for c in CLAIMS if c.id == "uncertainty_paper_coverage")
    res = claim.check(ev)
    assert (res.reproduced, res.evaluated) == (False, True)
    assert res.measured["coverage"] == rep["coverage"] and res.measured["predictor"] == "default.pt"


@pytest.mark.slow
def test_paper_m5_predictor_covers_m5s_own_steps() -> None:
    cfg = _cfg()
    pred = load_predictor(population_predictor_path("paper").parent / "paper-m5.pt", cfg.platoon)
    assert pred.provenance["controller"] == "m5"
    rep = deployed_coverage(cfg, make_controller(get_method("m5"), cfg), pred, envs=ENVS, steps=STEPS,
                            seed=SEED)
    m = len(cfg.platoon.cavs)
    assert rep["n"] == ENVS * STEPS * m
    eps = pred.eps
    tol = 3 * math.sqrt(eps * (1 - eps) * (1 / _rows(rep["n"], m) + 1 / _rows(pred.cal_scores.numel(), m)))
    assert tol < 0.01  # a test that can fail: default.pt's 0.006 is far outside
    assert rep["coverage"] >= 1 - eps - tol, (rep["coverage"], tol)
    assert rep["coverage"] <= 1 - eps + 1 / (pred.cal_scores.numel() + 1) + tol  # not trivially wide
