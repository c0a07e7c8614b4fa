"""Section "A braking-aware barrier": M4/M5 trained with the braking-aware CAV barrier beside the
paper-barrier M4/M5 (the runs: :func:`safeplatoon.evaluation.braking.braking_runs`). Its claims
are the expectations of the barrier, declared here over :class:`BrakingEvidence` and checked, not
assumed (``paper``: not in the paper); its regions join ``regions.json`` (``m4-braking``,
``m5-braking``), its sine rows go to ``table_braking.csv`` and its case numbers to ``cases.json``
(key ``braking``)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from ...config import REGION_SCENARIOS
from ...evaluation.braking import (
    GAP_ENVS,
    GAP_SEEDS,
    PAIRS,
    VARIANTS,
    BrakingRuns,
    braking_runs,
    safe_set_sizes,
)
from ...evaluation.case_studies import CaseMetrics
from ...evaluation.claims import H_TOL, Claim
from ...evaluation.figures import training_summary
from ...evaluation.regions import Region, plot_regions
from ...methods import BRAKING, REGISTRY
from .. import fmt
from ..files import JSON, JSONObject, write_csv
from ..plan import METHODS, Plan
from ..runner import Job
from ..section import ClaimRecord, Context, Section, converged_key, key
from .paper import PaperResult

# claims.json's "paper" of these claims; its words are part of claims.json and kept as they were
NOT_IN_PAPER = "not in the paper (our expectation)"
BASES: tuple[str, ...] = tuple(b for b, _ in PAIRS)  # m4, m5
FOUR: tuple[str, ...] = tuple(m for pair in PAIRS for m in pair)  # m4, m4-braking, m5, m5-braking


@dataclass(frozen=True)
class HeldOutRow:
    """One controller in one held-out braking case."""

    relaxed_steps: float
    cav_min_h: float
    cav_min_h_braking: float
    collision: bool

    def to_json(self) -> JSONObject:
        return asdict(self)  # type: ignore[return-value]


@dataclass(frozen=True)
class Gap:
    """The equilibrium-gap price of one controller on the training disturbance."""

    mean_spacing: float
    avg_time_headway: float
    aave: float
    episode_return: float

    def to_json(self) -> JSONObject:
        return asdict(self)  # type: ignore[return-value]


@dataclass(frozen=True)
class Grid:
    """A region grid as the claims read it, from its ``regions.json`` record (``cav_min_h``: the
    braking variants' per-cell CAV minima; ``None`` for the other controllers)."""

    safe: tuple[int, ...]  # flattened [magnitude][duration]
    relaxed_steps: tuple[float, ...]
    cav_min_h: tuple[float, ...] | None
    safe_cells: int
    cells: int

    @classmethod
    def of(cls, rec: Mapping[str, JSON]) -> Grid:
        def flat(k: str) -> tuple[float, ...]:
            return tuple(y for row in rec[k] for y in row)  # type: ignore[union-attr]

        return cls(
            tuple(int(x) for x in flat("safe")),
            flat("relaxed_steps"),
            flat("cav_min_h") if "cav_min_h" in rec else None,
            int(rec["safe_cells"]),
            int(rec["cells"]),
        )  # type: ignore[arg-type]


@dataclass(frozen=True)
class BrakingResult:
    """The braking job's runs (:class:`~safeplatoon.evaluation.braking.BrakingRuns`, converted):
    case metrics per scenario, Table I rows, held-out cases, the variants' region records (with
    the CAVs' per-cell minima), the equilibrium gap, the case figures and the seconds of each part."""

    case1: Mapping[str, CaseMetrics]
    case2: Mapping[str, CaseMetrics]
    sine: Mapping[str, Mapping[str, float]]
    held_out: Mapping[str, Mapping[str, HeldOutRow]]
    regions: Mapping[str, Mapping[str, JSONObject]]
    gap: Mapping[str, Gap]
    figures: Sequence[Path]
    times: Mapping[str, float]

    @classmethod
    def of(cls, r: BrakingRuns) -> BrakingResult:
        held = {
            lab: {
                m: HeldOutRow(
                    float(x["relaxed_steps"]),
                    float(x["cav_min_h"]),
                    float(x["cav_min_h_braking"]),
                    bool(x["collision"]),
                )
                for m, x in rows.items()
            }
            for lab, rows in r.held.items()
        }
        gap = {
            m: Gap(g["mean_spacing"], g["avg_time_headway"], g["aave"], g["episode_return"])
            for m, g in r.gap.items()
        }
        return cls(r.cases[1], r.cases[2], r.sine, held, r.regions, gap, tuple(r.figures), r.times)


def job_braking(plan: Plan) -> BrakingResult:
    """The braking-aware barrier's runs (M4/M5 and their braking variants)."""
    cfg = plan.config()
    ctrls = {m: plan.controller(m, cfg) for m in (*METHODS, *BRAKING)}
    return BrakingResult.of(braking_runs(cfg, ctrls, plan.grid, plan.fig_dir))


@dataclass(frozen=True)
class BrakingEvidence:
    """What the braking claims are checked on (keyed by registry id): the case studies (stats with
    ``cav_min_h``), the held-out cases, the region grids of the paper's controllers and the
    variants, the equilibrium gap and the training summaries (``None``: not evaluated)."""

    case1: Mapping[str, CaseMetrics]
    case2: Mapping[str, CaseMetrics]
    held_out: Mapping[str, Mapping[str, HeldOutRow]]
    grids: Mapping[str, Mapping[str, Grid]]
    gap: Mapping[str, Gap]
    training: Mapping[str, Mapping[str, JSON]] | None


def _brake(ev: BrakingEvidence) -> Mapping[str, Grid]:
    return ev.grids.get("brake", {})


def _has(ev: BrakingEvidence, scen: str, names: Sequence[str]) -> bool:
    return all(n in ev.grids.get(scen, {}) for n in names)


def _sc1_ok(ev: BrakingEvidence) -> bool:
    return all(
        ev.case1[v].stats["relaxed_steps"] == 0 and ev.case1[v].stats["cav_min_h"] >= -H_TOL for v in VARIANTS
    )


def _held_variants(ev: BrakingEvidence) -> dict[str, dict[str, float]]:
    return {
        f"{lab} / {v}": {"relaxed_steps": r[v].relaxed_steps, "cav_min_h": r[v].cav_min_h}
        for lab, r in ev.held_out.items()
        for v in VARIANTS
    }


def _held(ev: BrakingEvidence) -> dict[str, JSON]:
    return {
        "braking": _held_variants(ev),
        "paper_relaxed_steps": {
            f"{lab} / {b}": r[b].relaxed_steps for lab, r in ev.held_out.items() for b in BASES
        },
    }


def _held_ok(ev: BrakingEvidence) -> bool | None:
    hv = _held_variants(ev)
    return all(x["relaxed_steps"] == 0 and x["cav_min_h"] >= -H_TOL for x in hv.values()) if hv else None


def _failing(g: Grid) -> int:
    assert g.cav_min_h is not None
    return sum(1 for r, h in zip(g.relaxed_steps, g.cav_min_h, strict=True) if r > 0 or h < -H_TOL)


def _grid(ev: BrakingEvidence) -> dict[str, JSON]:
    if not _has(ev, "brake", VARIANTS):
        return {}
    g = _brake(ev)
    return {
        "cells": g[VARIANTS[0]].cells,
        "relaxed_steps_total": {v: sum(g[v].relaxed_steps) for v in VARIANTS},
        "cav_min_h": {v: min(g[v].cav_min_h or ()) for v in VARIANTS},
        "cells_failing": {v: _failing(g[v]) for v in VARIANTS},
        "paper_relaxed_steps_total": {b: sum(g[b].relaxed_steps) for b in BASES if b in g},
    }


# [section-specific] the rows whose brake-grid regions the "nearly full" claim reads
NEAR_FULL = ("m1", "m5", "m5-braking")


def _fractions(ev: BrakingEvidence) -> dict[str, float]:
    return {k: _brake(ev)[k].safe_cells / _brake(ev)[k].cells for k in NEAR_FULL}


def _near_full(ev: BrakingEvidence) -> dict[str, JSON]:
    if not _has(ev, "brake", NEAR_FULL):
        return {}
    out: dict[str, JSON] = {f"{k}_safe_fraction": v for k, v in _fractions(ev).items()}
    return out | {f"{k}_safe_cells": _brake(ev)[k].safe_cells for k in NEAR_FULL}


def _near_full_ok(ev: BrakingEvidence) -> bool | None:
    if not _has(ev, "brake", NEAR_FULL):
        return None
    fr = _fractions(ev)
    return fr["m5-braking"] - fr["m5"] > fr["m1"] - fr["m5-braking"]


def _lost_gained(ev: BrakingEvidence) -> tuple[tuple[int, ...], tuple[int, ...], int, int]:
    g = ev.grids["hdv-accel"]
    a, b = g["m5"].safe, g["m5-braking"].safe
    lost = sum(1 for x, y in zip(a, b, strict=True) if x and not y)
    return a, b, lost, sum(1 for x, y in zip(a, b, strict=True) if y and not x)


def _sc2(ev: BrakingEvidence) -> dict[str, JSON]:
    if not _has(ev, "hdv-accel", ("m5", "m5-braking")):
        return {}
    a, b, lost, gained = _lost_gained(ev)
    return {"m5_safe_cells": sum(a), "m5_braking_safe_cells": sum(b), "lost": lost, "gained": gained}


def _gap(ev: BrakingEvidence) -> dict[str, JSON]:
    if not ("m5" in ev.gap and "m5-braking" in ev.gap):
        return {}
    p, q = ev.gap["m5"], ev.gap["m5-braking"]
    return {
        "m5_mean_spacing": p.mean_spacing,
        "m5_braking_mean_spacing": q.mean_spacing,
        "m5_avg_time_headway": p.avg_time_headway,
        "m5_braking_avg_time_headway": q.avg_time_headway,
        "m5_return": p.episode_return,
        "m5_braking_return": q.episode_return,
    }


def _training(ev: BrakingEvidence) -> dict[str, JSON]:
    assert ev.training is not None
    return {v: ev.training.get(v, {}) for v in VARIANTS}


# The barrier's expectations in the order of claims.json (after the paper's, the uncertainty and
# the SUMO claims).
CLAIMS: tuple[Claim[BrakingEvidence], ...] = (
    Claim(
        "braking_sc1_no_relaxation",
        "Braking barrier, scenario 1: no relaxed step and every CAV's h >= 0 at every step "
        "(M4- and M5-braking; the paper-barrier M4/M5 beside).",
        NOT_IN_PAPER,
        lambda ev: {
            f"{m}_{k}": ev.case1[m].stats[k]
            for m in [*VARIANTS, *BASES]
            for k in ("relaxed_steps", "cav_min_h")
        },
        _sc1_ok,
        "relaxed steps == 0 and CAV min h >= -1e-9 m for m4-braking, m5-braking",
    ),
    Claim(
        "braking_held_out_no_relaxation",
        "Braking barrier, held-out braking (each HDV ahead of a CAV at 4 and 5 m/s^2 for 3 s, "
        "the head at 5 m/s^2 for 8 s): no relaxed step and CAV h >= 0 at every step.",
        NOT_IN_PAPER,
        _held,
        _held_ok,
        "relaxed steps == 0 and CAV min h >= -1e-9 m in every case, both variants",
    ),
    Claim(
        "braking_brake_grid_no_relaxation",
        "Braking barrier, every cell of the brake-region grid: no relaxed step and CAV h >= 0 at every step.",
        NOT_IN_PAPER,
        _grid,
        lambda ev: (
            all(_failing(_brake(ev)[v]) == 0 for v in VARIANTS) if _has(ev, "brake", VARIANTS) else None
        ),
        "no cell with a relaxed step or CAV min h < -1e-9 m, m4-braking and m5-braking",
    ),
    Claim(
        "braking_brake_region_near_full",
        "Braking barrier: M5-braking's brake region approaches the full grid (M1's).",
        NOT_IN_PAPER,
        _near_full,
        _near_full_ok,
        "M5-braking closes more than half of the gap between M5's safe fraction and M1's",
    ),
    Claim(
        "braking_sc2_no_cells_lost",
        "Braking barrier, scenario 2 grid: M5-braking loses no safe cell of M5's.",
        NOT_IN_PAPER,
        _sc2,
        lambda ev: _lost_gained(ev)[2] == 0 if _has(ev, "hdv-accel", ("m5", "m5-braking")) else None,
        "no cell safe for M5 and unsafe for M5-braking",
    ),
    Claim(
        "braking_equilibrium_gap_price",
        "Braking barrier: the price is a larger equilibrium gap (training disturbance, "
        f"{len(GAP_SEEDS) * GAP_ENVS} unseen episodes).",
        NOT_IN_PAPER,
        _gap,
        lambda ev: (
            ev.gap["m5-braking"].mean_spacing > ev.gap["m5"].mean_spacing
            if "m5" in ev.gap and "m5-braking" in ev.gap
            else None
        ),
        "mean CAV spacing M5-braking > M5 (the size of the difference is the price)",
    ),
    Claim(
        "braking_training_converges",
        "The braking variants' MAPPO training converges within 450 episodes.",
        NOT_IN_PAPER,
        _training,
        lambda ev: all(bool(t.get("converged")) for t in _training(ev).values()),  # type: ignore[union-attr]
        "last 10% of updates: mean return within 5% of the total gain of the preceding 10%",
        applies=lambda ev: ev.training is not None,
    ),
)

KEYS = {
    "braking_sc1_no_relaxation": key("relaxed steps / CAV min h, M5-braking", "m5-braking_relaxed_steps",
                                     "m5-braking_cav_min_h", nd=(0, fmt.METRES), sep=" / ", unit="m"),
    "braking_brake_grid_no_relaxation": key(
        "failing cells M4- / M5-braking", "cells_failing.m4-braking", "cells_failing.m5-braking", sep=" / "
    ),
    "braking_brake_region_near_full": key(
        "safe cells M5-braking vs M5 vs M1", "m5-braking_safe_cells", "m5_safe_cells", "m1_safe_cells"
    ),
    "braking_sc2_no_cells_lost": key("cells lost / gained", "lost", "gained", sep=" / "),
    "braking_equilibrium_gap_price": key(
        "mean CAV spacing M5-braking vs M5", "m5_braking_mean_spacing", "m5_mean_spacing", unit="m"
    ),
}


def _region(d: Mapping[str, JSON]) -> Region:
    """A :class:`~safeplatoon.evaluation.regions.Region` back from its regions.json record (the figure)."""
    t = torch.tensor
    return Region(
        t(d["magnitudes"]), t(d["durations"]), t(d["safe"]).bool(), t(d["min_h"]), t(d["relaxed_steps"])
    )


class BrakingSection(Section):
    title = "A braking-aware barrier"

    def jobs(self) -> list[Job[Plan]]:
        return [Job("braking", job_braking)]

    def key_number(self, claim: ClaimRecord) -> str:
        if claim.id == "braking_training_converges":
            return converged_key(claim)
        if claim.id == "braking_held_out_no_relaxation":
            rows = claim.measured.get("braking")
            if isinstance(rows, Mapping) and rows:
                rel = sum(float(r["relaxed_steps"]) for r in rows.values())  # type: ignore[index,arg-type]
                mh = min(float(r["cav_min_h"]) for r in rows.values())  # type: ignore[index,arg-type]
                return (f"relaxed steps {fmt.num(rel, 0)}, CAV min h {fmt.num(mh, fmt.METRES)} m "
                        f"over {len(rows)} runs")
            return ""
        k = KEYS.get(claim.id)
        return k(claim) if k is not None else ""

    def finish(self, ctx: Context) -> list[str]:
        r = ctx.result("braking", BrakingResult)
        paper = ctx.result("paper", PaperResult)
        fig_dir = ctx.plan.fig_dir
        for scen, recs in r.regions.items():  # M1, M5 (the paper's grids: not rerun) and M5-braking
            shown = {
                m: recs[m] if m in recs else paper.regions[scen][m]
                for m in NEAR_FULL
                if m in recs or m in paper.regions[scen]
            }
            plot_regions(
                {m: g if isinstance(g, Region) else _region(g) for m, g in shown.items()},
                scen,
                fig_dir / f"braking_regions_{scen}.png",
            )
        for scen, recs in r.regions.items():
            ctx.regions.setdefault(scen, {}).update(recs)
        grids = {s: {m: Grid.of(rec) for m, rec in ctx.regions[s].items()} for s in r.regions}
        logs = ctx.plan.braking_logs()
        training = training_summary(logs) if logs is not None else None
        ev = BrakingEvidence(r.case1, r.case2, r.held_out, grids, r.gap, training)
        ctx.claims += [ClaimRecord.of(c.check(ev), "braking") for c in CLAIMS if c.applies(ev)]
        sizes = safe_set_sizes(ctx.cfg)
        ctx.cases["braking"] = {
            "scenario1": {m: v.to_json() for m, v in r.case1.items()},
            "scenario2": {m: v.to_json() for m, v in r.case2.items()},
            "held_out": {lab: {m: x.to_json() for m, x in rows.items()} for lab, rows in r.held_out.items()},
            "equilibrium_gap": {m: g.to_json() for m, g in r.gap.items()},
            "safe_set_spacing_at_15": sizes,
            "timings_s": dict(r.times),
        }
        write_csv(
            ctx.out_dir / "table_braking.csv",
            ["method", "cav_barrier", "avg_time_headway", "aave"],
            (
                [m, REGISTRY[m].cav_barrier, f"{row['avg_time_headway']:.6f}", f"{row['aave']:.6f}"]
                for m, row in r.sine.items()
            ),
        )
        return self.render(ctx, r, ev, sizes)

    def render(
        self, ctx: Context, r: BrakingResult, ev: BrakingEvidence, sizes: Sequence[Mapping[str, float]]
    ) -> list[str]:
        pc, grid = ctx.cfg.platoon, ctx.plan.grid
        b = ctx.cfg.safety.lead_brake_for(pc.a_min)
        label = {m: REGISTRY[m].label for m in FOUR}
        L = [
            fmt.heading(self.title),
            "Not in the paper. The paper's CAV barrier `h = s - tau v` ignores the actuator limit: "
            "once the closing speed is more than full braking absorbs within `tau`, no admissible "
            "acceleration meets its row and the layer relaxes it. The braking barrier "
            "`h_B = min_m (s_m - tau e_m)` over the worst-case continuation (the ego at `a_min`, the vehicle "
            f"ahead at `-lead_brake` = -{b:g} m/s^2, forward Euler with clip and velocity floor; "
            "`safety/barriers.py`) keeps its row feasible at every state of its set, and `h_B >= 0` implies "
            "`h >= 0`. M4- and M5-braking are trained with it (same budget and settings as M4/M5; "
            "`data/policies/README.md`). Every number below is measured; the claims (summary above) are "
            "the barrier's expectations, checked.\n",
            "**Headway and AAVE with each barrier** (Table I sine; scenario 1; training disturbance, "
            f"{len(GAP_SEEDS) * GAP_ENVS} unseen episodes)\n",
        ]
        L += fmt.table(
            [
                "method",
                "sine TH (s)",
                "sine AAVE (m/s)",
                "sc. 1 TH (s)",
                "sc. 1 AAVE (m/s)",
                "training: mean CAV spacing (m)",
                "training TH (s)",
                "training return",
            ],
            (
                [
                    label[m],
                    fmt.num(r.sine[m]["avg_time_headway"], fmt.SECONDS),
                    fmt.num(r.sine[m]["aave"], fmt.SECONDS),
                    fmt.num(ev.case1[m].avg_time_headway, fmt.SECONDS),
                    fmt.num(ev.case1[m].aave, fmt.SECONDS),
                    fmt.num(ev.gap[m].mean_spacing, fmt.METRES),
                    fmt.num(ev.gap[m].avg_time_headway, fmt.SECONDS),
                    fmt.num(ev.gap[m].episode_return, fmt.RETURN),
                ]
                for m in FOUR
            ),
        )
        L += [
            "",
            "**Size of the safe set**: the spacing each barrier needs at 15 m/s (m), vehicle ahead at "
            "15 - closing speed\n",
        ]
        L += fmt.table(
            [
                "closing speed (m/s)",
                "paper `tau v`",
                f"braking `S_B` (lead_brake {b:g})",
                "braking `S_B` (lead_brake 8)",
            ],
            (
                [
                    f"{s['closing_speed']:g}",
                    fmt.num(s["paper"], fmt.METRES),
                    fmt.num(s["braking"], fmt.METRES),
                    fmt.num(s["braking_lead8"], fmt.METRES),
                ]
                for s in sizes
            ),
        )
        L += ["", "**Relaxed steps and CAV minimum h** (CAVs' own `h = s - tau v`, every step they act)\n"]

        def cell(rel: float, mh: float | None) -> str:
            return f"{fmt.num(rel, 0)} / {fmt.num(mh, fmt.METRES)}"

        rows = [
            [lab, *(cell(cs[m].stats.get("relaxed_steps", 0.0), cs[m].stats["cav_min_h"]) for m in FOUR)]
            for lab, cs in (("scenario 1", ev.case1), ("scenario 2", ev.case2))
        ]
        rows += [
            [lab, *(cell(x[m].relaxed_steps, x[m].cav_min_h) for m in FOUR)] for lab, x in ev.held_out.items()
        ]
        for scen in REGION_SCENARIOS:
            g = ev.grids.get(scen, {})
            rows.append(
                [
                    f"{scen} grid {grid} x {grid} (total, min)",
                    *(
                        cell(sum(g[m].relaxed_steps), min(g[m].cav_min_h) if g[m].cav_min_h else None)
                        if m in g
                        else "n/a"
                        for m in FOUR
                    ),
                ]
            )
        L += fmt.table(["case", *(m.upper() for m in FOUR)], rows)
        L += [
            "",
            "Entries: relaxed steps / min CAV h (m). The paper-barrier grids report no CAV-only minimum "
            "(n/a): their `min_h` in regions.json covers every vehicle at or behind the first CAV.",
            "",
            f"**Regions** ({grid} x {grid}): safe cells",
        ]
        for scen in REGION_SCENARIOS:
            g = ev.grids.get(scen, {})
            L.append(
                f"- {scen}: "
                + ", ".join(f"{m.upper()} {g[m].safe_cells}/{g[m].cells}" for m in ("m1", *FOUR) if m in g)
            )
        L += [
            "",
            ctx.image(ctx.plan.fig_dir / "braking_scenario1_h.png", "scenario 1 h, both barriers"),
            ctx.image(ctx.plan.fig_dir / "braking_regions_brake.png", "brake regions, M1, M5, M5-braking"),
            ctx.image(
                ctx.plan.fig_dir / "braking_regions_hdv-accel.png", "hdv-accel regions, M1, M5, M5-braking"
            ),
        ]
        return L
