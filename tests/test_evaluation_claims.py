"""The declarative claims table on hand-made evidence: each verdict follows its stated test."""

from __future__ import annotations

from dataclasses import replace

from safeplatoon.evaluation.case_studies import CaseMetrics
from safeplatoon.evaluation.claims import CLAIMS, H_TOL, Evidence, check_claims, evaluate_claims

M = ("m1", "m2", "m3", "m4", "m5")


def _m(collision: bool = False, min_h: float = 1.0, th: float = 1.0, focus_min_h: float = 1.0) -> CaseMetrics:
    return CaseMetrics(
        collision=collision, collision_any_vehicle=collision, first_collision_time=5.0 if collision else None,
        min_spacing=-1.0 if collision else 2.0, min_h=min_h, h_nonnegative=min_h >= 0, avg_time_headway=th,
        aave=0.3, episode_return=-1.0, focus_vehicle=5, focus_min_h=focus_min_h, focus_min_spacing=2.0,
        stats={"interventions": 3.0, "relaxed_steps": 0.0},
    )


def _evidence() -> Evidence:
    c1 = {"m1": _m(th=1.4), "m2": _m(collision=True, min_h=-3.0), "m5": _m(th=0.6)}
    c2 = {"m1": _m(collision=True), "m2": _m(collision=True), "m3": _m(min_h=-0.5),
          "m4": _m(min_h=0.0, focus_min_h=0.1), "m5": _m(min_h=0.0, focus_min_h=0.2)}
    areas = {"brake": {"m2": 10.0, "m5": 20.0}, "hdv-accel": {"m2": 10.0, "m5": 15.0}}
    table = {k: {"avg_time_headway": th, "aave": aave}
             for k, th, aave in zip(M, (2.3, 2.0, 2.3, 2.2, 2.05), (3.3, 3.2, 3.4, 3.6, 3.8), strict=True)}
    training = {"m2": {"converged": True}, "m5": {"converged": True}}
    rate = {"violation_rate": 0.1, "violation_ci": [0.08, 0.12],
            "collision_rate": 0.1, "collision_ci": [0.08, 0.12]}
    unc = {p: {"episodes": 100, "predictor": "x.pt", "stress": {"m5": rate, "m5-no-econ": rate},
               "verdict": {"verdict": "improves", "headway_cost_s": 0.0, "aave_cost": 0.0},
               "coverage": {"coverage": 0.99, "n": 10, "threshold_C": 1.0, "eps": 0.01, "tolerance": 0.01,
                            "within_tolerance": True}}
           for p in ("paper", "noisy", "heterogeneous", "holdout")}
    return Evidence(c1, c2, areas, table, training, uncertainty=unc)


def _verdicts(ev: Evidence) -> dict[str, tuple[bool, bool]]:
    return {r.id: (r.reproduced, r.evaluated) for r in evaluate_claims(ev)}


def test_every_claim_holds_on_evidence_that_satisfies_it() -> None:
    v = _verdicts(_evidence())
    assert list(v) == [c.id for c in CLAIMS]
    assert all(r == (True, True) for r in v.values()), v


def test_verdicts_follow_the_tests() -> None:
    ev = _evidence()
    c1 = dict(ev.case1, m2=_m())  # M2 no longer collides in scenario 1
    assert _verdicts(replace(ev, case1=c1))["sc1_m2_collides"] == (False, True)
    c2 = dict(ev.case2, m5=_m(min_h=-2 * H_TOL, focus_min_h=0.2))  # below the rounding tolerance
    assert _verdicts(replace(ev, case2=c2))["sc2_m4_m5_h_nonnegative"] == (False, True)
    c2 = dict(ev.case2, m5=_m(min_h=-0.5 * H_TOL, focus_min_h=0.2))  # within it
    assert _verdicts(replace(ev, case2=c2))["sc2_m4_m5_h_nonnegative"] == (True, True)
    table = dict(ev.table, m5={"avg_time_headway": 2.25, "aave": 3.8})  # above M4's 2.2
    v = _verdicts(replace(ev, table=table))
    assert v["table_th_m5_lowest_of_safe"] == (False, True) and v["table_th_m5_near_m2"] == (False, True)


def test_missing_evidence_is_not_evaluated_or_not_listed() -> None:
    ev = replace(_evidence(), areas={"brake": {"m2": 0.0, "m5": 3.0}})
    res = {r.id: r for r in evaluate_claims(ev)}
    assert (res["region_sc2_m5_over_m2"].reproduced, res["region_sc2_m5_over_m2"].evaluated) == (False, False)
    assert res["region_sc2_m5_over_m2"].measured == {"m5_area": None, "m2_area": None, "ratio": None}
    assert res["region_sc1_m5_over_m2"].measured["ratio"] == float("inf")
    assert "training_converges" not in _verdicts(replace(ev, training=None))
    ev = replace(ev, training={"m2": {"converged": True}, "m4": {"converged": False}})
    assert _verdicts(ev)["training_converges"] == (False, True)


def test_json_records_keep_the_field_order() -> None:
    ev = _evidence()
    rec = check_claims(ev.case1, ev.case2, ev.areas, ev.table, ev.training)[2]
    assert list(rec) == ["id", "claim", "paper", "measured", "test", "reproduced", "evaluated"]
    assert rec["measured"] == {"m5_min_h": 1.0, "m5_min_spacing": 2.0, "m5_relaxed_steps": 0.0}
    assert list(_m().to_json())[-3:] == ["focus_min_spacing", "interventions", "relaxed_steps"]
