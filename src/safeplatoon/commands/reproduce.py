"""``safeplatoon reproduce``: every experiment of the paper's Section IV in one command.

With the shipped checkpoints (default), or retraining the predictor and M2-M5 from scratch
(``--retrain``), or on a tiny budget for tests (``--quick``), it runs

- the case studies of scenario 1 (M1, M2, M5) and scenario 2 (M1-M5): ``h`` and spacing over
  time (Figs. 4, 5) and the relative positions of all vehicles under M5 and M3 (Fig. 6);
- the safety-guaranteed regions of both scenarios for M1-M5 with the M5/M2 area ratio (Fig. 3);
- the sine-disturbance table (Table I);
- the conformal figure (Fig. 2) and the training curves (Fig. 7);
- "Under uncertainty" (issue 11): stress runs of M3, M4, M5 and the E_con ablation for the
  driver populations paper, noisy, heterogeneous and holdout, each population's coverage and a
  computed verdict on "conformal prediction improves safety"
  (:mod:`safeplatoon.evaluation.uncertainty`; shipped policies and predictors);

and writes ``report.md`` (figures embedded, every table beside the paper's values),
``table.csv``, ``regions.json`` and ``claims.json`` (each claim with the measured numbers and
``reproduced: true/false``). Everything is written into a staging folder beside ``--out`` and
published as a whole at the end (:func:`safeplatoon.io.staged_output`): an interrupted run leaves
the earlier result or nothing.

Beyond the paper (issue 12), section "A braking-aware barrier" evaluates M4/M5 trained with the
braking-aware CAV barrier beside the paper-barrier M4/M5 (:mod:`safeplatoon.evaluation.braking`):
its claims are appended to ``claims.json``, its regions join ``regions.json`` (keys
``m4-braking``, ``m5-braking``), its sine rows go to ``table_braking.csv`` and its case numbers to
``cases.json`` (key ``braking``); the paper's entries stay as they are. ``--cav-barrier braking``
makes the M4/M5 rows of the paper's tables those variants.

The experiments run as independent jobs (:mod:`.reproduce_jobs`) side by side on ``--workers``
local processes (Ray tasks; default: this machine's cores), or one after the other in this
process with ``--workers 1``: the numbers are the same either way. With ``--retrain`` the
trainings run side by side the same way (each one byte-identical to ``safeplatoon train``).
This module assembles the claims, tables and files from the jobs' results; the report's text is
:mod:`.reproduce_report`.
"""

from __future__ import annotations

import csv
import time
from pathlib import Path
from typing import Any

from ..config import Config, MAPPOConfig
from ..conformal import fit_predictor
from ..conformal.config import QUICK
from ..controllers import CarFollowingController
from ..evaluation.braking import braking_finish
from ..evaluation.claims import Evidence, check_claims
from ..evaluation.sumo_drivers import QUICK_EVAL, SETTINGS, SumoEvalConfig, sumo_markdown, sumo_section
from ..io import atomic_open, check_staged_output, staged_output, write_json
from ..marl.mappo import TrainingDivergedError, train
from ..methods import REGISTRY, TRAINABLE, get_method
from .exits import EXIT_DIVERGED, CommandError
from .reproduce_extra import extra_finish
from .reproduce_jobs import BRAKING, LEARNED, METHODS, SCENARIOS, Plan, default_workers, run_jobs, run_local
from .reproduce_report import report

__all__ = ["BRAKING", "LEARNED", "METHODS", "RETRAINED", "reproduce_command", "retrain_all"]

# retrained by --retrain: M2-M5 and the registry's trainable variants (m4/m5-braking; m2/m5-robust,
# each with its own training mix, Method.training_config)
RETRAINED = TRAINABLE
# [ours] --retrain --quick: the robust mix's event onsets span the first half of the quick budget's
# 30 s episodes (the mix's default onset range, 0-30 s, is for 100 s episodes)
QUICK_MIX_ONSET_FRACTION = 0.5


