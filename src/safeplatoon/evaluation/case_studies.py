"""Case studies of the two safety-critical scenarios (paper Sec. IV-B, Figs. 4-6) and the sine
table (paper Sec. IV-C, Table I). Each runs all its controllers in one batched, recorded run
(:func:`~.experiment.run_experiment` of :func:`case_episodes`)."""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..config import Config
from ..loop.controllers import Controller
from ..loop.metrics import cbf_h
from ..loop.rollout import Trajectory, join_trajectories
from ..plotting import animate_trajectory, draw_focus, draw_positions, vehicle_kinds
from .experiment import ControllerRun, EpisodeSet, run_experiment


@dataclass(frozen=True)
class CaseMetrics:
    """Metrics of one controller in one case study (safety metrics over the vehicles at or behind
    the first CAV, :class:`~safeplatoon.loop.metrics.MetricsAccumulator`), its focus vehicle's minima
    and the controller's statistics. :meth:`to_json` is its record in ``cases.json``."""

    collision: bool
    collision_any_vehicle: bool
    first_collision_time: float | None  # s; None: no collision
    min_spacing: float  # m
    min_h: float  # m, h = s - tau v (paper Eq. (h))
    h_nonnegative: bool
    avg_time_headway: float  # s
    aave: float  # m/s
    episode_return: float
    focus_vehicle: int
    focus_min_h: float  # m
    focus_min_spacing: float  # m
    stats: dict[str, float] = field(default_factory=dict)  # e.g. interventions, relaxed_steps
    fuel_rate: float | None = None  # mL/s per vehicle behind the head (loop.metrics.fuel_rate)

    def to_json(self) -> dict[str, Any]:
        """The record: the fields in order, the statistics, then the fuel rate (where measured)."""
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in ("stats", "fuel_rate")}
        fuel = {} if self.fuel_rate is None else {"fuel_rate": self.fuel_rate}
        return {**out, **self.stats, **fuel}


@dataclass
class CaseStudy:
    """One recorded episode per controller (``runs``, in the order run) of ``scenario``."""

    scenario: str
    runs: dict[str, ControllerRun]
    focus: int  # vehicle whose h and spacing the paper plots
    tau: float

    @property
    def names(self) -> list[str]:
        return list(self.runs)

    def trajectory(self, name: str) -> Trajectory:
        """The recorded episode of ``name`` (``B = 1``)."""
        tr = self.runs[name].trajectory
        assert tr is not None
        return tr

    def metrics(self, name: str) -> CaseMetrics:
        run = self.runs[name]
        out: dict[str, Any] = {}
        for k, v in run.metrics.items():
            x = v[0].item()
            out[k] = bool(x) if v.dtype == torch.bool else x
        out["first_collision_time"] = None if out["first_collision_time"] < 0 else out["first_collision_time"]
        tr = self.trajectory(name)
        s = torch.cat([tr.s[:, 0], tr.final_s[0:1]])
        v = torch.cat([tr.v[:, 0], tr.final_v[0:1]])
        f = self.focus
        known = {x.name for x in fields(CaseMetrics)}
        extra = {k: float(out.pop(k)) for k in list(out) if k not in known}  # e.g. SUMO's episode_steps
        return CaseMetrics(
            **out,
            focus_vehicle=f,
            focus_min_h=cbf_h(s[:, f - 1], v[:, f], self.tau).min().item(),
            focus_min_spacing=s[:, f - 1].min().item(),
            stats={**extra, **{k: float(val[0].item()) for k, val in run.stats.items()}},
        )


def case_episodes(cfg: Config, scenario: str) -> EpisodeSet:
    """One recorded episode of ``scenario`` with its config defaults (paper Sec. IV-B; the sine
    of Table I)."""
    return EpisodeSet(cfg.scenario.model_copy(update={"name": scenario}), 1, record=True)


def run_case(cfg: Config, scenario: str, controllers: dict[str, Controller], focus: int) -> CaseStudy:
    """Record one run of every controller under ``scenario`` (its config defaults)."""
    runs = run_experiment(cfg, controllers, case_episodes(cfg, scenario))
    return CaseStudy(scenario, runs, focus, cfg.platoon.tau)


def plot_case(case: CaseStudy, cfg: Config, out: Path, stem: str) -> list[Path]:
    """``h`` and spacing of the focus vehicle for every controller (paper Figs. 4 and 5)."""
    first = case.trajectory(case.names[0])
    t = np.arange(first.s.shape[0]) * first.dt
    f = case.focus
    paths = []
    for kind, ylabel in (("h", f"h_{f} = s_{f} - tau v_{f} (m)"), ("spacing", f"spacing s_{f} (m)")):
        series = {}
        for name in case.names:
            tr = case.trajectory(name)
            s = tr.s[:, 0, f - 1].numpy()
            series[name] = cbf_h(s, tr.v[:, 0, f].numpy(), cfg.platoon.tau) if kind == "h" else s
        title = f"{case.scenario}: vehicle {f}"
        paths.append(draw_focus(t, series, ylabel=ylabel, title=title, path=out / f"{stem}_{kind}.png"))
    return paths


def plot_positions(case: CaseStudy, cfg: Config, names: list[str], path: Path) -> Path:
    """Positions of every vehicle relative to the head (paper Fig. 6), one panel per controller."""
    t = np.arange(case.trajectory(names[0]).s.shape[0]) * case.trajectory(names[0]).dt
    panels = {}
    for name in names:
        # x_i - x_0 = -(s_1 + ... + s_i)
        panels[f"{name.upper()}, {case.scenario}"] = -np.cumsum(case.trajectory(name).s[:, 0].numpy(), axis=1)
    return draw_positions(t, panels, vehicle_kinds(cfg.platoon), path)


def animate_case(case: CaseStudy, cfg: Config, path: Path, *, stride: int | None = None) -> Path:
    """Animated GIF of the case study: one lane per controller (see
    :func:`~safeplatoon.plotting.animate_platoon`)."""
    tr = join_trajectories([case.trajectory(n) for n in case.names])
    return animate_trajectory(
        tr, cfg.platoon, path, envs=range(len(case.names)), lanes=case.names, title=case.scenario,
        stride=stride,
    )


def sine_table(cfg: Config, controllers: dict[str, Controller]) -> dict[str, dict[str, float]]:
    """Average time headway of the CAVs and AAVE under the sine disturbance (paper Table I)."""
    case = run_case(cfg, "sine", controllers, focus=min(cfg.platoon.cavs))
    out = {}
    for name in case.names:
        m = case.metrics(name)
        out[name] = {"avg_time_headway": m.avg_time_headway, "aave": m.aave, "collision": m.collision,
                     "min_h": m.min_h}
    return out
