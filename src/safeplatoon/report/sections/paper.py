"""Section "Paper": the case studies of both scenarios (Figs. 4-6, animations), the
safety-guaranteed regions (Fig. 3), the sine table (Table I) and Figs. 2 and 7; the claims of
the paper's Section IV (:data:`~safeplatoon.evaluation.claims.PAPER_CLAIMS`); ``table.csv`` and
its parts of ``regions.json`` and ``cases.json``."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from ...evaluation.case_studies import (
    CaseMetrics,
    animate_case,
    plot_case,
    plot_positions,
    run_case,
    sine_table,
)
from ...evaluation.claims import PAPER_CLAIMS, PAPER_REGION_RATIO, PAPER_TABLE, Evidence
from ...evaluation.figures import conformal_figure, training_figure, training_summary
from ...evaluation.regions import Region, plot_regions, safety_regions
from ...methods import REGISTRY
from ...runtime.progress import Laps
from .. import fmt
from ..files import JSON, write_csv
from ..plan import METHODS, Plan
from ..runner import Job
from ..section import ClaimRecord, Context, Section, converged_key, key

SineRow = Mapping[str, float]  # avg_time_headway (s), aave (m/s), collision, min_h (m)


@dataclass(frozen=True)
class Fig2Coverage:
    """The empirical coverage of the conformal bound on Fig. 2's fresh rollouts."""

    predictor: str
    eps: float
    threshold_C: float
    coverage: float | None
    n_scores: int
    target: float
    binomial_std: float

    @classmethod
    def of(cls, d: Mapping[str, object]) -> Fig2Coverage:
        """From :func:`~safeplatoon.evaluation.figures.conformal_figure`'s summary dict."""
        return cls(
            str(d["predictor"]),
            float(d["eps"]),
            float(d["threshold_C"]),  # type: ignore[arg-type]
            None if d["coverage"] is None else float(d["coverage"]),  # type: ignore[arg-type]
            int(d["n_scores"]),
            float(d["target"]),
            float(d["binomial_std"]),
        )  # type: ignore[arg-type]


@dataclass(frozen=True)
class PaperResult:
    """The paper job's results: case metrics of scenarios 1 (M1, M2, M5) and 2 (M1-M5), the regions
    of both scenarios, Table I, Figs. 2 and 7 with Fig. 2's coverage, the training summaries and the
    seconds of each part."""

    case1: Mapping[str, CaseMetrics]
    case2: Mapping[str, CaseMetrics]
    regions: Mapping[str, Mapping[str, Region]]
    table: Mapping[str, SineRow]
    fig2: Path | None
    fig7: Path | None
    coverage: Fig2Coverage | None
    training: Mapping[str, Mapping[str, JSON]]
    times: Mapping[str, float]

    @property
    def areas(self) -> dict[str, dict[str, float]]:
        return {s: {m: r.area for m, r in regs.items()} for s, regs in self.regions.items()}

    def evidence(self) -> Evidence:
        return Evidence(self.case1, self.case2, self.areas, self.table, self.training)


def job_paper(plan: Plan) -> PaperResult:
    """Figs. 4-6 and the animations, the regions of M1-M5 (Fig. 3), Table I, Figs. 2 and 7."""
    cfg, fig_dir = plan.config(), plan.fig_dir
    ctrls = plan.benchmark_rows(cfg)
    lap = Laps()

    first, sc2 = plan.focus(cfg)
    case1 = run_case(cfg, "brake", {m: ctrls[m] for m in ("m1", "m2", "m5")}, focus=first)
    case2 = run_case(cfg, "hdv-accel", dict(ctrls), focus=sc2)
    plot_case(case1, cfg, fig_dir, "fig4a5a_scenario1")
    plot_case(case2, cfg, fig_dir, "fig4b5b_scenario2")
    plot_positions(case2, cfg, ["m5", "m3"], fig_dir / "fig6_positions.png")
    for k, case in ((1, case1), (2, case2)):  # one animated GIF per case study (quick: fewer frames)
        animate_case(case, cfg, fig_dir / f"anim_scenario{k}.gif", stride=10 if plan.quick else None)
    c1 = {m: case1.metrics(m) for m in case1.names}
    c2 = {m: case2.metrics(m) for m in case2.names}
    lap("case_studies")
    regions: dict[str, dict[str, Region]] = {}
    for scen, (mags, durs) in plan.grids().items():
        regs = safety_regions(cfg, dict(ctrls), scen, mags, durs)
        regions[scen] = regs
        plot_regions({m: regs[m] for m in ("m2", "m5")}, scen, fig_dir / f"fig3_regions_{scen}.png")
        plot_regions(regs, scen, fig_dir / f"regions_all_{scen}.png")
    lap("regions")
    table = sine_table(cfg, dict(ctrls))
    lap("sine_table")
    fig2, coverage = conformal_figure(
        cfg, fig_dir / "fig2_conformal.png", plan.predictor_file, quick=plan.quick
    )
    logs = plan.training_logs()
    fig7 = training_figure(logs, fig_dir / "fig7_training.png")
    training = training_summary(logs)
    lap("figures_2_7")
    return PaperResult(
        c1, c2, regions, table, fig2, fig7, Fig2Coverage.of(coverage) if coverage else None, training,
        lap.times,
    )