def _train_one(cfg: Config, mcfg: MAPPOConfig, method: str, out: Path) -> Path:
    """One retraining (seed 0) into ``out``, with the method's barrier and mix: its policy file."""
    return train(get_method(method).training_config(cfg), mcfg, method, 0, out, progress=False)


def retrain_all(cfg: Config, work: Path, *, quick: bool, log: list[str], workers: int = 1) -> dict[str, Path]:
    """Retrain from scratch: the conformal predictor (CAVs driven by M1, the shipped recipe), then
    every trainable method of the registry (:data:`RETRAINED`: M2-M5, M4/M5-braking, M2/M5-robust)
    with it (seed 0; the paper's 450 episodes, or a tiny budget with ``quick``), ``workers``
    trainings at a time (:func:`~.reproduce_jobs.run_local`)."""
    t0 = time.perf_counter()
    ccfg = cfg.conformal.model_validate({**cfg.conformal.model_dump(), **QUICK}) if quick else cfg.conformal
    res = fit_predictor(cfg, CarFollowingController(cfg.platoon), ccfg)
    pfile = work / "predictor.pt"
    res.predictor.save(pfile)
    log.append(
        f"predictor: C = {res.predictor.threshold:.4g} (eps {res.predictor.eps}) in "
        f"{time.perf_counter() - t0:.0f} s -> {pfile.relative_to(work.parent)}"
    )
    tcfg = cfg.model_copy(update={"mappo": cfg.mappo.model_copy(update={"predictor_file": str(pfile)})})
    if quick:  # the robust mix's events must start within the quick budget's shorter episodes
        onset = (0.0, QUICK_MIX_ONSET_FRACTION * cfg.platoon.steps * cfg.platoon.dt)
        tcfg = tcfg.model_copy(update={"train_mix": tcfg.train_mix.model_copy(update={"onset": onset})})
    mcfg = tcfg.mappo.model_copy(update={"tensorboard": False, **({"episodes": 7} if quick else {})})
    done = run_local([(_train_one, (tcfg, mcfg, m, work / m)) for m in RETRAINED], workers, "retrain")
    paths = {}
    for m, (path, seconds) in zip(RETRAINED, done, strict=True):
        paths[m] = path
        rel = path.relative_to(work.parent)
        log.append(f"{m}: {mcfg.episodes} episodes, seed 0, {seconds:.0f} s -> {rel}")
    return paths


def reproduce_command(
    *, out: str, quick: bool, retrain: bool = False, cav_barrier: str | None = None,
    workers: int | None = None,
) -> None:
    """Validate ``out`` (the raw string: ``""`` is refused), then run everything into a staging
    folder that is published as ``out`` at the end. ``workers``: processes the jobs (and the
    trainings of ``retrain``) run on; ``None``: this machine's cores."""
    check_staged_output(out)
    if workers is not None and workers < 1:
        raise CommandError(f"field 'workers': got {workers}; allowed: a positive integer")
    n = default_workers() if workers is None else workers
    try:
        with staged_output(out) as stage:
            n_ok, n_claims, total = _reproduce(stage, quick=quick, retrain=retrain, cav_barrier=cav_barrier,
                                               workers=n)
    except TrainingDivergedError as exc:
        raise CommandError(str(exc), EXIT_DIVERGED) from None
    print(f"{n_ok}/{n_claims} claims reproduced; report: {Path(out) / 'report.md'} ({total:.0f} s)")


