"""Randomized safety-critical episodes for several controllers (``safeplatoon stress``).

:func:`stress_test` draws ``stress.episodes`` episodes (:mod:`.stress_draws`) and runs every
controller on them through :func:`~.experiment.run_experiment`: natively in **one** batched
simulation of ``C`` blocks of the same ``N`` episodes, the simulator drawing the drivers, HDV
noise and V2V imperfections for one block and repeating them (``replicas = C``), so episode ``i``
meets exactly the same drivers, noise and disturbance under every controller and a controller
compared with itself gives identical rows.

Under ``backend: sumo`` (``--backend sumo``) each controller runs the same ``N`` episodes in a
run of its own (split across ``sumo.workers`` Ray tasks when above 1, one Ray session for all):
SUMO episode ``i`` depends only on ``(cfg, seed, i)`` (drivers, SUMO ``--seed``, V2V draws:
:mod:`safeplatoon.backends.sumo`), so episode ``i`` again meets the same drivers, driver
imperfection and disturbance under every controller. The coverage of a conformal bound is then
scored after the run from the recorded trajectory
(:meth:`~safeplatoon.conformal.coverage.CoverageProbe.score_recorded`: the same scores as the
native per-step probe, over the steps SUMO simulated).

The results and their summaries (``stress.json``, ``stress.csv``): :mod:`.stress_results`; the
statistics: :mod:`.statistics`; the figure: :func:`safeplatoon.plotting.draw_stress_summary`.
"""

from __future__ import annotations

import time
from collections.abc import Mapping

from ..config import Config, ConfigError
from ..conformal.coverage import coverage_probe
from ..loop.controllers import Controller
from .experiment import run_experiment
from .stress_draws import check_stress, draw_episodes, stress_episodes
from .stress_results import StressResult, StressRun


def stress_run_config(cfg: Config) -> Config:
    """``cfg`` as the stress episodes run it: ``platoon.steps = stress.steps``."""
    return cfg.model_copy(update={"platoon": cfg.platoon.model_copy(update={"steps": cfg.stress.steps})})


def stress_test(
    cfg: Config, controllers: Mapping[str, Controller], *, seed: int | None = None, progress: bool = True
) -> StressRun:
    """Run ``cfg.stress.episodes`` episodes of every controller (module docstring). ``seed``: of
    the episodes and the simulator (default ``stress.seed``, else the top-level ``seed``)."""
    check_stress(cfg)
    sc = cfg.stress
    seed = (sc.seed if sc.seed is not None else cfg.seed) if seed is None else seed
    if not controllers:
        raise ConfigError("field 'controllers': at least one controller")
    draws = draw_episodes(cfg, sc.episodes, seed)
    t0 = time.perf_counter()
    episodes = stress_episodes(cfg, draws, seed, progress=progress)
    runs = run_experiment(cfg, controllers, episodes, coverage_probe)
    wall = time.perf_counter() - t0
    return StressRun(draws, {n: StressResult.of(r) for n, r in runs.items()}, sc.steps, wall)
