"""The experiments of ``safeplatoon reproduce`` as independent jobs, run side by side.

Each job is a module-level function of a :class:`Plan` (picklable: paths and flags only) that
builds its own controllers from the policy files, runs its experiments, writes its figures into
the staging folder and returns plain results. No job reads another's results, so they can run
in any order and on any worker: :func:`run_jobs` runs them as Ray tasks over ``workers`` local
processes (:func:`safeplatoon.distributed.map_tasks`, longest first) or, with ``workers = 1``, one
after the other in this process. Either way every number is the same (each job's runs are the
calls the serial reproduction made, with the same controllers' files and the same batches); the
command (:mod:`.reproduce`) assembles the claims, tables and report from the results.

Jobs (seconds of each on the idle 2-core machine, full run, in :data:`JOB_SECONDS`):

============================  =======================================================================
``paper``                     case studies (Figs. 4-6, animations), regions (Fig. 3), Table I, Figs. 2/7
``braking``                   the braking-aware barrier's runs (:func:`~..evaluation.braking.braking_runs`)
``uncertainty``               "Under uncertainty" (stress runs and coverage per driver population)
``sumo:<setting>``            "Under SUMO drivers", one job per driver setting
``extra_controllers``         the CTH-ACC baseline and the robust-mix policies: case studies, regions,
                              Table I
``robust``                    the robust-mix table (unseen training episodes, sines outside the mix)
``seeds_cases``               every shipped extra seed: case studies and Table I
``seeds_regions:<scenario>``  every shipped extra seed: the M2/M5 regions of one scenario
============================  =======================================================================
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from ..config import Config, build_config
from ..controllers import Controller
from ..distributed import TaskError, map_tasks, ray_session  # Ray itself loads only when a session starts
from ..evaluation.braking import braking_runs
from ..evaluation.case_studies import animate_case, plot_case, plot_positions, run_case, sine_table
from ..evaluation.controllers import check_checkpoint, make_controller
from ..evaluation.figures import conformal_figure, training_figure, training_summary
from ..evaluation.regions import DEFAULT_RANGES, plot_regions, safety_regions
from ..evaluation.robustness import sine_grid_many, summarise, unseen_training_many
from ..evaluation.seeds import seed_case_runs, seed_region_areas, shipped_seeds
from ..evaluation.stress import plot_stress_summary
from ..evaluation.sumo_drivers import QUICK_EVAL, SETTINGS, SumoEvalConfig, sumo_setting_or_none
from ..evaluation.uncertainty import under_uncertainty
from ..marl.policy import shipped_log_path, shipped_policy_path
from ..methods import BARRIER_VARIANTS, BENCHMARK, LINEAR, LINEAR_VARIANTS, REGISTRY
from ..progress import progress_bar

METHODS = BENCHMARK  # M1-M5, the rows of every table
LEARNED = tuple(m for m in METHODS if REGISTRY[m].learned)  # M2-M5
# the variants of section "A braking-aware barrier" (m4-braking, m5-braking)
BRAKING = tuple(v for (_, b), v in BARRIER_VARIANTS.items() if b == "braking")
ROBUST = ("m2-robust", "m5-robust")
SCENARIOS = ("brake", "hdv-accel")
# Sines of the robust table: A in {2, 3.5} m/s^2 x T in {10, 20} s, both readings. The mix draws
# A in [0.5, 3], T in [5, 15] (train_mix defaults) and holds out (2, 10): every cell is unseen,
# three of the four lie outside the mix's ranges.
OUTSIDE_SINES: tuple[tuple[float, ...], tuple[float, ...]] = ((2.0, 3.5), (10.0, 20.0))


@dataclass(frozen=True)
class Plan:
    """What every job needs, picklable: the budget (``quick``), the staging folder ``out_dir``,
    the policy file of each retrained method (``checkpoints``; empty: the shipped ones), the
    retrained predictor (``predictor_file``, Fig. 2; ``None``: the shipped one), the training logs
    of Fig. 7 and of the braking section, and ``--cav-barrier``."""

    quick: bool
    out_dir: Path
    checkpoints: dict[str, str] = field(default_factory=dict)
    predictor_file: Path | None = None
    logs: dict[str, Path] = field(default_factory=dict)
    cav_barrier: str | None = None

    @property
    def retrain(self) -> bool:
        return bool(self.checkpoints)

    @property
    def steps(self) -> int:
        return 300 if self.quick else 1000

    @property
    def grid(self) -> int:
        return 4 if self.quick else 25

    @property
    def fig_dir(self) -> Path:
        return self.out_dir / "figures"

    def config(self) -> Config:
        return build_config({"platoon": {"steps": self.steps}})

    def focus(self, cfg: Config) -> tuple[int, int]:
        """Focus vehicles of scenarios 1 (the first CAV) and 2 (the disturbed HDV)."""
        return min(cfg.platoon.cavs), int(cfg.scenario.vehicle or 5)

    def grids(self) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
        """``(magnitudes, durations)`` of the region grid of each scenario."""
        out = {}
        for scen in SCENARIOS:
            (mlo, mhi), (dlo, dhi) = DEFAULT_RANGES[scen]
            out[scen] = (torch.linspace(mlo, mhi, self.grid, dtype=torch.float64),
                         torch.linspace(dlo, dhi, self.grid, dtype=torch.float64))
        return out

    def controller(self, name: str, cfg: Config) -> Controller:
        path = self.checkpoints.get(name)
        return make_controller(name, cfg, check_checkpoint(path) if path is not None else None)

    def row_ids(self) -> dict[str, str]:
        """The registry id behind each M1-M5 row: with ``--cav-barrier`` a method's registered
        variant with that barrier (m4 -> m4-braking) where one exists."""
        b = self.cav_barrier
        return {m: BARRIER_VARIANTS.get((m, b), m) if b else m for m in METHODS}

    def benchmark_rows(self, cfg: Config) -> dict[str, Controller]:
        """The controllers of the M1-M5 rows (:meth:`row_ids`)."""
        return {m: self.controller(i, cfg) for m, i in self.row_ids().items()}

    def training_logs(self) -> dict[str, Path]:
        """Logs of M2-M5 (Fig. 7, the convergence claims)."""
        return self._logs(LEARNED)

    def braking_logs(self) -> dict[str, Path]:
        """Logs of the braking variants (their convergence claim)."""
        return self._logs(BRAKING)

    def _logs(self, methods: tuple[str, ...]) -> dict[str, Path]:
        return {m: self.logs[m] if self.retrain else shipped_log_path(m) for m in methods}


def _lap(times: dict[str, float], name: str, t0: float) -> float:
    times[name] = round(time.perf_counter() - t0, 2)
    return time.perf_counter()


def job_paper(plan: Plan) -> dict[str, Any]:
    """Figs. 4-6 and the animations, the regions of M1-M5 (Fig. 3), Table I, Figs. 2 and 7."""
    cfg, fig_dir = plan.config(), plan.fig_dir
    ctrls = plan.benchmark_rows(cfg)
    times: dict[str, float] = {}
    t0 = time.perf_counter()
    first, sc2 = plan.focus(cfg)
    case1 = run_case(cfg, "brake", {m: ctrls[m] for m in ("m1", "m2", "m5")}, focus=first)
    case2 = run_case(cfg, "hdv-accel", dict(ctrls), focus=sc2)
    figs = plot_case(case1, cfg, fig_dir, "fig4a5a_scenario1")
    figs += plot_case(case2, cfg, fig_dir, "fig4b5b_scenario2")
    figs.append(plot_positions(case2, cfg, ["m5", "m3"], fig_dir / "fig6_positions.png"))
    for k, case in ((1, case1), (2, case2)):  # one animated GIF per case study (quick: fewer frames)
        stride = 10 if plan.quick else None
        figs.append(animate_case(case, cfg, fig_dir / f"anim_scenario{k}.gif", stride=stride))
    c1 = {m: case1.metrics(m) for m in case1.names}
    c2 = {m: case2.metrics(m) for m in case2.names}
    t0 = _lap(times, "case_studies", t0)
    regions_json: dict[str, Any] = {}
    areas: dict[str, dict[str, float]] = {}
    for scen, (mags, durs) in plan.grids().items():
        regs = safety_regions(cfg, dict(ctrls), scen, mags, durs)
        regions_json[scen] = {m: r.to_json() for m, r in regs.items()}
        areas[scen] = {m: r.area for m, r in regs.items()}
        two = {m: regs[m] for m in ("m2", "m5")}
        figs.append(plot_regions(two, scen, fig_dir / f"fig3_regions_{scen}.png"))
        figs.append(plot_regions(regs, scen, fig_dir / f"regions_all_{scen}.png"))
    t0 = _lap(times, "regions", t0)
    table = sine_table(cfg, dict(ctrls))
    t0 = _lap(times, "sine_table", t0)
    fig2, coverage = conformal_figure(cfg, fig_dir / "fig2_conformal.png", plan.predictor_file,
                                      quick=plan.quick)
    logs = plan.training_logs()
    fig7 = training_figure(logs, fig_dir / "fig7_training.png")
    training = training_summary(logs)
    _lap(times, "figures_2_7", t0)
    return {"c1": c1, "c2": c2, "regions": regions_json, "areas": areas, "table": table, "fig2": fig2,
            "fig7": fig7, "coverage": coverage, "training": training, "times": times}


def job_braking(plan: Plan) -> Any:
    """The braking-aware barrier's runs (M4/M5 and their braking variants)."""
    cfg = plan.config()
    ctrls = {m: plan.controller(m, cfg) for m in (*METHODS, *BRAKING)}
    return braking_runs(cfg, ctrls, plan.grid, plan.fig_dir)