# the summary's key number of each claim (its measured values: evaluation.claims)
KEYS = {
    "sc1_m2_collides": key("M2 collides:", "m2_collision"),
    "sc1_m1_safe": key("M1 min spacing", "m1_min_spacing", unit="m"),
    "sc1_m5_safe": key("M5 min h", "m5_min_h", unit="m"),
    "sc1_m5_headway_below_m1": key("TH M5 vs M1", "m5_avg_time_headway", "m1_avg_time_headway", unit="s"),
    "sc2_m1_m2_collide": key("M1 / M2 collide:", "m1_collision", "m2_collision", sep=" / "),
    "sc2_m3_h_negative": key("M3 min h", "m3_min_h", unit="m"),
    "sc2_m4_m5_h_nonnegative": key("min h M4 / M5", "m4_min_h", "m5_min_h", unit="m", sep=" / "),
    "sc2_cp_improves": key("HDV min h M5 vs M4", "m5_focus_min_h", "m4_focus_min_h", nd=3, unit="m"),
    "region_sc1_m5_over_m2": key("area ratio M5/M2", "ratio", nd=fmt.RATIO),
    "region_sc2_m5_over_m2": key("area ratio M5/M2", "ratio", nd=fmt.RATIO),
    "table_th_m5_near_m2": key("TH M5 vs M2", "m5", "m2", unit="s"),
    "table_th_m5_lowest_of_safe": key("TH M5 vs M1 / M3 / M4", "m5", "m1", "m3", "m4", unit="s"),
    "table_aave_m5_small_cost": key("AAVE M5 vs M1 / M2 / M3 / M4", "m5", "m1", "m2", "m3", "m4", unit="m/s"),
}


def paper_key(claim: ClaimRecord, paper_id: str) -> str:
    """The key number of ``claim``, checked as the paper's claim ``paper_id`` (also under SUMO)."""
    if paper_id == "training_converges":
        return converged_key(claim)
    k = KEYS.get(paper_id)
    return k(claim) if k is not None else ""


