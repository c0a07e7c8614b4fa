"""Safety-guaranteed regions (paper Fig. 3; SPEC section 3).

Over a grid of disturbance magnitude x duration, a cell is *safe* for a controller when no
vehicle at or behind the first CAV collides during the run (system-level safety, paper
Definition 2). Every cell of every controller is simulated in **one** batched run: the batch is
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

from ..backends.dispatch import run_backend
from ..config import Config, ConfigError
from ..controllers import Controller
from ..plotting import SafeSet, draw_regions
from ..scenarios import make_scenario
from .stacked import StackedController

# Default grids [ours]. Brake reaches -8 m/s^2 for 8 s because car-following CAVs survive even
# that (SPEC section 6); hdv-accel spans SPEC's 0.5-4 m/s^2 x 1-8 s.
DEFAULT_RANGES: dict[str, tuple[tuple[float, float], tuple[float, float]]] = {
    "brake": ((1.0, 8.0), (1.0, 8.0)),
    "hdv-accel": ((0.5, 4.0), (1.0, 8.0)),
}
REGION_SCENARIOS = tuple(DEFAULT_RANGES)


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


def safety_regions(
    cfg: Config,
    controllers: dict[str, Controller],
    scenario: str,
    magnitudes: Tensor,
    durations: Tensor,
) -> dict[str, Region]:
    """Simulate every (controller, magnitude, duration) cell in one batched run."""
    if scenario not in REGION_SCENARIOS:
        raise ConfigError(f"field 'scenario': got {scenario!r}; allowed: {', '.join(REGION_SCENARIOS)}")
    M, D, C = len(magnitudes), len(durations), len(controllers)
    cells = M * D
    mag = magnitudes.to(torch.float64).repeat_interleave(D).repeat(C)
    dur = durations.to(torch.float64).repeat(M).repeat(C)
    scfg = cfg.scenario.model_copy(update={"name": scenario})
    cfg = cfg.model_copy(update={"scenario": scfg})
    B = C * cells
    scen = make_scenario(scfg, cfg.platoon, B, magnitude=mag, duration=dur)
    stacked = StackedController(list(controllers.values()), [cells] * C)
    res = run_backend(cfg, stacked, batch_size=B, scenario=scen, progress=f"regions {scenario} ({B} runs)")
    safe = ~res.metrics["collision"]
    relaxed = res.stats.get("relaxed_steps", torch.zeros(B))
    out: dict[str, Region] = {}
    for c, name in enumerate(controllers):
        sl = slice(c * cells, (c + 1) * cells)
        out[name] = Region(
            magnitudes.clone(),
            durations.clone(),
            safe[sl].reshape(M, D),
            res.metrics["min_h"][sl].reshape(M, D),
            relaxed[sl].reshape(M, D).to(torch.float64),
        )
    return out


def plot_regions(regions: dict[str, Region], scenario: str, path: str | Path) -> Path:
    """Overlay of the safe sets (paper Fig. 3); see :func:`~safeplatoon.plotting.draw_regions`."""
    sets = {
        n: SafeSet(r.magnitudes.numpy(), r.durations.numpy(), r.safe.to(torch.float64).numpy(), r.area)
        for n, r in regions.items()
    }
    return draw_regions(sets, scenario, path)
