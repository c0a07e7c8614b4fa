"""Section "Across seeds and extra controllers": every shipped seed of M2-M5 through the paper's
experiments (:mod:`safeplatoon.evaluation.seeds`: each claim gains ``per_seed``, ``holds_in`` and
``verdict``; ``seeds.json`` and ``table_seeds.csv`` hold Table I and the region ratios over the
seeds), the extra controllers (the CTH-ACC baseline alone and behind each layer, the robust-mix
policies; ``extras.json``), the robust-mix table and the shipped PPO-gap ablation."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from ...config import REGION_SCENARIOS, Config
from ...evaluation.case_studies import CaseMetrics, plot_case, run_case, sine_table
from ...evaluation.claims import PAPER_REGION_RATIO, PAPER_TABLE
from ...evaluation.regions import plot_regions, safety_regions
from ...evaluation.robustness import sine_grid_many, summarise, unseen_training_many
from ...evaluation.seeds import (
    SEED_METHODS,
    across_seeds,
    seed_case_runs,
    seed_evidence_from,
    seed_region_areas,
    seed_statistics,
    shipped_seeds,
)
from ...loop.controllers import Controller
from ...marl.policy import shipped_policy_path
from ...methods import LINEAR, LINEAR_VARIANTS, M2, REGISTRY, ROBUST, get_method
from .. import fmt
from ..files import JSON, JSONObject, write_csv, write_json
from ..plan import OUTSIDE_SINES, Plan
from ..runner import Job
from ..section import Context, Section
from .paper import PaperResult


@dataclass(frozen=True)
class ExtraResult:
    """The extra controllers' case metrics, region areas, Table I rows and figures."""

    case1: Mapping[str, CaseMetrics]
    case2: Mapping[str, CaseMetrics]
    names: tuple[str, ...]
    areas: Mapping[str, Mapping[str, float]]
    table: Mapping[str, Mapping[str, float]]
    figures: tuple[Path, ...]


@dataclass(frozen=True)
class RobustRow:
    """One controller of the robust-mix table: the unseen training-disturbance summary
    (:func:`~safeplatoon.evaluation.robustness.summarise`) and its sine cells."""

    mean_return: float
    avg_time_headway: float
    max_spacing: float
    collisions: int
    episodes: int
    sine: tuple[Mapping[str, float | str | bool], ...]

    def to_json(self) -> JSONObject:
        return {
            "unseen": {
                "mean_return": self.mean_return,
                "avg_time_headway": self.avg_time_headway,
                "max_spacing": self.max_spacing,
                "collisions": self.collisions,
                "episodes": self.episodes,
            },
            "sine": [dict(s) for s in self.sine],
        }


@dataclass(frozen=True)
class RobustResult:
    rows: Mapping[str, RobustRow]


@dataclass(frozen=True)
class SeedCases:
    """Case metrics and Table I rows of every extra seed, keyed ``method/seed<k>``."""

    case1: Mapping[str, CaseMetrics]
    case2: Mapping[str, CaseMetrics]
    table: Mapping[str, Mapping[str, float]]

    def runs(self) -> Mapping[str, Mapping[str, object]]:
        return {"case1": self.case1, "case2": self.case2, "table": self.table}


def _robust_ids(plan: Plan) -> list[str]:
    """The robust-mix policies there are: retrained (``--retrain``) or shipped."""
    return [m for m in ROBUST if m in plan.checkpoints or shipped_policy_path(get_method(m)).is_file()]


def extra_controllers(plan: Plan, cfg: Config) -> dict[str, Controller]:
    """The CTH-ACC baseline alone and behind each layer; the robust-mix policies there are."""
    ids = [LINEAR.id, *(v.id for v in LINEAR_VARIANTS), *_robust_ids(plan)]
    return {m: plan.controller(m, cfg) for m in ids}


