"""Safety-guaranteed regions (paper Fig. 3; SPEC section 3).

Over a grid of disturbance magnitude x duration, a cell is *safe* for a controller when no
vehicle at or behind the first CAV collides during the run (system-level safety, paper
Definition 2). Every cell of every controller is simulated in **one** batched run
(:func:`~.experiment.run_experiment` of :func:`region_episodes`): the batch is
``controllers x magnitudes x durations`` platoons, each with its own scenario parameters.

Area: grid points are ``linspace(lo, hi, N)`` on each axis; each point stands for a cell of
``d_mag x d_dur`` with ``d = (hi - lo) / (N - 1)``, so ``area = (#safe points) d_mag d_dur``
in m/s^2 x s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from ..config import REGION_SCENARIOS, Config, ConfigError
from ..loop.controllers import Controller
from ..plotting import SafeSet, draw_regions
from .experiment import EpisodeSet, run_experiment

# Default grids [ours]. Brake reaches -8 m/s^2 for 8 s because car-following CAVs survive even
# that (SPEC section 6); hdv-accel spans SPEC's 0.5-4 m/s^2 x 1-8 s.
DEFAULT_RANGES: dict[str, tuple[tuple[float, float], tuple[float, float]]] = {
    "brake": ((1.0, 8.0), (1.0, 8.0)),
    "hdv-accel": ((0.5, 4.0), (1.0, 8.0)),
}


@dataclass
class Region:
    magnitudes: Tensor
    durations: Tensor
    safe: Tensor  # (M, D) bool, [magnitude, duration]
    min_h: Tensor  # (M, D)
    relaxed_steps: Tensor  # (M, D)

    @property
    def cell_area(self) -> float:
        def step(x: Tensor) -> float:
            return float(x[1] - x[0]) if len(x) > 1 else 1.0

        return step(self.magnitudes) * step(self.durations)

    @property
    def area(self) -> float:
        return float(self.safe.sum()) * self.cell_area

    def to_json(self) -> dict[str, Any]:
        return {
            "area": self.area,
            "safe_cells": int(self.safe.sum()),
            "cells": int(self.safe.numel()),
            "safe": self.safe.int().tolist(),
            "magnitudes": self.magnitudes.tolist(),
            "durations": self.durations.tolist(),
            "min_h": self.min_h.tolist(),
            "relaxed_steps": self.relaxed_steps.tolist(),
        }

    def safe_set(self) -> SafeSet:
        """The safe set as :mod:`safeplatoon.plotting` draws it."""
        return SafeSet(self.magnitudes.numpy(), self.durations.numpy(), self.safe.to(torch.float64).numpy(),
                       self.area)


def parse_range(text: str | None, field: str, default: tuple[float, float]) -> tuple[float, float]:
    if text is None:
        return default
    try:
        lo_s, hi_s = text.split(":")
        lo, hi = float(lo_s), float(hi_s)
    except ValueError:
        raise ConfigError(f"field '{field}': got {text!r}; allowed: LO:HI with numbers, e.g. 1:8") from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ConfigError(f"field '{field}': got {text!r}; allowed: LO:HI with finite numbers")
    if not (0 <= lo < hi):
        raise ConfigError(f"field '{field}': got {text!r}; allowed: 0 <= LO < HI")
    return lo, hi


def region_episodes(cfg: Config, scenario: str, magnitudes: Tensor, durations: Tensor) -> EpisodeSet:
    """The grid's cells as episodes, ``[magnitude][duration]`` row-major: scenario ``scenario``
    (the config's section otherwise) with every (magnitude, duration) pair."""
    if scenario not in REGION_SCENARIOS:
        raise ConfigError(f"field 'scenario': got {scenario!r}; allowed: {', '.join(REGION_SCENARIOS)}")
    M, D = len(magnitudes), len(durations)
    return EpisodeSet(
        cfg.scenario.model_copy(update={"name": scenario}), M * D,
        params={"magnitude": magnitudes.to(torch.float64).repeat_interleave(D),
                "duration": durations.to(torch.float64).repeat(M)},
        label=f"regions {scenario} ({{runs}} runs)",
    )


def safety_regions(
    cfg: Config,
    controllers: dict[str, Controller],
    scenario: str,
    magnitudes: Tensor,
    durations: Tensor,
) -> dict[str, Region]:
    """Simulate every (controller, magnitude, duration) cell in one batched run."""
    runs = run_experiment(cfg, controllers, region_episodes(cfg, scenario, magnitudes, durations))
    M, D = len(magnitudes), len(durations)
    return {
        name: Region(
            magnitudes.clone(),
            durations.clone(),
            (~r.metrics["collision"]).reshape(M, D),
            r.metrics["min_h"].reshape(M, D),
            r.stat("relaxed_steps").reshape(M, D).to(torch.float64),
        )
        for name, r in runs.items()
    }


def plot_regions(regions: dict[str, Region], scenario: str, path: str | Path) -> Path:
    """Overlay of the safe sets (paper Fig. 3); see :func:`~safeplatoon.plotting.draw_regions`."""
    return draw_regions({n: r.safe_set() for n, r in regions.items()}, scenario, path)
