"""The calibration pipeline: recalibration of ``C`` alone (nets kept) on a changed behaviour; one
predictor fitted and calibrated across layouts."""

from __future__ import annotations

import statistics

import pytest
import torch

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


def test_pooled_coverage_is_the_count_weighted_mean_of_the_layouts() -> None:
    """Two layouts, 300 and 100 test scores covered at 0.99 and 0.97: (297 + 97) / 400."""
    from safeplatoon.conformal.calibrate import pooled_coverage

    reps = [{"eps": 0.01, "test": {"n": 300, "coverage": 0.99}},
            {"eps": 0.01, "test": {"n": 100, "coverage": 0.97}}]
    got = pooled_coverage(reps)
    assert got["n"] == 400 and got["coverage"] == pytest.approx(394 / 400, abs=1e-15)
    assert got["min_layout_coverage"] == 0.97
    assert got["binomial_std"] == pytest.approx((0.01 * 0.99 / 400) ** 0.5, abs=1e-15)


def test_one_predictor_fitted_and_calibrated_across_layouts_covers_each_by_brute_force() -> None:
    """fit_predictor_layouts on 5 vehicles with CAV 2 and 8 with CAVs 3, 6 (noisy HDVs): one HDV and
    one CAV net; C is the conformal threshold of the two layouts' calibration scores pooled; each
    layout's reported coverage equals a count, CAV by CAV and step by step in plain Python, of
    the rows whose largest neighbour error is within C."""
    from safeplatoon.conformal.calibrate import fit_predictor_layouts

    cfg = build_config({"platoon": {"hdv_noise_std": 0.05},
                        "conformal": {"share": "type", "envs": 10, "steps": 80, "hidden": [8],
                                      "max_epochs": 3, "patience": 2}})
    pcs = [cfg.platoon.model_copy(update={"n": 5, "cavs": [2]}),
           cfg.platoon.model_copy(update={"n": 8, "cavs": [3, 6]})]
    res = fit_predictor_layouts(cfg, [(pc, CarFollowingController(pc)) for pc in pcs])
    pred = res.predictor
    assert pred.share == "type" and pred.hdv_net.K == 1 and pred.cav_net.K == 1  # type: ignore[union-attr]
    pooled = torch.cat([calibration_scores(pred.for_layout(pc), d, sp["cal"])
                        for pc, d, sp in zip(pcs, res.data, res.splits, strict=True)])
    assert pred.threshold == min(conformal_threshold(pooled, 0.01), 10.0)
    assert [r["cavs"] for r in res.coverage["per_layout"]] == [[2], [3, 6]]
    C = pred.threshold
    total_n = total_k = 0
    for pc, d, sp, rep in zip(pcs, res.data, res.splits, res.coverage["per_layout"], strict=True):
        p = pred.for_layout(pc)
        lay = p.layout
        view = d.flat_view(lay, sp["test"])
        a_hat = p.predict_static(view).a_hat
        target = d.flat_target(sp["test"])
        valid = d.flat_valid(sp["test"])
        n = k = 0
        for row in range(a_hat.shape[0]):
            if not bool(valid[row]):
                continue
            for c in range(lay.m):
                errs = [abs(float(target[row, int(lay.idx[c, w])]) - float(a_hat[row, c, w]))
                        for w in range(lay.W) if bool(lay.mask[c, w]) and w != lay.ego_slot]
                n += 1
                k += (max(errs) if errs else 0.0) <= C
        assert rep["test"]["n"] == n and rep["test"]["coverage"] == pytest.approx(k / n, abs=1e-12)
        total_n, total_k = total_n + n, total_k + k
    assert res.coverage["test"]["n"] == total_n
    assert res.coverage["test"]["coverage"] == pytest.approx(total_k / total_n, abs=1e-12)
