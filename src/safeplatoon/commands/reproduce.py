"""``safeplatoon reproduce``: every experiment of the paper's Section IV in one command, and the
extensions beside it.

With the shipped checkpoints (default), or retraining the predictor and every trainable method
from scratch (``--retrain``), or on a tiny budget for tests (``--quick``), it runs the sections of
the report (:mod:`safeplatoon.report`: the paper's experiments, "Under uncertainty", "Under SUMO
drivers", "A braking-aware barrier", the seeds and extra controllers) and writes ``report.md``
(a one-screen summary of every claim first, then one part per section, figures embedded),
``claims.json``, ``table.csv``, ``regions.json``, ``cases.json`` and each section's files.
Everything is written into a staging folder beside ``--out`` and published as a whole at the end
(:func:`safeplatoon.runtime.io.staged_output`): an interrupted run leaves the earlier result or nothing.

The experiments run as independent jobs side by side on ``--workers`` local processes (Ray
tasks; default: this machine's cores), or one after the other in this process with
``--workers 1``: the numbers are the same either way (:mod:`safeplatoon.report.runner`). With
``--retrain`` the trainings run side by side the same way (each one byte-identical to
``safeplatoon train``). ``--cav-barrier braking`` makes the M4/M5 rows of the paper's tables the
braking variants.
"""

from __future__ import annotations

import time
from pathlib import Path

from ..config import Config, MAPPOConfig
from ..conformal import fit_predictor
from ..conformal.config import QUICK
from ..loop.controllers import CarFollowingController
from ..marl.mappo import TrainingDivergedError, train
from ..methods import BRAKING, PAPER_LEARNED, REGISTRY, SHIPPED, Method
from ..report.plan import METHODS, Plan
from ..report.reproduction import reproduce
from ..report.runner import default_workers, run_local
from ..runtime.io import check_staged_output, staged_output
from .exits import EXIT_DIVERGED, CommandError

__all__ = ["BRAKING", "METHODS", "PAPER_LEARNED", "RETRAINED", "reproduce_command", "retrain_all"]

# retrained by --retrain: M2-M5 and the registry's trainable variants (m4/m5-braking; m2/m5-robust,
# each with its own training mix, Method.training_config); not the unshipped any-layout ones
RETRAINED = SHIPPED
# [ours] --retrain --quick: the robust mix's event onsets span the first half of the quick budget's
# 30 s episodes (the mix's default onset range, 0-30 s, is for 100 s episodes)
QUICK_MIX_ONSET_FRACTION = 0.5


def _train_one(cfg: Config, mcfg: MAPPOConfig, method: Method, out: Path) -> Path:
    """One retraining (seed 0) into ``out``, with the method's barrier and mix: its policy file."""
    return train(method.training_config(cfg), mcfg, method, 0, out, progress=False)


def retrain_all(cfg: Config, work: Path, *, quick: bool, log: list[str], workers: int = 1) -> dict[str, Path]:
    """Retrain from scratch: the conformal predictor (CAVs driven by M1, the shipped recipe), then
    every trainable method of the registry (:data:`RETRAINED`: M2-M5, M4/M5-braking, M2/M5-robust)
    with it (seed 0; the paper's 450 episodes, or a tiny budget with ``quick``), ``workers``
    trainings at a time (:func:`~safeplatoon.report.runner.run_local`)."""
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
    done = run_local([(_train_one, (tcfg, mcfg, REGISTRY[m], work / m)) for m in RETRAINED], workers,
                     "retrain")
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
    """Every section, written into ``out_dir``; returns (claims reproduced, claims, seconds)."""
    t_start = time.perf_counter()
    plan = Plan(quick, out_dir, cav_barrier=cav_barrier)
    log: list[str] = []
    if retrain:
        work = out_dir / "retrain"
        paths = retrain_all(plan.config(), work, quick=quick, log=log, workers=workers)
        plan = Plan(quick, out_dir, {m: str(p) for m, p in paths.items()}, work / "predictor.pt",
                    {m: work / m / "log.csv" for m in paths}, cav_barrier)
    return reproduce(plan, workers, retrain=retrain, log=log, t_start=t_start)