def job_extra_controllers(plan: Plan) -> ExtraResult:
    """Case studies, regions and Table I of the extra controllers, with their figures."""
    cfg, fig_dir = plan.config(), plan.fig_dir
    extra = extra_controllers(plan, cfg)
    first, sc2 = plan.focus(cfg)
    e1 = run_case(cfg, "brake", extra, focus=first)
    e2 = run_case(cfg, "hdv-accel", extra, focus=sc2)
    figs = plot_case(e1, cfg, fig_dir, "extra_scenario1") + plot_case(e2, cfg, fig_dir, "extra_scenario2")
    areas = {}
    for scen, (mg, du) in plan.grids().items():
        regs = safety_regions(cfg, extra, scen, mg, du)
        areas[scen] = {n: r.area for n, r in regs.items()}
        figs.append(plot_regions(regs, scen, fig_dir / f"regions_extra_{scen}.png"))
    return ExtraResult(
        {n: e1.metrics(n) for n in e1.names},
        {n: e2.metrics(n) for n in e2.names},
        tuple(e1.names),
        areas,
        sine_table(cfg, extra),
        tuple(figs),
    )


def job_robust(plan: Plan) -> RobustResult:
    """The robust-mix table: M1, the CTH-ACC baseline, M2, M5 and their robust-mix versions on the
    unseen training-disturbance episodes and on the sines of :data:`~..plan.OUTSIDE_SINES`."""
    cfg = plan.config()
    rows = plan.row_ids()  # M1, M2, M5 as their rows (--cav-barrier); only the controllers used
    names = ["m1", LINEAR.id, "m2", "m5", *_robust_ids(plan)]
    ctrls = {n: plan.controller(rows.get(n, n), cfg) for n in names}
    seeds = range(1001, 1003) if plan.quick else range(1001, 1011)
    unseen = unseen_training_many(cfg, ctrls, seeds=seeds)
    sines = sine_grid_many(cfg, ctrls, *OUTSIDE_SINES)
    out = {}
    for n in ctrls:
        u = summarise(unseen[n])
        out[n] = RobustRow(
            u["mean_return"],
            u["avg_time_headway"],
            u["max_spacing"],
            int(u["collisions"]),
            int(u["episodes"]),
            tuple(sines[n]),
        )
    return RobustResult(out)


def _seeds(plan: Plan) -> dict[int, dict[str, tuple[Path, Path]]]:
    return {} if plan.retrain else shipped_seeds()


def job_seeds_cases(plan: Plan) -> SeedCases | None:
    """Case studies and Table I of every shipped extra seed (``None``: none shipped, or retrained)."""
    seeds = _seeds(plan)
    if not seeds:
        return None
    cfg = plan.config()
    d = seed_case_runs(cfg, seeds, plan.focus(cfg))
    return SeedCases(d["case1"], d["case2"], d["table"])


def job_seeds_regions(plan: Plan, scenario: str) -> dict[str, float] | None:
    """The M2/M5 region areas of one scenario for every shipped extra seed (``None``: none)."""
    seeds = _seeds(plan)
    if not seeds:
        return None
    mags, durs = plan.grids()[scenario]
    return seed_region_areas(plan.config(), seeds, scenario, mags, durs)


def ablation_path() -> Path:
    """The shipped PPO-gap ablation (measured by ``safeplatoon sweep``, not rerun by reproduce)."""
    return shipped_policy_path(M2).with_name("ablation.json")


def _ci_text(d: Mapping[str, JSON], nd: int = 2) -> str:
    ci = d["ci95"]
    assert isinstance(ci, list)
    return fmt.estimate(d["mean"], ci, nd)  # type: ignore[arg-type]


def ppo_gap_lines(path: Path) -> list[str]:
    """The report's "Why M2 trails a standard PPO" paragraph from the shipped ablation file."""
    if not path.is_file():
        return []
    ab = json.loads(path.read_text(encoding="utf-8"))
    rows = []
    for name, v in ab["variants"].items():
        r = v["unseen_return"]
        rows.append(
            [
                name,
                str(len(r["values"])),
                _ci_text(r, fmt.RETURN),
                ", ".join(fmt.num(x, fmt.RETURN) for x in r["values"]),
                fmt.num(v["unseen_time_headway"]["mean"], fmt.SECONDS),
                fmt.num(v["sine_sin_time_headway"]["mean"], fmt.SECONDS),
            ]
        )
    return [
        fmt.heading("Why M2 trails a standard PPO"),
        ab["setup"] + "\n",
        *fmt.table(
            [
                "M2 variant",
                "seeds",
                "unseen return, mean [95 % CI]",
                "per seed",
                "unseen TH (s)",
                "Table I sine TH (s)",
            ],
            rows,
        ),
        "",
        ab["finding"],
        "",
    ]


