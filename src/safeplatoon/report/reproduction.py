"""``reproduce`` as a loop over the report's sections: run every section's jobs together
(:func:`~.runner.run_jobs`, longest first), finish the sections in order over one
:class:`~.section.Context` (claims, files, markdown), then write the shared files
(``claims.json``, ``regions.json``, ``cases.json``) and ``report.md``: the summary first, then
one part per section.

Jobs (seconds of each on the idle 2-core machine, full run, in :data:`JOB_SECONDS`):

============================  =======================================================================
``paper``                     case studies (Figs. 4-6, animations), regions (Fig. 3), Table I, Figs. 2/7
``braking``                   the braking-aware barrier's runs (:func:`~..evaluation.braking.braking_runs`)
``reference``                 M1, M5, M5-braking on the clairvoyant reference's 12 x 12 grids
``uncertainty``               "Under uncertainty" (stress runs and coverage per driver population)
``sumo:<setting>``            "Under SUMO drivers", one job per driver setting
``extra_controllers``         the CTH-ACC baseline and the robust-mix policies: case studies, regions,
                              Table I
``robust``                    the robust-mix table (unseen training episodes, sines outside the mix)
``seeds_cases``               every shipped extra seed: case studies and Table I
``seeds_regions:<scenario>``  every shipped extra seed: the M2/M5 regions of one scenario
``cycles``                    "Drive cycles": M1-M5 on every head-velocity profile, one batched run
``cycles_seeds``              "Drive cycles": every shipped extra seed of M2 and M5 on the same profiles
============================  =======================================================================
"""

from __future__ import annotations

import time
from collections.abc import Sequence

from ..runtime.io import atomic_open
from . import fmt
from .files import write_json
from .plan import Plan
from .runner import Job, run_jobs
from .section import Context, Section
from .sections.braking import BrakingSection
from .sections.cycles import CyclesSection
from .sections.paper import PaperSection
from .sections.reference import ReferenceSection
from .sections.seeds import SeedsSection
from .sections.sumo import SumoSection
from .sections.uncertainty import UncertaintySection
from .summary import summary

# the report's sections in the order they are finished and read; the claims keep this order
SECTIONS: dict[str, Section] = {
    "paper": PaperSection(),
    "uncertainty": UncertaintySection(),
    "sumo": SumoSection(),
    "braking": BrakingSection(),
    "reference": ReferenceSection(),
    "cycles": CyclesSection(),
    "seeds": SeedsSection(),
}

# [ours] seconds of each job in a full run on the idle 2-core machine, one after the other in one
# process (benchmarks/reproduce_speed.py --per-job; "paper" is the sum of its four parts). Only
# the start order uses them: longest first keeps the workers evenly busy.
JOB_SECONDS: dict[str, float] = {
    "braking": 55.7,
    "paper": 36.5,
    "robust": 32.9,
    "uncertainty": 28.4,
    "seeds_cases": 27.8,
    "extra_controllers": 25.0,
    "sumo:sumo-krauss": 21.5,
    "seeds_regions:brake": 20.3,
    "seeds_regions:hdv-accel": 20.3,
    "sumo:sumo-idm": 20.3,
    # not measured idle: 81 s in a full run on a machine loaded about 9x (the other jobs ran 7-12x
    # their idle seconds there); its simulations alone took 9.4 CPU s
    "reference": 10.0,
    # not measured idle: twice "cycles" in the same loaded run (the extra seeds' 8 M2/M5 controllers)
    "cycles_seeds": 7.0,
    "cycles": 4.0,  # not on an idle machine: 1.7-2.3x sumo:native-fvd's time in the same loaded runs
    "sumo:native-idm": 3.8,
    "sumo:native-fvd": 1.9,
}

QUICK_NOTE = " (quick budget: tiny grids and short runs, not the paper setting)"


def jobs(sections: Sequence[Section] | None = None) -> list[Job[Plan]]:
    """Every section's jobs, longest first (measured, :data:`JOB_SECONDS`): the order they start."""
    out = [j for s in (sections if sections is not None else SECTIONS.values()) for j in s.jobs()]
    return sorted(out, key=lambda j: -JOB_SECONDS.get(j.name, 0.0))


def reproduce(
    plan: Plan, workers: int, *, retrain: bool, log: Sequence[str], t_start: float
) -> tuple[int, int, float]:
    """Every section of the report for ``plan`` into ``plan.out_dir``; returns (claims that hold,
    claims, seconds since ``t_start``)."""
    results = run_jobs(plan, workers, jobs())
    cfg = plan.config()
    ctx = Context(
        plan,
        cfg,
        {n: r for n, (r, _) in results.items()},
        {n: s for n, (_, s) in results.items()},
        plan.out_dir,
        retrain,
        log,
    )
    parts = {name: sec.finish(ctx) for name, sec in SECTIONS.items()}
    ctx.timings.update({n: s for n, (_, s) in results.items() if n != "paper"})
    ctx.timings["workers"] = workers
    ctx.timings["total"] = round(time.perf_counter() - t_start, 2)
    write_json(plan.out_dir / "claims.json", [c.to_json() for c in ctx.claims])
    write_json(plan.out_dir / "regions.json", ctx.regions)
    write_json(plan.out_dir / "cases.json", {**ctx.cases, "timings_s": ctx.timings})
    text = render(ctx, parts)
    with atomic_open(plan.out_dir / "report.md") as fh:
        fh.write(text)
    return sum(c.reproduced for c in ctx.claims), len(ctx.claims), ctx.timings["total"]


def render(ctx: Context, parts: dict[str, list[str]]) -> str:
    """``report.md``: the header, the summary, each section's part, the retraining log, the timings."""
    pc, plan = ctx.cfg.platoon, ctx.plan
    src = "retrained from scratch" if ctx.retrain else "shipped checkpoints"
    b = plan.cav_barrier
    L = [
        "# Reproduction of Zhou et al., Section IV\n",
        f"Controllers: {src}{QUICK_NOTE if plan.quick else ''}. Platoon n = {pc.n}, CAVs {list(pc.cavs)}, "
        f"{pc.steps} steps of {pc.dt} s. Wall time {ctx.timings['total']:.0f} s."
        + (f" M4/M5 rows: their variants with the {b} barrier (--cav-barrier)." if b and b != "paper" else "")
        + "\n",
        *summary(ctx.claims, SECTIONS),
    ]
    for part in parts.values():
        L += part
    if ctx.log:
        L += [fmt.heading("Retraining log"), *[f"- {x}" for x in ctx.log], ""]
    job_s = {k: v for k, v in ctx.timings.items() if k not in ("total", "workers")}
    L += [
        fmt.heading("Timings (s)"),
        f"Total {ctx.timings['total']} s with {ctx.timings.get('workers', 1)} worker process(es). Seconds of "
        "each job (with more than one worker the jobs run side by side, so they add up to more than "
        "the total):\n",
        ", ".join(f"{k}: {v}" for k, v in job_s.items()),
        "",
    ]
    return "\n".join(L) + "\n"