def job_uncertainty(plan: Plan) -> dict[str, Any]:
    """"Under uncertainty" (issue 11; shipped policies and predictors) with its stress figures."""
    unc = under_uncertainty(build_config({}), quick=plan.quick)
    for pop, u in unc.items():
        plot_stress_summary(u["stress"], f"stress ({pop} drivers, N = {u['episodes']})",
                            plan.fig_dir / f"stress_{pop}.png")
    return unc


def job_sumo(plan: Plan, setting: str) -> Any:
    """One driver setting of "Under SUMO drivers" (``None`` without libsumo). In this job the SUMO
    batches run in its own process (``workers = 1``): the jobs already share the cores."""
    ev = QUICK_EVAL if plan.quick else SumoEvalConfig(workers=1)
    return sumo_setting_or_none(build_config(), ev, setting)


def _robust_ids(plan: Plan) -> list[str]:
    """The robust-mix policies there are: retrained (``--retrain``) or shipped."""
    return [m for m in ROBUST if m in plan.checkpoints or shipped_policy_path(m).is_file()]


def extra_controllers(plan: Plan, cfg: Config) -> dict[str, Controller]:
    """The CTH-ACC baseline alone and behind each layer; the robust-mix policies there are."""
    ids = [LINEAR.id, *(v.id for v in LINEAR_VARIANTS), *_robust_ids(plan)]
    return {m: plan.controller(m, cfg) for m in ids}


