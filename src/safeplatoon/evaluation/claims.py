"""Each claim of the paper's Section IV, checked against measured numbers.

A claim is *reproduced* when the stated test holds on our measurement. The tests check the
qualitative statement (who collides, who keeps ``h >= 0``, which region is larger, which
headway is lower); where the paper gives a number we print it beside ours and, for the
region ratios, require only the direction (the paper's absolute numbers depend on settings it
does not give; SPEC section 9). Nothing here is tuned to make a claim pass.

``h >= 0`` is checked up to :data:`H_TOL` (1e-9 m): a CBF constraint that holds with equality
leaves ``h`` at 0 up to floating-point rounding (measured: -2.7e-15 m).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from typing import Any, Generic, TypeVar

from ..methods import BENCHMARK
from .case_studies import CaseMetrics

H_TOL = 1e-9  # m, rounding tolerance of "h >= 0"

# Paper Table I (Sec. IV-C)
PAPER_TABLE: dict[str, dict[str, float]] = {
    "m1": {"avg_time_headway": 2.29, "aave": 3.36},
    "m2": {"avg_time_headway": 1.98, "aave": 3.17},
    "m3": {"avg_time_headway": 2.34, "aave": 3.48},
    "m4": {"avg_time_headway": 2.21, "aave": 3.69},
    "m5": {"avg_time_headway": 2.10, "aave": 3.83},
}
# Paper Sec. IV-B: region of M5 over M2, "nearly 100 %" (scenario 1) and "nearly 70 %" (scenario 2)
PAPER_REGION_RATIO = {"brake": 2.0, "hdv-accel": 1.7}


@dataclass(frozen=True)
class Evidence:
    """What the claims are checked on: metrics per controller of scenarios 1 and 2,
    ``areas[scenario][name]`` of the regions, ``table[name]`` of the sine scenario and
    ``training[name]`` summaries of the training logs (``None``: not evaluated) and
    ``uncertainty[population]`` the records of
    :func:`safeplatoon.evaluation.uncertainty.under_uncertainty` (``None``: not run)."""

    case1: Mapping[str, CaseMetrics]
    case2: Mapping[str, CaseMetrics]
    areas: Mapping[str, Mapping[str, float]]
    table: Mapping[str, Mapping[str, float]]
    training: Mapping[str, Mapping[str, Any]] | None = None
    # the optional sections by keyword only, so adding one never shifts another
    sumo: Mapping[str, DriverEvidence] | None = field(default=None, kw_only=True)  # evaluation.sumo_drivers
    uncertainty: Mapping[str, Mapping[str, Any]] | None = field(default=None, kw_only=True)


@dataclass(frozen=True)
class DriverEvidence:
    """One driver setting of the evaluation under SUMO drivers (:mod:`.sumo_drivers`): the case
    studies of scenarios 1 and 2 and the randomized rates per controller."""

    case1: Mapping[str, CaseMetrics]
    case2: Mapping[str, CaseMetrics]
    randomized: Mapping[str, Mapping[str, Any]]


E = TypeVar("E")
Expr = Callable[[Evidence], Any]


@dataclass(frozen=True)
class Claim(Generic[E]):
    """One row of :data:`CLAIMS` (or of a report section's claims over its own evidence ``E``):
    ``paper`` is the paper's value (or an expression of the evidence where it depends on which
    methods were measured); ``measured`` the numbers shown; ``holds`` the test (``None``: cannot
    be evaluated on this evidence); ``test`` its wording; ``applies``: whether the claim is listed
    at all."""

    id: str
    text: str
    paper: Any
    measured: Callable[[E], Any]
    holds: Callable[[E], Any]
    test: str
    applies: Callable[[E], Any] = lambda ev: True

    def check(self, ev: E) -> ClaimResult:
        ok = self.holds(ev)
        paper = self.paper(ev) if callable(self.paper) else self.paper
        return ClaimResult(self.id, self.text, paper, self.measured(ev), self.test,
                           bool(ok) if ok is not None else False, ok is not None)


@dataclass(frozen=True)
class ClaimResult:
    """A checked claim; :meth:`to_json` is its record in ``claims.json``."""

    id: str
    claim: str
    paper: Any
    measured: dict[str, Any]
    test: str
    reproduced: bool
    evaluated: bool

    def to_json(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def _safe(m: CaseMetrics) -> bool:
    return not m.collision


def _ratio(a: Mapping[str, float]) -> float | None:
    if "m2" not in a or "m5" not in a:
        return None
    return a["m5"] / a["m2"] if a["m2"] > 0 else float("inf")


def _region_claim(scen: str, label: str) -> Claim[Evidence]:
    def area(ev: Evidence) -> Mapping[str, float]:
        return ev.areas.get(scen, {})

    return Claim(
        f"region_sc{label}_m5_over_m2",
        f"Scenario {label}: the safety layer enlarges the safety-guaranteed region (M5 over M2).",
        f"ratio about {PAPER_REGION_RATIO[scen]:.1f}",
        lambda ev: {"m5_area": area(ev).get("m5"), "m2_area": area(ev).get("m2"), "ratio": _ratio(area(ev))},
        lambda ev: area(ev)["m5"] > area(ev)["m2"] if _ratio(area(ev)) is not None else None,
        "area(M5) > area(M2); the ratio is reported beside the paper's",
    )


def _others(ev: Evidence) -> list[str]:
    return [k for k in ("m1", "m3", "m4") if k in ev.table]


def _th(ev: Evidence, k: str) -> float:
    return ev.table[k]["avg_time_headway"]


ALL = BENCHMARK  # M1-M5 (the registry), the rows of Table I


def _unc(ev: Evidence, pop: str) -> Mapping[str, Any]:
    assert ev.uncertainty is not None
    return ev.uncertainty[pop]


def _has(pop: str) -> Expr:
    return lambda ev: ev.uncertainty is not None and pop in ev.uncertainty


def _rates(ev: Evidence, pop: str) -> dict[str, Any]:
    u = _unc(ev, pop)
    st = u["stress"]
    out: dict[str, Any] = {"episodes": u["episodes"]}
    for name in ("m5", "m5-no-econ"):
        for key in ("violation", "collision"):
            out[f"{name}_{key}_rate"] = st[name][f"{key}_rate"]
            out[f"{name}_{key}_ci"] = st[name][f"{key}_ci"]
    out["verdict"] = u["verdict"]["verdict"]
    out["p_values"] = u["verdict"].get("p_values")
    out["discordant"] = u.get("paired")
    out["headway_cost_s"] = u["verdict"]["headway_cost_s"]
    out["aave_cost"] = u["verdict"]["aave_cost"]
    return out


def _cp_claim(pop: str) -> Claim[Evidence]:
    return Claim(
        f"uncertainty_{pop}_cp_improves_safety",
        f"Drivers {pop}: conformal prediction improves safety (M5 against its own policy without "
        "E_con, same stress episodes).",
        "safety is improved by CP (Sec. IV-B)",
        lambda ev: _rates(ev, pop),
        lambda ev: _unc(ev, pop)["verdict"]["verdict"] == "improves",
        "paired exact McNemar test (same episodes) at p < 0.05: M5's violation or collision rate "
        "is significantly lower than the ablation's and neither is significantly higher",
        applies=_has(pop),
    )


def _coverage_claim(pop: str) -> Claim[Evidence]:
    def measured(ev: Evidence) -> dict[str, Any]:
        c = _unc(ev, pop)["coverage"]
        out = {k: c[k] for k in ("coverage", "n", "threshold_C", "eps", "tolerance")}
        out["predictor"] = _unc(ev, pop)["predictor"]
        aci = _unc(ev, pop).get("coverage_aci")
        if aci is not None:
            out["aci_coverage"] = aci["coverage"]
            out["aci_mean_bound"] = aci["mean_bound"]
        return out

    return Claim(
        f"uncertainty_{pop}_coverage",
        f"Drivers {pop}: the bound M5 applies covers 1 - eps of its own steps (fresh rollouts of M5 "
        "under the training disturbance).",
        "P(R <= C) >= 1 - eps (Sec. III-C)",
        measured,
        lambda ev: bool(_unc(ev, pop)["coverage"]["within_tolerance"]),
        "coverage >= 1 - eps - 3 binomial std (test and calibration rows)",
        applies=_has(pop),
    )

# The claims of Sec. IV in the order of claims.json: (id, text, paper value, measured expression,
# test, the test's wording).
PAPER_CLAIMS: tuple[Claim[Evidence], ...] = (
    Claim(
        "sc1_m2_collides",
        "Scenario 1: MARL without a safety layer (M2) fails to prevent collisions.",
        "M2 collides",
        lambda ev: {"m2_collision": ev.case1["m2"].collision, "m2_min_spacing": ev.case1["m2"].min_spacing},
        lambda ev: ev.case1["m2"].collision,
        "M2 collision == true",
    ),
    Claim(
        "sc1_m1_safe",
        "Scenario 1: the pure car-following platoon (M1) maintains safety.",
        "M1 safe",
        lambda ev: {"m1_collision": ev.case1["m1"].collision, "m1_min_spacing": ev.case1["m1"].min_spacing},
        lambda ev: _safe(ev.case1["m1"]),
        "M1 collision == false",
    ),
    Claim(
        "sc1_m5_safe",
        "Scenario 1: with the proposed method (M5) the CBF values and spacing stay positive.",
        "M5 h > 0 and s > 0",
        lambda ev: {
            "m5_min_h": ev.case1["m5"].min_h,
            "m5_min_spacing": ev.case1["m5"].min_spacing,
            "m5_relaxed_steps": ev.case1["m5"].stats.get("relaxed_steps", 0),
        },
        lambda ev: ev.case1["m5"].min_h >= -H_TOL and ev.case1["m5"].min_spacing > 0,
        "min h >= -1e-9 m (rounding) and min spacing > 0, vehicles at or behind the first CAV",
    ),
    Claim(
        "sc1_m5_headway_below_m1",
        "Scenario 1: M5 also reduces the headway (compared with M1).",
        "TH(M5) < TH(M1)",
        lambda ev: {
            "m5_avg_time_headway": ev.case1["m5"].avg_time_headway,
            "m1_avg_time_headway": ev.case1["m1"].avg_time_headway,
        },
        lambda ev: ev.case1["m5"].avg_time_headway < ev.case1["m1"].avg_time_headway,
        "avg time headway M5 < M1",
    ),
    Claim(
        "sc2_m1_m2_collide",
        "Scenario 2: M1 and M2 fail to prevent collisions.",
        "M1 and M2 collide",
        lambda ev: {"m1_collision": ev.case2["m1"].collision, "m2_collision": ev.case2["m2"].collision},
        lambda ev: ev.case2["m1"].collision and ev.case2["m2"].collision,
        "both collide",
    ),
    Claim(
        "sc2_m3_h_negative",
        "Scenario 2: the non-cooperative layer (M3) renders the CBF candidate negative.",
        "min h < 0 (text: no collision; its Fig. 6b shows one)",
        lambda ev: {
            "m3_min_h": ev.case2["m3"].min_h,
            "m3_collision": ev.case2["m3"].collision,
            "m3_focus_min_h": ev.case2["m3"].focus_min_h,
        },
        lambda ev: ev.case2["m3"].min_h < 0,
        "M3 min h < 0",
    ),
    Claim(
        "sc2_m4_m5_h_nonnegative",
        "Scenario 2: M4 and M5 ensure positive spacing and CBF values.",
        "h >= 0 for M4 and M5",
        lambda ev: {
            "m4_min_h": ev.case2["m4"].min_h,
            "m5_min_h": ev.case2["m5"].min_h,
            "m4_collision": ev.case2["m4"].collision,
            "m5_collision": ev.case2["m5"].collision,
        },
        lambda ev: ev.case2["m4"].min_h >= -H_TOL and ev.case2["m5"].min_h >= -H_TOL,
        "min h >= -1e-9 m (rounding) for both",
    ),
    Claim(
        "sc2_cp_improves",
        "Scenario 2: safety is slightly improved by conformal prediction (M5 vs M4).",
        "min h(M5) >= min h(M4)",
        lambda ev: {
            "m5_focus_min_h": ev.case2["m5"].focus_min_h,
            "m4_focus_min_h": ev.case2["m4"].focus_min_h,
        },
        lambda ev: ev.case2["m5"].focus_min_h >= ev.case2["m4"].focus_min_h,
        "irrational HDV's min h, M5 >= M4",
    ),
    _region_claim("brake", "1"),
    _region_claim("hdv-accel", "2"),
    Claim(
        "table_th_m5_near_m2",
        "Sine: M5's average time headway is within 0.12 s of M2's.",
        {"m5": PAPER_TABLE["m5"]["avg_time_headway"], "m2": PAPER_TABLE["m2"]["avg_time_headway"]},
        lambda ev: {"m5": _th(ev, "m5"), "m2": _th(ev, "m2")},
        lambda ev: abs(_th(ev, "m5") - _th(ev, "m2")) <= 0.12,
        "|TH(M5) - TH(M2)| <= 0.12 s",
    ),
    Claim(
        "table_th_m5_lowest_of_safe",
        "Sine: M5's average time headway is lower than M1's, M3's and M4's.",
        lambda ev: {k: PAPER_TABLE[k]["avg_time_headway"] for k in ["m5", *_others(ev)]},
        lambda ev: {k: _th(ev, k) for k in ["m5", *_others(ev)]},
        lambda ev: all(_th(ev, "m5") < _th(ev, k) for k in _others(ev)),
        "TH(M5) < TH(k) for k in M1, M3, M4",
    ),
    Claim(
        "table_aave_m5_small_cost",
        "Sine: M5's AAVE is slightly worse than M1-M4's, within 0.7 m/s.",
        {k: PAPER_TABLE[k]["aave"] for k in ALL},
        lambda ev: {k: ev.table[k]["aave"] for k in ALL if k in ev.table},
        lambda ev: all(
            0 <= ev.table["m5"]["aave"] - ev.table[k]["aave"] <= 0.7 for k in ALL[:4] if k in ev.table
        ),
        "0 <= AAVE(M5) - AAVE(k) <= 0.7 for k in M1..M4",
    ),
    Claim(
        "training_converges",
        "MARL with and without safety layers converges within 450 episodes (Fig. 7).",
        "converged",
        lambda ev: ev.training,
        lambda ev: all(bool(v.get("converged")) for v in ev.training.values()) if ev.training else None,
        "last 10% of updates: mean return within 5% of the total gain of the preceding 10%",
        applies=lambda ev: ev.training is not None,
    ),
)
# "Under uncertainty": after the paper's claims, so those keep their order
UNCERTAINTY_CLAIMS: tuple[Claim[Evidence], ...] = tuple(
    c
    for pop in ("paper", "noisy", "heterogeneous", "holdout")
    for c in (_coverage_claim(pop), _cp_claim(pop))
)
CLAIMS: tuple[Claim[Evidence], ...] = PAPER_CLAIMS + UNCERTAINTY_CLAIMS


# ---- claims re-checked under SUMO drivers: the case-study claims above, evaluated on the
# SUMO case studies of each driver setting, and the safety layer's effect on the randomized episodes.
SUMO_RECHECKED = ("sc1_m2_collides", "sc1_m5_safe", "sc2_m1_m2_collide", "sc2_m3_h_negative",
                  "sc2_m4_m5_h_nonnegative")
SUMO_SETTINGS = {"sumo-idm": "SUMO IDM drivers", "sumo-krauss": "SUMO Krauss drivers (sigma 0.5)"}


def _driver(ev: Evidence, setting: str) -> Evidence:
    d = ev.sumo[setting]  # type: ignore[index]
    return Evidence(d.case1, d.case2, {}, {})


def _sumo_case_claim(base: Claim[Evidence], setting: str, label: str) -> Claim[Evidence]:
    return Claim(
        f"sumo_{setting.removeprefix('sumo-')}_{base.id}", f"Under {label}: {base.text}", base.paper,
        lambda ev: base.measured(_driver(ev, setting)), lambda ev: base.holds(_driver(ev, setting)),
        base.test, applies=lambda ev: ev.sumo is not None and setting in ev.sumo,
    )


def _rate(ev: Evidence, setting: str, m: str) -> float:
    return ev.sumo[setting].randomized[m]["collision_rate"]  # type: ignore[index]


def _sumo_layer_claim(setting: str, label: str) -> Claim[Evidence]:
    return Claim(
        f"sumo_{setting.removeprefix('sumo-')}_randomized_m5_fewer_collisions",
        f"Under {label}, randomized scenario 1/2 episodes: the cooperative safety layer (M5) collides "
        "less often than MARL without it (M2).",
        "M5 safer than M2 (Sec. IV-B regions)",
        lambda ev: {m: {k: ev.sumo[setting].randomized[m][k]  # type: ignore[index]
                        for k in ("collision_rate", "collision_ci", "episodes")} for m in ("m2", "m5")},
        lambda ev: _rate(ev, setting, "m5") < _rate(ev, setting, "m2"),
        "collision rate M5 < M2 (Wilson 95 % intervals reported)",
        applies=lambda ev: ev.sumo is not None and setting in ev.sumo,
    )


_BY_ID = {c.id: c for c in CLAIMS}
SUMO_CLAIMS: tuple[Claim[Evidence], ...] = tuple(
    claim
    for setting, label in SUMO_SETTINGS.items()
    for claim in (*(_sumo_case_claim(_BY_ID[i], setting, label) for i in SUMO_RECHECKED),
                  _sumo_layer_claim(setting, label))
)


def evaluate_claims(ev: Evidence) -> list[ClaimResult]:
    """Every claim of :data:`CLAIMS` and :data:`SUMO_CLAIMS` that applies to ``ev``, checked, in
    table order."""
    return [c.check(ev) for c in (*CLAIMS, *SUMO_CLAIMS) if c.applies(ev)]


def check_claims(
    case1: Mapping[str, CaseMetrics],
    case2: Mapping[str, CaseMetrics],
    areas: Mapping[str, Mapping[str, float]],
    table: Mapping[str, Mapping[str, float]],
    training: Mapping[str, Mapping[str, Any]] | None = None,
    sumo: Mapping[str, DriverEvidence] | None = None,
    uncertainty: Mapping[str, Mapping[str, Any]] | None = None,
) -> list[dict[str, Any]]:
    """The ``claims.json`` records of :func:`evaluate_claims` on this evidence."""
    ev = Evidence(case1, case2, areas, table, training, sumo=sumo, uncertainty=uncertainty)
    return [r.to_json() for r in evaluate_claims(ev)]
