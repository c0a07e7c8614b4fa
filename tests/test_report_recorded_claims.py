"""The claims whose evidence is too slow to re-measure in a test (SUMO runs; 1000 stress episodes
per controller and driver population), evaluated on the full ``reproduce`` run's recorded
measurements (``tests/data/shipped``: ``sumo.json`` and the ``measured`` records of
``claims.json``), with the statistics recomputed independently: each claim's verdict must be the
full run's. What this checks is the claim logic on real numbers, not the numbers themselves
(``test_data_results`` and ``test_data_predictors`` re-measure the others). Also the coverage
claims of the four populations on their recorded coverage runs."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest

from safeplatoon.evaluation.case_studies import CaseMetrics
from safeplatoon.evaluation.claims import CLAIMS, SUMO_CLAIMS, DriverEvidence, Evidence
from safeplatoon.evaluation.statistics import wilson_interval
from safeplatoon.evaluation.uncertainty import ABLATION, cp_verdict

DATA = Path(__file__).parent / "data" / "shipped"
RECORDED = {c["id"]: c for c in json.loads((DATA / "claims_uncertainty_sumo.json").read_text())}
FIELDS = ("collision", "collision_any_vehicle", "first_collision_time", "min_spacing", "min_h",
          "h_nonnegative", "avg_time_headway", "aave", "episode_return", "focus_vehicle", "focus_min_h",
          "focus_min_spacing")


def _case(rec: dict[str, Any]) -> CaseMetrics:
    return CaseMetrics(**{k: rec[k] for k in FIELDS},
                       stats={k: float(v) for k, v in rec.items() if k not in FIELDS})


def _sumo_evidence() -> dict[str, DriverEvidence]:
    raw = json.loads((DATA / "sumo.json").read_text())
    return {s: DriverEvidence({m: _case(r) for m, r in d["case1"].items()},
                              {m: _case(r) for m, r in d["case2"].items()}, d["randomized"])
            for s, d in raw.items()}


def test_sumo_claims_on_the_recorded_sumo_runs() -> None:
    sumo = _sumo_evidence()
    for d in sumo.values():  # the rates are counts over the episodes, with their Wilson intervals
        for r in d.randomized.values():
            for key in ("collision", "violation"):
                assert r[f"{key}_rate"] == r[f"{key}s"] / r["episodes"]
                assert r[f"{key}_ci"] == pytest.approx(list(wilson_interval(r[f"{key}s"], r["episodes"])),
                                                       abs=1e-12)
    ev = Evidence({}, {}, {}, {}, None, sumo=sumo)
    got = {c.id: c.check(ev) for c in SUMO_CLAIMS if c.applies(ev)}
    want = {k: v for k, v in RECORDED.items() if k.startswith("sumo_")}
    assert sorted(got) == sorted(want) and len(got) == 12
    for cid, res in got.items():
        assert (res.reproduced, res.evaluated) == (want[cid]["reproduced"], True), cid
        assert json.loads(json.dumps(res.measured)) == want[cid]["measured"], cid


def _mcnemar(b: int, c: int) -> float:
    """Exact two-sided McNemar p-value: the binomial test of ``b`` successes in ``b + c`` at 1/2."""
    n, k = b + c, min(b, c)
    return 1.0 if n == 0 else min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2**n)


@pytest.mark.parametrize("pop", ["paper", "noisy", "heterogeneous", "holdout"])
def test_cp_claim_on_the_recorded_stress_runs(pop: str) -> None:
    """``cp_verdict`` on the recorded rates and discordant pairs gives the recorded verdict and the
    exact McNemar p-values recomputed here; the claim on that evidence its claims.json verdict."""
    m = RECORDED[f"uncertainty_{pop}_cp_improves_safety"]["measured"]
    n = m["episodes"]
    summ = {}
    for name in ("m5", ABLATION):
        summ[name] = {f"{k}_{x}": m[f"{name}_{k}_{x}"]
                      for k in ("violation", "collision") for x in ("rate", "ci")}
        summ[name] |= {"avg_time_headway": 0.0, "aave": 0.0}
        for k in ("violation", "collision"):
            count = round(m[f"{name}_{k}_rate"] * n)
            assert m[f"{name}_{k}_ci"] == pytest.approx(list(wilson_interval(count, n)), abs=1e-12)
    summ["m5"] |= {"avg_time_headway": m["headway_cost_s"], "aave": m["aave_cost"]}
    paired = m["discordant"]
    v = cp_verdict(summ["m5"], summ[ABLATION], paired)
    assert v["verdict"] == m["verdict"]
    for k in ("violation", "collision"):
        p = _mcnemar(paired[f"{k}_m5_only"], paired[f"{k}_{ABLATION}_only"])
        assert v["p_values"][k] == pytest.approx(p, rel=1e-12) == pytest.approx(m["p_values"][k], rel=1e-12)
    unc = {pop: {"episodes": n, "predictor": "x", "stress": summ, "paired": paired,
                 "verdict": {**v, "headway_cost_s": m["headway_cost_s"], "aave_cost": m["aave_cost"]},
                 "coverage": {}}}
    claim = next(c for c in CLAIMS if c.id == f"uncertainty_{pop}_cp_improves_safety")
    res = claim.check(Evidence({}, {}, {}, {}, None, uncertainty=unc))
    assert (res.reproduced, res.evaluated) == (RECORDED[claim.id]["reproduced"], True)


def test_recorded_verdicts_are_the_readme_ones() -> None:
    """README "Under uncertainty": with noisy drivers the margin lowers violations (0.322 vs
    0.341, p = 4e-6); no significant difference with heterogeneous and holdout drivers."""
    m = RECORDED["uncertainty_noisy_cp_improves_safety"]["measured"]
    assert (m["m5_violation_rate"], m["m5-no-econ_violation_rate"]) == (0.322, 0.341)
    assert m["p_values"]["violation"] == pytest.approx(4e-6, rel=0.1)
    assert [RECORDED[f"uncertainty_{p}_cp_improves_safety"]["reproduced"]
            for p in ("paper", "noisy", "heterogeneous", "holdout")] == [False, True, False, False]


@pytest.mark.parametrize("pop", ["paper", "noisy", "heterogeneous", "holdout"])
def test_coverage_claim_on_the_recorded_coverage_runs(pop: str) -> None:
    """The recorded tolerance is at least the step-level binomial one recomputed from the shipped
    predictor's calibration scores (equal to it for the paper drivers, where steps are the unit),
    and the claim's verdict is ``coverage >= 1 - eps - tolerance``, the full run's."""
    from safeplatoon.config import PlatoonConfig
    from safeplatoon.conformal import load_predictor
    from safeplatoon.presets import population_predictor_path

    rec = RECORDED[f"uncertainty_{pop}_coverage"]
    m = rec["measured"]
    pred = load_predictor(population_predictor_path("paper").parent / m["predictor"], PlatoonConfig())
    eps, cavs = m["eps"], 2
    step_tol = 3 * math.sqrt(eps * (1 - eps) * (cavs / m["n"] + cavs / pred.cal_scores.numel()))
    assert m["tolerance"] >= step_tol - 1e-12
    if pop == "paper":
        assert m["tolerance"] == pytest.approx(step_tol, rel=1e-12)
    assert m["threshold_C"] == pytest.approx(float(pred.threshold), abs=1e-12)
    within = m["coverage"] >= 1 - eps - m["tolerance"]
    assert within is rec["reproduced"]
    unc = {pop: {"coverage": {**m, "within_tolerance": within}, "predictor": m["predictor"]}}
    claim = next(c for c in CLAIMS if c.id == f"uncertainty_{pop}_coverage")
    res = claim.check(Evidence({}, {}, {}, {}, None, uncertainty=unc))
    assert (res.reproduced, res.evaluated) == (rec["reproduced"], True)
    for k in ("coverage", "n", "tolerance"):
        assert res.measured[k] == m[k], k
