"""Section "Under uncertainty": stress runs of M3, M4, M5 and the ``E_con`` ablation for each
driver population, the coverage of M5's bound and the verdict on "conformal prediction improves
safety" (:mod:`safeplatoon.evaluation.uncertainty`); ``uncertainty.json``."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from ...config import build_config
from ...evaluation.claims import UNCERTAINTY_CLAIMS, Evidence
from ...evaluation.uncertainty import ABLATION, CONTROLLERS, REPRODUCE_EPISODES, under_uncertainty
from ...plotting import draw_stress_summary
from .. import fmt
from ..files import JSON, JSONObject, value_ci, write_json
from ..plan import Plan
from ..runner import Job
from ..section import ClaimRecord, Context, Section, key
from .paper import PaperResult


def _f(d: Mapping[str, JSON], k: str) -> float:
    x = d[k]
    assert isinstance(x, int | float)
    return float(x)


def _ci(d: Mapping[str, JSON], k: str) -> tuple[float, float]:
    lo, hi = d[k]  # type: ignore[misc]
    return float(lo), float(hi)


@dataclass(frozen=True)
class StressRow:
    """One controller's stress summary: rates with 95 % Wilson intervals, means with bootstrap ones."""

    collision: tuple[float, tuple[float, float]]
    violation: tuple[float, tuple[float, float]]
    relaxed: tuple[float, tuple[float, float]]
    avg_time_headway: tuple[float, tuple[float, float]]
    aave: tuple[float, tuple[float, float]]
    coverage: float | None

    @classmethod
    def of(cls, s: Mapping[str, JSON]) -> StressRow:
        c = s.get("coverage")
        return cls(
            *(value_ci(s, f"{k}_rate", f"{k}_ci") for k in ("collision", "violation", "relaxed")),
            *(value_ci(s, k, f"{k}_ci") for k in ("avg_time_headway", "aave")),
            None if c is None else float(c),
        )  # type: ignore[arg-type]


@dataclass(frozen=True)
class Population:
    """One driver population of :func:`~safeplatoon.evaluation.uncertainty.under_uncertainty`,
    converted from its record (kept whole in ``record``: ``uncertainty.json`` and the claims)."""

    predictor: str
    episodes: int
    stress: Mapping[str, StressRow]
    threshold_C: float
    coverage: float | None
    coverage_n: int
    coverage_rollouts: int
    coverage_steps: int
    coverage_seed: int
    eps: float
    tolerance: float
    within_tolerance: bool
    aci_coverage: float | None
    aci_mean_bound: float | None
    verdict: str
    test: str
    p_violation: float | None
    p_collision: float | None
    violation_diff: float
    collision_diff: float
    discordant: Mapping[str, int]
    intervals_separated: bool
    headway_cost_s: float
    aave_cost: float
    record: JSONObject

    @classmethod
    def of(cls, u: Mapping[str, JSON]) -> Population:
        cov, v, st = u["coverage"], u["verdict"], u["stress"]
        assert isinstance(cov, Mapping) and isinstance(v, Mapping) and isinstance(st, Mapping)
        aci = u.get("coverage_aci")
        pv = v["p_values"]
        paired = u["paired"]
        sep = v["intervals_separated"]
        assert isinstance(pv, Mapping) and isinstance(paired, Mapping) and isinstance(sep, Mapping)
        return cls(
            str(u["predictor"]),
            int(u["episodes"]),  # type: ignore[arg-type]
            {n: StressRow.of(st[n]) for n in CONTROLLERS},  # type: ignore[arg-type]
            _f(cov, "threshold_C"),
            None if cov["coverage"] is None else _f(cov, "coverage"),
            int(cov["n"]),
            int(cov["rollouts"]),
            int(cov["steps"]),
            int(cov["seed"]),  # type: ignore[arg-type]
            _f(cov, "eps"),
            _f(cov, "tolerance"),
            bool(cov["within_tolerance"]),
            None if not isinstance(aci, Mapping) else _f(aci, "coverage"),
            None if not isinstance(aci, Mapping) else _f(aci, "mean_bound"),
            str(v["verdict"]),
            str(v["test"]),
            pv.get("violation"),
            pv.get("collision"),  # type: ignore[arg-type]
            _f(v, "violation_diff"),
            _f(v, "collision_diff"),
            {str(k): int(n) for k, n in paired.items()},  # type: ignore[call-overload]
            any(bool(x) for x in sep.values()),
            _f(v, "headway_cost_s"),
            _f(v, "aave_cost"),
            u,
        )


@dataclass(frozen=True)
class UncertaintyResult:
    populations: Mapping[str, Population]


def job_uncertainty(plan: Plan) -> UncertaintyResult:
    """ "Under uncertainty" (shipped policies and predictors) with its stress figures."""
    unc = under_uncertainty(build_config({}), quick=plan.quick)
    for pop, u in unc.items():
        draw_stress_summary(
            u["stress"], f"stress ({pop} drivers, N = {u['episodes']})", plan.fig_dir / f"stress_{pop}.png"
        )
    return UncertaintyResult({p: Population.of(u) for p, u in unc.items()})


