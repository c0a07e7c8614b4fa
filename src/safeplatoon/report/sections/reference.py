"""Section "Against a clairvoyant reference": the cells of the reference's 12 x 12 grid
(:mod:`safeplatoon.evaluation.reference_regions`, shipped in ``data/oracle-regions/``) that M1,
M5 (paper barrier), M5-braking and M5-jerk save in each scenario, beside the reference's 144 (brake) and
85 (hdv-accel). The reference is a bound to compare with (a clairvoyant optimisation, each saved
cell verified by exact simulation), not a controller; the section states numbers, no claims. Its
file: ``reference_regions.json``; its figures: ``figures/reference_regions_<scenario>.png``."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from ...evaluation.reference_regions import (
    NECESSARY_TOTAL,
    REFERENCE_POINTS,
    Comparison,
    compare,
    load_reference,
    plot_over_reference,
    reference_regions,
)
from ...evaluation.regions import REGION_SCENARIOS
from .. import fmt
from ..files import write_json
from ..plan import Plan
from ..runner import Job
from ..section import Context, Section

# [ours] the rows: the car-following CAVs and the barriers behind M5: the paper's, the braking
# barrier, and the jerk barrier (safeplatoon.safety.barriers section 5; M5's policy behind it).
# M4 and M4-braking were measured to save the same cells as M5 and M5-braking on both grids
# (brake 65 / 144, hdv-accel 70 / 53) at about 8 CPU s more for the full run, so they are left out.
CONTROLLERS: tuple[str, ...] = ("m1", "m5", "m5-braking", "m5-jerk")
LABELS = {"m1": "M1 (CAVs drive FVD)", "m5": "M5 (paper barrier)", "m5-braking": "M5-braking",
          "m5-jerk": "M5-jerk (jerk barrier)"}


@dataclass(frozen=True)
class ReferenceResult:
    """The job's comparisons (``comparisons[scenario][controller]``), the episodes' length and the
    figures drawn (one per scenario)."""

    comparisons: Mapping[str, Mapping[str, Comparison]]
    steps: int
    figures: Sequence[Path]


def job_reference(plan: Plan) -> ReferenceResult:
    """:data:`CONTROLLERS` on both scenarios of the reference's grid (the plan's episode length:
    1000 steps, the reference's, in a full run)."""
    cfg = plan.config()
    ref = load_reference()
    ctrls = {m: plan.controller(m, cfg) for m in CONTROLLERS}
    regs = reference_regions(cfg, ctrls, ref)
    figs = [
        plot_over_reference(rs, ref, s, plan.fig_dir / f"reference_regions_{s}.png") for s, rs in regs.items()
    ]
    comps = {s: {m: compare(r, ref, s) for m, r in rs.items()} for s, rs in regs.items()}
    return ReferenceResult(comps, cfg.platoon.steps, tuple(figs))


class ReferenceSection(Section):
    title = "Against a clairvoyant reference"

    def jobs(self) -> list[Job[Plan]]:
        return [Job("reference", job_reference)]

    def finish(self, ctx: Context) -> list[str]:
        r = ctx.result("reference", ReferenceResult)
        write_json(ctx.out_dir / "reference_regions.json", {
            "steps": r.steps,
            "grid": f"{REFERENCE_POINTS} x {REFERENCE_POINTS}, magnitudes and durations linspace(1, 8, 12)",
            **{s: {m: c.to_json() for m, c in cs.items()} for s, cs in r.comparisons.items()},
        })
        return self.render(ctx, r)

    def render(self, ctx: Context, r: ReferenceResult) -> list[str]:
        n = REFERENCE_POINTS * REFERENCE_POINTS
        scens = [s for s in REGION_SCENARIOS if s in r.comparisons]
        names = [m for m in CONTROLLERS if all(m in r.comparisons[s] for s in scens)]
        refs = {s: next(iter(r.comparisons[s].values())).reference_saved for s in scens}
        L = [
            fmt.heading(self.title),
            "Not in the paper. On a 12 x 12 grid of both scenarios (magnitudes and durations 1-8; "
            "`data/oracle-regions/`), a clairvoyant optimal-control search over the two CAVs' "
            "accelerations, each saved cell then verified by exact simulation, saves "
            + ", ".join(f"{refs[s]} of {n} {s} cells" for s in scens)
            + f" (an analytic necessary condition allows at most {NECESSARY_TOTAL} hdv-accel cells). "
            "It is a bound to compare with: no real CAV knows the future. Each controller below ran "
            f"every cell for {r.steps} steps"
            + (" (quick budget: the reference's episodes last 1000)" if r.steps != 1000 else "")
            + "; a cell is saved when no vehicle at or behind the first CAV collides.\n",
        ]
        head = ["controller"]
        for s in scens:
            head += [f"{s}: saved of {n}", f"{s}: missed", f"{s}: beyond the reference"]
        head.append("hdv-accel: outside the necessary bound")
        rows = [["reference (clairvoyant)", *(x for s in scens for x in (str(refs[s]), "-", "-")), "-"]]
        for m in names:
            row = [LABELS.get(m, m.upper())]
            for s in scens:
                c = r.comparisons[s][m]
                row += [str(c.saved), str(len(c.missed)), str(len(c.beyond))]
            h = r.comparisons.get("hdv-accel", {}).get(m)
            row.append(str(len(h.outside_bound)) if h is not None else "n/a")
            rows.append(row)
        L += fmt.table(head, rows)
        L += [
            "",
            "missed: cells the reference saves and the controller does not; beyond: cells the controller "
            "saves and the reference does not (in brake none can exist: the reference saves every cell); "
            "outside the necessary bound: cells no controller can save (always 0 unless something is wrong). "
            "Cells are listed in `reference_regions.json`.",
            "",
        ]
        L += [ctx.image(p, f"saved cells over the reference, {p.stem.removeprefix('reference_regions_')}")
              for p in r.figures]
        return L
