"""Coverage of a conformal bound on a controller's own fresh rollouts (paper Sec. III-C.2).

The split-conformal guarantee ``P(R <= C) >= 1 - eps`` holds for the behaviour the calibration
scores were drawn from. A learned CAV controller behind the M5 layer changes that behaviour (its
layer applies the predictor's own bound), so the coverage that matters is the one on fresh
rollouts of the deployed controller: :func:`own_coverage` runs them and scores every ``(step,
CAV)`` pair with :class:`~safeplatoon.conformal.coverage.CoverageProbe` (steps from an episode's
first collision on are not scored, as in the calibration data).

The Wilson interval (:func:`~safeplatoon.evaluation.statistics.wilson_interval`) treats the
pairs as independent draws; steps of one rollout are correlated, so ``rollout_sd`` (the spread
of the per-rollout coverage) is reported beside it.
"""

from __future__ import annotations

from typing import Any

import torch

from ..config import Config
from ..conformal import ConformalPredictor
from ..conformal.coverage import CoverageProbe
from ..loop.controllers import Controller
from ..loop.view import Layout
from .experiment import EpisodeSet, run_experiment
from .statistics import wilson_interval

# [ours] level of the coverage's Wilson interval (the project's intervals are 95 %)
COVERAGE_LEVEL = 0.95


def coverage_episodes(cfg: Config, *, envs: int, steps: int, seed: int) -> EpisodeSet:
    """``envs`` fresh rollouts of ``steps`` steps from seed ``seed`` under ``cfg``'s scenario and
    drivers (the scenario drawn by the simulator), on the native simulator."""
    return EpisodeSet(cfg.scenario, envs, from_simulator=True, seed=seed, steps=steps, backend="native")


def own_coverage(
    cfg: Config,
    controller: Controller,
    predictor: ConformalPredictor,
    *,
    envs: int,
    steps: int,
    seed: int,
    adaptive: bool = False,
    level: float = COVERAGE_LEVEL,
) -> dict[str, Any]:
    """Coverage of ``predictor``'s bound on ``envs`` fresh rollouts of ``steps`` steps of
    ``controller`` from ``seed`` under ``cfg``'s scenario and drivers (native simulator).

    Returns ``coverage = covered / n`` over the scored ``(step, CAV)`` pairs (``None`` when
    nothing was scored), ``covered``, ``n``, ``wilson`` (``[lo, hi]`` at ``level``), the spread
    over rollouts ``rollout_sd``, the mean bound, ``C`` and ``eps`` of the predictor, the
    rollouts that collided and the mean episode return of the controller on these rollouts."""

    def probe_of(ctrl: Controller, layout: Layout) -> CoverageProbe:
        return CoverageProbe(ctrl, predictor, layout, adaptive=adaptive)

    episodes = coverage_episodes(cfg, envs=envs, steps=steps, seed=seed)
    run = run_experiment(cfg, {"controller": controller}, episodes, probe_of)["controller"]
    probe = run.probe
    assert isinstance(probe, CoverageProbe)
    n, k = int(probe.scored.sum()), int(probe.covered.sum())
    per = probe.covered.to(torch.float64) / probe.scored.clamp_min(1).to(torch.float64)
    lo, hi = wilson_interval(k, n, level) if n else (None, None)
    return {
        "coverage": k / n if n else None,
        "covered": k,
        "n": n,
        "wilson": [lo, hi],
        "level": level,
        "rollout_sd": float(per.std()) if envs > 1 else 0.0,
        "rollouts": envs,
        "steps": steps,
        "seed": seed,
        "mean_bound": float(probe.bound_sum.sum()) / n if n else None,
        "threshold_C": float(predictor.threshold),
        "eps": float(predictor.eps),
        "adaptive": adaptive,
        "collided_rollouts": int(run.metrics["collision_any_vehicle"].sum()),
        "mean_return": float(run.metrics["episode_return"].to(torch.float64).mean()),
    }
