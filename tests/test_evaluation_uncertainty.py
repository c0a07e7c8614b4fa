"""The verdicts of the section "Under uncertainty" (:mod:`safeplatoon.evaluation.uncertainty`): the
conformal margin's effect read from the Wilson intervals of M5 and its ablation, the paired
(McNemar) verdict on the discordant episodes, and the section's claims."""

from __future__ import annotations

import pytest

from safeplatoon.evaluation.statistics import wilson_interval


# --------------------------------------------------------------------------- verdict and claims
def _summary(viol: int, coll: int, n: int = 1000) -> dict:
    return {"violation_rate": viol / n, "violation_ci": list(wilson_interval(viol, n)),
            "collision_rate": coll / n, "collision_ci": list(wilson_interval(coll, n)),
            "avg_time_headway": 1.0, "aave": 1.0}


@pytest.mark.parametrize(
    ("m5", "abl", "verdict"),
    [((100, 50), (200, 60), "improves"), ((200, 60), (100, 50), "worsens"),
     ((100, 50), (110, 55), "no difference"), ((100, 90), (200, 40), "mixed")],
)
def test_cp_verdict_follows_the_interval_test(m5: tuple, abl: tuple, verdict: str) -> None:
    from safeplatoon.evaluation.uncertainty import cp_verdict

    v = cp_verdict(_summary(*m5), _summary(*abl))
    assert v["verdict"] == verdict
    assert v["violation_diff"] == pytest.approx((m5[0] - abl[0]) / 1000)


def test_uncertainty_claims_are_appended_and_computed() -> None:
    from safeplatoon.evaluation.claims import CLAIMS, Evidence
    from safeplatoon.evaluation.uncertainty import cp_verdict

    ids = [c.id for c in CLAIMS]
    assert ids[-8:] == [f"uncertainty_{p}_{k}" for p in ("paper", "noisy", "heterogeneous", "holdout")
                        for k in ("coverage", "cp_improves_safety")]
    m5, abl = _summary(100, 50), _summary(200, 60)
    rec = {"episodes": 1000, "predictor": "noisy.pt", "stress": {"m5": m5, "m5-no-econ": abl},
           "verdict": cp_verdict(m5, abl),
           "coverage": {"coverage": 0.95, "n": 1000, "threshold_C": 1.0, "eps": 0.01, "tolerance": 0.01,
                        "within_tolerance": False}}
    ev = Evidence({}, {}, {}, {}, None, uncertainty={"noisy": rec})
    results = [c.check(ev) for c in CLAIMS if c.id.startswith("uncertainty_") and c.applies(ev)]
    assert [r.id for r in results] == ["uncertainty_noisy_coverage", "uncertainty_noisy_cp_improves_safety"]
    assert [r.reproduced for r in results] == [False, True]  # coverage short, verdict "improves"
    assert results[1].measured["m5_violation_ci"] == m5["violation_ci"]


def test_paired_verdict_uses_the_discordant_episodes() -> None:
    from safeplatoon.evaluation.uncertainty import cp_verdict

    m5, abl = _summary(322, 249), _summary(341, 252)  # overlapping intervals
    assert cp_verdict(m5, abl)["verdict"] == "no difference"
    paired = {"violation_m5_only": 0, "violation_m5-no-econ_only": 19,
              "collision_m5_only": 1, "collision_m5-no-econ_only": 4}
    v = cp_verdict(m5, abl, paired)
    assert v["verdict"] == "improves" and v["lower_for_m5"] == ["violation"]
    assert v["p_values"]["violation"] < 1e-5 and v["p_values"]["collision"] > 0.05
    worse = {**paired, "collision_m5_only": 30, "collision_m5-no-econ_only": 2}
    assert cp_verdict(m5, abl, worse)["verdict"] == "mixed"