class SeedsSection(Section):
    title = "Across seeds"

    def jobs(self) -> list[Job[Plan]]:
        return [
            Job("extra_controllers", job_extra_controllers),
            Job("robust", job_robust),
            Job("seeds_cases", job_seeds_cases),
            *(Job(f"seeds_regions:{s}", job_seeds_regions, (s,)) for s in REGION_SCENARIOS),
        ]

    def finish(self, ctx: Context) -> list[str]:
        base = ctx.result("paper", PaperResult).evidence()
        extra = ctx.result("extra_controllers", ExtraResult)
        robust = ctx.result("robust", RobustResult)
        runs = ctx.results["seeds_cases"]
        areas = {s: ctx.results[f"seeds_regions:{s}"] for s in REGION_SCENARIOS}
        have = isinstance(runs, SeedCases) and all(isinstance(a, dict) for a in areas.values())
        seeds = shipped_seeds() if have else {}
        seed_ev = seed_evidence_from(seeds, base, runs.runs(), areas) if have else {}  # type: ignore[union-attr,arg-type]
        # the paper's claims on every seed; a section that checked its own claims per seed keeps them
        todo = [i for i, c in enumerate(ctx.claims) if not c.per_seed]
        records = across_seeds([ctx.claims[i].to_json() for i in todo], seed_ev)  # type: ignore[misc]
        for i, r in zip(todo, records, strict=True):
            ctx.claims[i] = ctx.claims[i].with_seeds(r)
        stats = seed_statistics({0: base, **seed_ev}, SEED_METHODS)
        write_json(
            ctx.out_dir / "extras.json",
            {
                "scenario1": {n: m.to_json() for n, m in extra.case1.items()},
                "scenario2": {n: m.to_json() for n, m in extra.case2.items()},
                "areas": extra.areas,
                "table": extra.table,
                "robust": {n: r.to_json() for n, r in robust.rows.items()},
            },
        )
        write_json(ctx.out_dir / "seeds.json", stats)
        rows = []
        for m in SEED_METHODS:
            t, a = stats["table"][m]["avg_time_headway"], stats["table"][m]["aave"]
            rows.append(
                [
                    m,
                    t["n"],
                    *(f"{x:.6f}" for x in (t["mean"], *t["ci95"])),
                    f"{PAPER_TABLE[m]['avg_time_headway']:.2f}",
                    *(f"{x:.6f}" for x in (a["mean"], *a["ci95"])),
                    f"{PAPER_TABLE[m]['aave']:.2f}",
                ]
            )
        write_csv(
            ctx.out_dir / "table_seeds.csv",
            [
                "method",
                "n_seeds",
                "avg_time_headway_mean",
                "avg_time_headway_ci95_lo",
                "avg_time_headway_ci95_hi",
                "avg_time_headway_paper",
                "aave_mean",
                "aave_ci95_lo",
                "aave_ci95_hi",
                "aave_paper",
            ],
            rows,
        )
        return [*self.render(ctx, stats, extra, robust), *ppo_gap_lines(ablation_path())]

    def render(
        self, ctx: Context, stats: Mapping[str, object], extra: ExtraResult, robust: RobustResult
    ) -> list[str]:
        table: Mapping[str, Mapping[str, Mapping[str, JSON]]] = stats["table"]  # type: ignore[assignment]
        ratio: Mapping[str, Mapping[str, JSON]] = stats["region_ratio"]  # type: ignore[assignment]
        labels: Mapping[str, str] = stats["labels"]  # type: ignore[assignment]
        seeds: Sequence[int] = stats["seeds"]  # type: ignore[assignment]
        multi = [c for c in ctx.claims if len(c.per_seed) > 1]
        L = [
            fmt.heading(self.title),
            f"Seeds {list(seeds)} of M2-M5 (seed 0: the shipped `mX.pt` every number above uses; the "
            "others: `data/policies/seeds/`). M1 is not learned and is the same in every seed. Intervals: "
            "mean and two-sided 95 % Student-t interval over the seeds, "
            "`mean +- t(0.975, n-1) s / sqrt(n)`.\n",
        ]
        if multi:
            L += [
                *fmt.table(
                    ["claim", "holds in", "per seed (0, 1, ...)"],
                    (
                        [
                            c.id,
                            f"{c.holds_in[0]} of {c.holds_in[1]}",
                            " ".join(fmt.yes_no(r.reproduced) for r in c.per_seed),
                        ]
                        for c in multi
                    ),
                ),
                "",
            ]
        L += [
            f"Table I over {len(seeds)} seeds (sine `A sin(2 pi t / T)`, A = 2, T = 10):\n",
            *fmt.table(
                [
                    "method",
                    "avg time headway (s): paper",
                    "mean [95 % CI]",
                    "AAVE (m/s): paper",
                    "mean [95 % CI]",
                ],
                (
                    [
                        labels[m],
                        fmt.num(PAPER_TABLE[m]["avg_time_headway"], fmt.SECONDS),
                        _ci_text(table[m]["avg_time_headway"]),
                        fmt.num(PAPER_TABLE[m]["aave"], fmt.SECONDS),
                        _ci_text(table[m]["aave"]),
                    ]
                    for m in SEED_METHODS
                ),
            ),
            "",
            *fmt.table(
                ["region ratio M5/M2", "paper", "mean [95 % CI]", "per seed"],
                (
                    [
                        scen,
                        fmt.num(PAPER_REGION_RATIO[scen], 1),
                        _ci_text(r, fmt.RATIO),
                        ", ".join(fmt.num(v, fmt.RATIO) for v in r["values"]),
                    ]  # type: ignore[union-attr]
                    for scen, r in ratio.items()
                ),
            ),
            "",
            fmt.heading("Extra controllers: the CTH-ACC baseline and the robust-mix policies"),
            "Not in the paper. CTH-ACC: `u = k_s (s - s_0 - T_h v) + k_v (v_prev - v)`, Milanés & Shladover "
            "(2014) gains; robust mix: `--train-mix robust` (policies README).\n",
        ]
        rows = []
        for name in extra.names:
            m1, m2, t = extra.case1[name], extra.case2[name], extra.table[name]
            rows.append(
                [
                    REGISTRY[name].label,
                    fmt.num(t["avg_time_headway"], fmt.SECONDS),
                    fmt.num(t["aave"], fmt.SECONDS),
                    fmt.yes_no(bool(t["collision"])),
                    fmt.yes_no(m1.collision),
                    fmt.num(m1.min_h, fmt.METRES),
                    fmt.yes_no(m2.collision),
                    fmt.num(m2.min_h, fmt.METRES),
                    fmt.num(extra.areas["brake"][name], fmt.AREA),
                    fmt.num(extra.areas["hdv-accel"][name], fmt.AREA),
                ]
            )
        L += fmt.table(
            [
                "method",
                "Table I TH (s)",
                "AAVE (m/s)",
                "sine collision",
                "sc. 1 collision",
                "sc. 1 min h (m)",
                "sc. 2 collision",
                "sc. 2 min h (m)",
                "region sc. 1",
                "region sc. 2",
            ],
            rows,
        )
        L.append("")
        L += [ctx.image(p, p.stem) for p in extra.figures]
        first = next(iter(robust.rows.values()))
        L += [
            fmt.heading("Robust-mix policies"),
            f"{first.episodes} unseen training-disturbance episodes "
            "(seeds 1001-1010 x 10 envs, quick: 1001-1002; paired) and sines "
            "`A sin|cos(2 pi t / T)` (the mix draws A in [0.5, 3], T in [5, 15] and holds out "
            "A = 2, T = 10). "
            "TH: average CAV time headway (s; up to the collision in an episode that collided); max s: "
            "largest CAV spacing (m); coll: collision.\n",
        ]
        cells = [(s["phase"], s["period"], s["amplitude"]) for s in first.sine]
        L += fmt.table(
            [
                "method",
                "unseen return",
                "unseen TH",
                *(f"{p} A={a:g} T={t:g}: TH / max s / coll" for p, t, a in cells),
            ],
            (
                [
                    REGISTRY[n].label,
                    fmt.num(r.mean_return, fmt.RETURN),
                    fmt.num(r.avg_time_headway, fmt.SECONDS),
                    *(
                        f"{fmt.num(s['avg_time_headway'], fmt.SECONDS)} / {fmt.num(s['max_spacing'], 0)} / "  # type: ignore[arg-type]
                        f"{fmt.yes_no(bool(s['collision']))}"
                        for s in r.sine
                    ),
                ]
                for n, r in robust.rows.items()
            ),
        )
        L.append("")
        return L
