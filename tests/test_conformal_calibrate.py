"""The calibration pipeline's recalibration of ``C`` alone (nets kept) on a changed behaviour."""

from __future__ import annotations

import statistics

import pytest

from safeplatoon.config import build_config
from safeplatoon.conformal import load_default_predictor, recalibrate_threshold
from safeplatoon.conformal.calibrate import calibration_scores
from safeplatoon.conformal.threshold import conformal_threshold
from safeplatoon.loop.controllers import CarFollowingController

SIGMA = 0.3  # m/s^2, Gaussian acceleration noise of every HDV


def test_recalibrating_C_keeps_the_nets_and_finds_the_noise_quantile() -> None:
    """default.pt (C = 0.0015, fitted without noise) recalibrated on HDVs with N(0, sigma^2) noise:
    its nets still predict the FVD part, so C becomes the 0.99 quantile of the largest |noise| of
    a CAV's 5 HDV neighbours, sigma * Phi^-1((1 + 0.99^(1/5)) / 2) = 0.927 m/s^2."""
    cfg = build_config({"platoon": {"hdv_noise_std": SIGMA},
                        "conformal": {"envs": 10, "steps": 150}})
    prev = load_default_predictor(cfg.platoon)
    res = recalibrate_threshold(cfg, CarFollowingController(cfg.platoon), prev)
    pred = res.predictor
    assert pred.hdv_net is prev.hdv_net and pred.cav_net is prev.cav_net
    cal, test = res.splits["cal"], res.splits["test"]
    assert cal.numel() == 9 and test.numel() == 1 and set(cal.tolist()).isdisjoint(test.tolist())
    scores = calibration_scores(prev, res.data, cal)
    assert scores.numel() == 9 * 150 * 2 == pred.cal_scores.numel()
    assert pred.threshold == conformal_threshold(scores, 0.01)
    closed = SIGMA * statistics.NormalDist().inv_cdf((1 + 0.99 ** (1 / 5)) / 2)
    assert closed == pytest.approx(0.927, abs=1e-3)
    assert pred.threshold == pytest.approx(closed, abs=0.12) and prev.threshold < 0.002
    assert res.coverage["test"]["coverage"] >= 0.95 and res.coverage["n_cal"] == 2700
    assert pred.provenance["recalibrated"] is True and pred.provenance["rollouts"] == {"cal": 9, "test": 1}