def job_extra_controllers(plan: Plan) -> dict[str, Any]:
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
    return {"case1": {n: e1.metrics(n) for n in e1.names}, "case2": {n: e2.metrics(n) for n in e2.names},
            "names": list(e1.names), "areas": areas, "table": sine_table(cfg, extra), "figures": figs}


def job_robust(plan: Plan) -> dict[str, Any]:
    """The robust-mix table: M1, the CTH-ACC baseline, M2, M5 and their robust-mix versions on the
    unseen training-disturbance episodes and on the sines of :data:`OUTSIDE_SINES`."""
    cfg = plan.config()
    rows = plan.row_ids()  # M1, M2, M5 as their rows (--cav-barrier); only the controllers used
    names = ["m1", LINEAR.id, "m2", "m5", *_robust_ids(plan)]
    ctrls = {n: plan.controller(rows.get(n, n), cfg) for n in names}
    seeds = range(1001, 1003) if plan.quick else range(1001, 1011)
    unseen = unseen_training_many(cfg, ctrls, seeds=seeds)
    sines = sine_grid_many(cfg, ctrls, *OUTSIDE_SINES)
    return {n: {"unseen": summarise(unseen[n]), "sine": sines[n]} for n in ctrls}


def _seeds(plan: Plan) -> dict[int, Any]:
    return {} if plan.retrain else shipped_seeds()


def job_seeds_cases(plan: Plan) -> dict[str, Any] | None:
    """Case studies and Table I of every shipped extra seed (``None``: none shipped, or retrained)."""
    seeds = _seeds(plan)
    if not seeds:
        return None
    cfg = plan.config()
    return seed_case_runs(cfg, seeds, plan.focus(cfg))