class PaperSection(Section):
    title = "The paper's experiments (Section IV)"

    def jobs(self) -> list[Job[Plan]]:
        return [Job("paper", job_paper)]

    def key_number(self, claim: ClaimRecord) -> str:
        return paper_key(claim, claim.id)

    def finish(self, ctx: Context) -> list[str]:
        r = ctx.result("paper", PaperResult)
        ev = r.evidence()
        ctx.claims += [ClaimRecord.of(c.check(ev), "paper") for c in PAPER_CLAIMS if c.applies(ev)]
        for scen, regs in r.regions.items():
            ctx.regions.setdefault(scen, {}).update({m: g.to_json() for m, g in regs.items()})
        for k, c in ((1, r.case1), (2, r.case2)):
            ctx.cases[f"scenario{k}"] = {m: v.to_json() for m, v in c.items()}
        ctx.timings.update(r.times)
        write_csv(
            ctx.out_dir / "table.csv",
            ["method", "avg_time_headway", "aave"],
            ([m, f"{r.table[m]['avg_time_headway']:.6f}", f"{r.table[m]['aave']:.6f}"] for m in METHODS),
        )
        return self.render(ctx, r)

    def render(self, ctx: Context, r: PaperResult) -> list[str]:
        fig, grid = ctx.plan.fig_dir, ctx.plan.grid
        L = [
            fmt.heading("Table I: sine disturbance"),
            *fmt.table(
                ["method", "avg time headway (s): paper", "ours", "AAVE (m/s): paper", "ours"],
                (
                    [
                        REGISTRY[m].label,
                        fmt.num(PAPER_TABLE[m]["avg_time_headway"], fmt.SECONDS),
                        fmt.num(r.table[m]["avg_time_headway"], fmt.SECONDS),
                        fmt.num(PAPER_TABLE[m]["aave"], fmt.SECONDS),
                        fmt.num(r.table[m]["aave"], fmt.SECONDS),
                    ]
                    for m in METHODS
                ),
            ),
            "",
            fmt.heading(f"Fig. 3: safety-guaranteed regions ({grid} x {grid} grid)"),
        ]
        rows = []
        for scen, a in r.areas.items():
            ratio = a["m5"] / a["m2"] if a["m2"] > 0 else float("inf")
            rows.append(
                [
                    scen,
                    *(fmt.num(a[m], fmt.AREA) for m in METHODS),
                    fmt.num(ratio, fmt.RATIO),
                    fmt.num(PAPER_REGION_RATIO[scen], 1),
                ]
            )
        L += fmt.table(["scenario", *(m.upper() for m in METHODS), "M5/M2 ours", "M5/M2 paper"], rows)
        L += [
            "",
            "Areas in m/s^2 x s; a cell is safe when no vehicle at or behind the first CAV collides.",
            "",
        ]
        for scen in r.regions:
            L.append(ctx.image(fig / f"fig3_regions_{scen}.png", f"regions {scen}, M2 and M5"))
            L.append(ctx.image(fig / f"regions_all_{scen}.png", f"regions {scen}, all methods"))
        L.append(fmt.heading("Figs. 4-5: scenario 1 (head brakes) and scenario 2 (HDV 5 accelerates)"))
        rows = [
            [
                label,
                m.upper(),
                fmt.yes_no(v.collision),
                fmt.num(v.first_collision_time, 1),
                fmt.num(v.min_h, fmt.METRES),
                fmt.num(v.min_spacing, fmt.METRES),
                fmt.num(v.avg_time_headway, fmt.SECONDS),
                fmt.num(v.stats.get("relaxed_steps", 0.0), 0),
            ]
            for label, cs in (("1", r.case1), ("2", r.case2))
            for m, v in cs.items()
        ]
        L += fmt.table(
            [
                "scenario",
                "method",
                "collision",
                "first collision (s)",
                "min h (m)",
                "min spacing (m)",
                "avg time headway (s)",
                "relaxed steps",
            ],
            rows,
        )
        L += ["", COLLIDED_NOTE, ""]
        for stem in ("fig4a5a_scenario1", "fig4b5b_scenario2"):
            L.append(ctx.image(fig / f"{stem}_h.png", f"{stem} h"))
            L.append(ctx.image(fig / f"{stem}_spacing.png", f"{stem} spacing"))
        L += [
            fmt.heading("Fig. 6: positions relative to the head in scenario 2 (M5, M3)"),
            ctx.image(fig / "fig6_positions.png", "fig6"),
            fmt.heading("Animations of the case studies (one lane per method; red outline: spacing <= 0)"),
            ctx.image(fig / "anim_scenario1.gif", "scenario 1 animation"),
            ctx.image(fig / "anim_scenario2.gif", "scenario 2 animation"),
            fmt.heading("Fig. 2: conformal prediction for HDV 1"),
            ctx.image(r.fig2, "fig2"),
        ]
        c = r.coverage
        if c is not None:
            L.append(
                f"Empirical coverage of `{c.predictor}` (C = {fmt.sig(c.threshold_C)} m/s^2) on fresh "
                f"rollouts: {fmt.num(c.coverage, fmt.COVERAGE)} of {c.n_scores} scores (target "
                f"{fmt.num(c.target, 2)}, binomial std {fmt.num(c.binomial_std, fmt.COVERAGE)}).\n"
            )
        L += [fmt.heading("Fig. 7: training curves"), ctx.image(r.fig7, "fig7")]
        return L


COLLIDED_NOTE = (
    "Metrics of a run that collided (time headway, AAVE) are means over its steps up to the "
    "collision; the safety metrics (min h, min spacing) cover the whole run."
)
