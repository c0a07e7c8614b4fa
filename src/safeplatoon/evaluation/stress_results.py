"""What a stress run produced: per-episode outcomes per controller and their summaries.

Per controller (:class:`StressResult`, :meth:`StressResult.summary`, the ``stress.json`` record):

- ``collision``: some vehicle at or behind the first CAV has ``s <= 0`` (paper Definition 2);
- ``violation``: some vehicle at or behind the first CAV has ``h = s - tau v < 0`` at some step,
  up to the rounding tolerance :data:`~safeplatoon.evaluation.claims.H_TOL` (``h < -1e-9 m``);
- ``relaxed``: the layer relaxed some CAV constraint at some step (``relaxed_steps > 0``);
- rates with Wilson intervals (:func:`~.statistics.wilson_interval`), the mean time headway,
  AAVE and fuel rate (mL/s per vehicle behind the head, :func:`~safeplatoon.loop.metrics.fuel_rate`)
  with seeded percentile-bootstrap intervals (:func:`~.statistics.bootstrap_ci`);
- for a controller that applies a conformal bound (coop-cp): ``threshold_C`` and ``coverage``,
  the fraction of (step, CAV) pairs whose true neighbour accelerations all lie within ``C`` of
  the prediction (:mod:`safeplatoon.conformal.coverage`), over the steps before any collision of
  that episode.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from ..config import StressConfig
from ..conformal.coverage import CoverageProbe
from ..platoon.population import derive_seed
from .claims import H_TOL
from .experiment import ControllerRun
from .statistics import bootstrap_ci, wilson_interval
from .stress_draws import KIND_NAMES, StressDraws

CSV_COLUMNS = (
    "episode", "controller", "scenario", "vehicle", "magnitude", "duration", "onset", "collision",
    "violation", "relaxed_steps", "min_h", "min_spacing", "avg_time_headway", "aave",
    "covered_steps", "scored_steps", "fuel_rate",
)


@dataclass
class StressResult:
    """Per-episode outcomes of one controller (each ``(N,)``) and its bound, if any."""

    name: str
    collision: Tensor
    violation: Tensor
    relaxed_steps: Tensor
    min_h: Tensor
    min_spacing: Tensor
    avg_time_headway: Tensor
    aave: Tensor
    threshold_C: float | None = None
    covered: Tensor | None = None
    scored: Tensor | None = None
    fuel_rate: Tensor | None = None

    @classmethod
    def of(cls, run: ControllerRun) -> StressResult:
        """One controller's result from its :class:`~.experiment.ControllerRun` (with the
        :class:`~safeplatoon.conformal.coverage.CoverageProbe` of its bound, if any)."""
        met, probe = run.metrics, run.probe
        cov = probe if isinstance(probe, CoverageProbe) else None
        return cls(
            run.name,
            met["collision"].clone(),
            (met["min_h"] < -H_TOL).clone(),
            run.stat("relaxed_steps").to(torch.long).clone(),
            met["min_h"].clone(),
            met["min_spacing"].clone(),
            met["avg_time_headway"].clone(),
            met["aave"].clone(),
            threshold_C=None if cov is None else float(cov.pred.threshold),
            covered=None if cov is None else cov.covered.clone(),
            scored=None if cov is None else cov.scored.clone(),
            fuel_rate=met["fuel_rate"].clone() if "fuel_rate" in met else None,
        )

    @property
    def episodes(self) -> int:
        return int(self.collision.numel())

    def summary(self, level: float = 0.95, resamples: int = 1000, seed: int = 0) -> dict[str, Any]:
        """The ``stress.json`` record (module docstring)."""
        N = self.episodes
        out: dict[str, Any] = {"episodes": N}
        for key, ev in (("collision", self.collision), ("violation", self.violation),
                        ("relaxed", self.relaxed_steps > 0)):
            k = int(ev.sum())
            out[f"{key}_rate"] = k / N
            out[f"{key}_ci"] = list(wilson_interval(k, N, level))
        means = [("avg_time_headway", self.avg_time_headway), ("aave", self.aave)]
        if self.fuel_rate is not None:
            means.append(("fuel_rate", self.fuel_rate))
        for key, x in means:
            out[key] = float(x.mean())
            bseed = derive_seed(seed, f"bootstrap:{key}")
            out[f"{key}_ci"] = list(bootstrap_ci(x, level, resamples, seed=bseed))
        out["min_h_mean"] = float(self.min_h.mean())
        if self.threshold_C is not None and self.covered is not None and self.scored is not None:
            n = int(self.scored.sum())
            out["threshold_C"] = self.threshold_C
            out["coverage"] = int(self.covered.sum()) / n if n else None
            out["coverage_n"] = n
        return out


@dataclass
class StressRun:
    """Everything one stress run produced: the episodes and one result per controller."""

    episodes: StressDraws
    results: dict[str, StressResult]
    steps: int
    seconds: float = 0.0

    def to_json(self, sc: StressConfig, seed: int) -> dict[str, Any]:
        return {n: r.summary(sc.confidence, sc.bootstrap, seed) for n, r in self.results.items()}

    def rows(self) -> list[list[Any]]:
        """``stress.csv``: one row per episode and controller (:data:`CSV_COLUMNS`)."""
        ep = self.episodes
        kinds = [KIND_NAMES[int(k)] for k in ep.kind]
        rows: list[list[Any]] = []
        for name, r in self.results.items():
            cov = r.covered.tolist() if r.covered is not None else None
            fuel = r.fuel_rate.tolist() if r.fuel_rate is not None else None
            sco = r.scored.tolist() if r.scored is not None else None
            cols = [r.collision.tolist(), r.violation.tolist(), r.relaxed_steps.tolist(), r.min_h.tolist(),
                    r.min_spacing.tolist(), r.avg_time_headway.tolist(), r.aave.tolist()]
            for i in range(ep.N):
                rows.append([
                    i, name, kinds[i], int(ep.vehicle[i]), f"{float(ep.magnitude[i]):.6f}",
                    f"{float(ep.duration[i]):.6f}", f"{float(ep.onset[i]):.6f}",
                    int(cols[0][i]), int(cols[1][i]), int(cols[2][i]), f"{cols[3][i]:.6f}",
                    f"{cols[4][i]:.6f}", f"{cols[5][i]:.6f}", f"{cols[6][i]:.6f}",
                    "" if cov is None else cov[i], "" if sco is None else sco[i],
                    "" if fuel is None else f"{fuel[i]:.6f}",
                ])
        return rows