def job_seeds_regions(plan: Plan, scenario: str) -> dict[str, float] | None:
    """The M2/M5 region areas of one scenario for every shipped extra seed (``None``: none)."""
    seeds = _seeds(plan)
    if not seeds:
        return None
    mags, durs = plan.grids()[scenario]
    return seed_region_areas(plan.config(), seeds, scenario, mags, durs)


@dataclass(frozen=True)
class Job:
    """One job: its ``name`` (the key of its result and of its timing), the function and the
    arguments after the plan."""

    name: str
    fn: Callable[..., Any]
    args: tuple[Any, ...] = ()


def jobs() -> list[Job]:
    """Every job, longest first (measured, :data:`JOB_SECONDS`): the order :func:`run_jobs` starts them."""
    out = [Job("paper", job_paper), Job("braking", job_braking), Job("uncertainty", job_uncertainty),
           *(Job(f"sumo:{s}", job_sumo, (s,)) for s in SETTINGS),
           Job("extra_controllers", job_extra_controllers), Job("robust", job_robust),
           Job("seeds_cases", job_seeds_cases),
           *(Job(f"seeds_regions:{s}", job_seeds_regions, (s,)) for s in SCENARIOS)]
    return sorted(out, key=lambda j: -JOB_SECONDS.get(j.name, 0.0))


# [ours] seconds of each job in a full run on the idle 2-core machine, one after the other in one
# process (benchmarks/reproduce_speed.py --per-job, 2026-12-15; "paper" is the sum of its four
# parts). Only the start order uses them: longest first keeps the workers evenly busy.
JOB_SECONDS: dict[str, float] = {
    "braking": 55.7, "paper": 36.5, "robust": 32.9, "uncertainty": 28.4, "seeds_cases": 27.8,
    "extra_controllers": 25.0, "sumo:sumo-krauss": 21.5, "seeds_regions:brake": 20.3,
    "seeds_regions:hdv-accel": 20.3, "sumo:sumo-idm": 20.3, "sumo:native-idm": 3.8, "sumo:native-fvd": 1.9,
}


def _timed(fn: Callable[..., Any], *args: Any) -> tuple[Any, float]:
    """``fn(*args)`` and its seconds, wherever it runs."""
    t0 = time.perf_counter()
    res = fn(*args)
    return res, round(time.perf_counter() - t0, 2)


def default_workers() -> int:
    """This machine's cores (at least 1)."""
    return max(1, os.cpu_count() or 1)


def run_local(calls: list[tuple[Callable[..., Any], tuple[Any, ...]]], workers: int,
              desc: str) -> list[tuple[Any, float]]:
    """``[(fn(*args), seconds) for fn, args in calls]``: with ``workers > 1`` each call a Ray task
    on a local Ray of ``min(workers, calls)`` CPUs, otherwise in this process, in order (a bar
    ``desc`` over the calls). A call's own error is raised as itself (one line for a
    :class:`~safeplatoon.config.ConfigError`), not in Ray's wrapper. Serves :func:`run_jobs` and
    the trainings of ``reproduce --retrain``."""
    if workers <= 1 or len(calls) <= 1:
        out = []
        bar = progress_bar(len(calls), desc, unit="task")
        try:
            for fn, args in calls:
                out.append(_timed(fn, *args))
                bar.update()
        finally:
            bar.close()
        return out
    try:
        with ray_session(num_cpus=min(workers, len(calls))):
            res = map_tasks(_timed, [(fn, *args) for fn, args in calls], desc=desc)
    except TaskError as exc:
        raise exc.cause from None
    return res  # type: ignore[return-value]


def run_jobs(plan: Plan, workers: int, todo: list[Job] | None = None) -> dict[str, tuple[Any, float]]:
    """``{job name: (result, seconds)}`` of every job (:func:`run_local`: Ray tasks with
    ``workers > 1``, otherwise in this process, in order)."""
    todo = jobs() if todo is None else todo
    res = run_local([(j.fn, (plan, *j.args)) for j in todo], workers, "reproduce")
    return {j.name: r for j, r in zip(todo, res, strict=True)}
