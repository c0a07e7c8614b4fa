"""What every job of ``reproduce`` needs (:class:`Plan`, picklable: paths and flags only) and the
method sets of its tables."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch

from ..config import REGION_SCENARIOS, Config, build_config
from ..evaluation.controllers import check_checkpoint, make_controller
from ..evaluation.regions import DEFAULT_RANGES
from ..loop.controllers import Controller
from ..marl.policy import shipped_log_path
from ..methods import BARRIER_VARIANTS, BENCHMARK, BRAKING, PAPER_LEARNED, get_method

METHODS = BENCHMARK  # M1-M5, the rows of every table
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
        for scen in REGION_SCENARIOS:
            (mlo, mhi), (dlo, dhi) = DEFAULT_RANGES[scen]
            out[scen] = (
                torch.linspace(mlo, mhi, self.grid, dtype=torch.float64),
                torch.linspace(dlo, dhi, self.grid, dtype=torch.float64),
            )
        return out

    def controller(self, name: str, cfg: Config) -> Controller:
        """The controller of the registered method ``name`` (the report's names enter here: one
        lookup, then a :class:`~safeplatoon.methods.Method`), its retrained policy if any."""
        method = get_method(name)
        # a variant that runs another method's policy (m5-jerk runs m5's) runs its retrained one
        path = self.checkpoints.get(name, self.checkpoints.get(method.policy or name))
        return make_controller(method, cfg, check_checkpoint(path) if path is not None else None)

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
        return self._logs(PAPER_LEARNED)

    def braking_logs(self) -> dict[str, Path]:
        """Logs of the braking variants (their convergence claim)."""
        return self._logs(BRAKING)

    def _logs(self, methods: tuple[str, ...]) -> dict[str, Path]:
        return {m: self.logs[m] if self.retrain else shipped_log_path(get_method(m)) for m in methods}