def _reproduce(
    out_dir: Path, *, quick: bool, retrain: bool, cav_barrier: str | None, workers: int = 1,
) -> tuple[int, int, float]:
    """Every experiment, written into ``out_dir``; returns (claims reproduced, claims, seconds)."""
    t_start = time.perf_counter()
    plan = Plan(quick, out_dir, cav_barrier=cav_barrier)
    cfg = plan.config()
    log: list[str] = []
    if retrain:
        work = out_dir / "retrain"
        paths = retrain_all(cfg, work, quick=quick, log=log, workers=workers)
        plan = Plan(quick, out_dir, {m: str(p) for m, p in paths.items()}, work / "predictor.pt",
                    {m: work / m / "log.csv" for m in paths}, cav_barrier)
    results = run_jobs(plan, workers)
    res = {name: r for name, (r, _) in results.items()}
    paper = res["paper"]
    timings: dict[str, Any] = {**paper["times"], **{n: s for n, (_, s) in results.items() if n != "paper"}}
    c1, c2, areas, table = paper["c1"], paper["c2"], paper["areas"], paper["table"]
    training = paper["training"]
    regions_json = paper["regions"]
    fig_dir = plan.fig_dir
    # ---- the braking-aware barrier beside the paper's (issue 12): its figures and claims read the
    # paper's regions, so it is finished here
    brk = braking_finish(cfg, res["braking"], regions_json, plan.grid, fig_dir, plan.braking_logs())
    for scen, regs in brk.regions.items():
        regions_json[scen].update(regs)
    unc = res["uncertainty"]
    # ---- under SUMO drivers (issue 14; skipped with a note without libsumo)
    settings = {s: res[f"sumo:{s}"] for s in SETTINGS}
    sumo = None
    if all(d is not None for d in settings.values()):
        seconds = sum(results[f"sumo:{s}"][1] for s in SETTINGS)
        sumo = sumo_section(settings, QUICK_EVAL if quick else SumoEvalConfig(workers=1), seconds)
        write_json(out_dir / "sumo.json", sumo.to_json())
    claims = check_claims(c1, c2, areas, table, training, sumo=sumo.evidence if sumo is not None else None,
                          uncertainty=unc) + brk.claims
    # ---- every shipped seed, the extra controllers, the robust-mix table (issue 13)
    seed_areas = {s: res[f"seeds_regions:{s}"] for s in SCENARIOS}
    claims, extra_lines = extra_finish(
        Evidence(c1, c2, areas, table, training), claims, res["extra_controllers"], res["robust"],
        res["seeds_cases"], None if any(a is None for a in seed_areas.values()) else seed_areas, out_dir)
    write_json(out_dir / "claims.json", claims)
    write_json(out_dir / "regions.json", regions_json)
    write_json(out_dir / "uncertainty.json", unc)
    with atomic_open(out_dir / "table.csv") as fh:
        w = csv.writer(fh)
        w.writerow(["method", "avg_time_headway", "aave"])
        for m in METHODS:
            w.writerow([m, f"{table[m]['avg_time_headway']:.6f}", f"{table[m]['aave']:.6f}"])
    with atomic_open(out_dir / "table_braking.csv") as fh:  # Table I, the paper barrier's M4/M5 beside
        w = csv.writer(fh)
        w.writerow(["method", "cav_barrier", "avg_time_headway", "aave"])
        for m, row in brk.table.items():
            w.writerow([m, REGISTRY[m].cav_barrier, f"{row['avg_time_headway']:.6f}", f"{row['aave']:.6f}"])
    timings["workers"] = workers
    timings["total"] = round(time.perf_counter() - t_start, 2)
    cases = {f"scenario{k}": {m: v.to_json() for m, v in c.items()} for k, c in ((1, c1), (2, c2))}
    write_json(out_dir / "cases.json", {**cases, "braking": brk.cases, "timings_s": timings})
    text = report(
        cfg, c1, c2, areas, table, claims, out_dir, fig_dir, paper["fig2"], paper["fig7"], paper["coverage"],
        timings, unc, retrain=retrain, quick=quick, grid=plan.grid, log=log,
        extra=[*brk.lines, *extra_lines], cav_barrier=cav_barrier,
    )
    text += "\n".join(sumo_markdown(sumo, c1, c2, plan.steps)) + "\n"
    with atomic_open(out_dir / "report.md") as fh:
        fh.write(text)
    return sum(c["reproduced"] for c in claims), len(claims), timings["total"]