class UncertaintySection(Section):
    title = "Under uncertainty: driver populations and the measured value of conformal prediction"

    def jobs(self) -> list[Job[Plan]]:
        return [Job("uncertainty", job_uncertainty)]

    def key_number(self, claim: ClaimRecord) -> str:
        if claim.id.endswith("_coverage"):
            return key("coverage", "coverage", nd=fmt.COVERAGE)(claim) + (
                f" (target {fmt.num(1 - float(claim.measured['eps']), 2)})"  # type: ignore[arg-type]
                if isinstance(claim.measured.get("eps"), float)
                else ""
            )
        return (
            key("violations M5", "m5_violation_rate", nd=fmt.RATE, ci="m5_violation_ci")(claim)
            + " vs "
            + key(f"{ABLATION}", f"{ABLATION}_violation_rate", nd=fmt.RATE, ci=f"{ABLATION}_violation_ci")(
                claim
            )
        )

    def finish(self, ctx: Context) -> list[str]:
        r = ctx.result("uncertainty", UncertaintyResult)
        records = {p: u.record for p, u in r.populations.items()}
        base = ctx.result("paper", PaperResult).evidence()
        ev = Evidence(base.case1, base.case2, base.areas, base.table, base.training, uncertainty=records)
        ctx.claims += [
            ClaimRecord.of(c.check(ev), "uncertainty") for c in UNCERTAINTY_CLAIMS if c.applies(ev)
        ]
        write_json(ctx.out_dir / "uncertainty.json", records)
        return self.render(ctx, r)

    def render(self, ctx: Context, r: UncertaintyResult) -> list[str]:
        first = next(iter(r.populations.values()))
        L = [
            fmt.heading(self.title),
            f"Stress episodes (`safeplatoon stress`, scenario `mixed`, {first.episodes} per controller and "
            f"population, the same episodes for every controller; {REPRODUCE_EPISODES} in a full run). "
            "Shipped policies, and for each population the predictor shipped for it. "
            f"`{ABLATION}` is M5's policy behind the cooperative layer without `E_con`: M5 against it "
            "isolates the margin. Rates are fractions of episodes with 95 % Wilson intervals; headway "
            "and AAVE are episode means (up to the collision in an episode that collided) with 95 % "
            "bootstrap intervals. A violation is `h < -1e-9 m` of a vehicle at or behind the first CAV "
            "at some step.\n",
        ]
        for pop, u in r.populations.items():
            rows = [
                [
                    n.upper(),
                    fmt.with_ci(s.collision),
                    fmt.with_ci(s.violation),
                    fmt.with_ci(s.relaxed),
                    fmt.with_ci(s.avg_time_headway, fmt.SECONDS),
                    fmt.with_ci(s.aave, fmt.SECONDS),
                    fmt.num(s.coverage, fmt.COVERAGE),
                ]
                for n, s in u.stress.items()
            ]
            L += [
                fmt.heading(
                    f"Drivers: {pop} (predictor `{u.predictor}`, C = {fmt.sig(u.threshold_C, 4)} m/s^2)", 3
                ),
                *fmt.table(
                    [
                        "controller",
                        "collisions",
                        "violations",
                        "relaxed",
                        "avg time headway (s)",
                        "AAVE (m/s)",
                        "coverage under stress",
                    ],
                    rows,
                ),
                "",
                "Coverage of C on fresh rollouts of M5 under the training disturbance "
                f"({u.coverage_rollouts} x "
                f"{u.coverage_steps} steps, seed {u.coverage_seed}): **{fmt.num(u.coverage, fmt.COVERAGE)}** "
                f"(N = {u.coverage_n}, target {fmt.num(1 - u.eps, 2)}, "
                f"tolerance {fmt.num(u.tolerance, fmt.COVERAGE)}: "
                f"{'within' if u.within_tolerance else 'short'}).",
            ]
            if u.aci_coverage is not None:
                L.append(
                    f"With online adaptive conformal inference (ACI) on the same rollouts: coverage "
                    f"**{fmt.num(u.aci_coverage, fmt.COVERAGE)}**, "
                    f"mean bound {fmt.num(u.aci_mean_bound, 3)} m/s^2."
                )
            d = u.discordant
            L += [
                "",
                f"Verdict, conformal prediction improves safety: **{u.verdict}** ({u.test}; violations M5 - "
                f"ablation {fmt.signed(u.violation_diff)}, violated only by M5 / only by the ablation "
                f"{d['violation_m5_only']} / {d[f'violation_{ABLATION}_only']}, "
                f"p = {fmt.sig(u.p_violation)}; "
                f"collisions {fmt.signed(u.collision_diff)}, {d['collision_m5_only']} / "
                f"{d[f'collision_{ABLATION}_only']}, p = {fmt.sig(u.p_collision)}; the 95 % intervals "
                f"{'are' if u.intervals_separated else 'are not'} separated). Cost of the margin (M5 - "
                f"ablation): headway {fmt.signed(u.headway_cost_s)} s, AAVE {fmt.signed(u.aave_cost)} m/s.\n",
                ctx.image(ctx.plan.fig_dir / f"stress_{pop}.png", f"stress rates, {pop}"),
            ]
        return L
