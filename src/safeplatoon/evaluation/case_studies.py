"""Case studies of the two safety-critical scenarios (paper Sec. IV-B, Figs. 4-6) and the sine
table (paper Sec. IV-C, Table I). Each runs all its controllers in one batched, recorded run."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..config import Config
from ..controllers import Controller
from ..metrics import cbf_h
from ..rollout import RunResult, run
from ..scenarios import make_scenario
from .stacked import StackedController


@dataclass
class CaseStudy:
    scenario: str
    names: list[str]
    result: RunResult
    focus: int  # vehicle whose h and spacing the paper plots
    tau: float

    def metrics(self, name: str) -> dict[str, Any]:
        b = self.names.index(name)
        out: dict[str, Any] = {}
        for k, v in self.result.metrics.items():
            x = v[b].item()
            out[k] = bool(x) if v.dtype == torch.bool else x
        out["first_collision_time"] = None if out["first_collision_time"] < 0 else out["first_collision_time"]
        tr = self.result.trajectory
        assert tr is not None
        s = torch.cat([tr.s[:, b], tr.final_s[b : b + 1]])
        v = torch.cat([tr.v[:, b], tr.final_v[b : b + 1]])
        f = self.focus
        out["focus_vehicle"] = f
        out["focus_min_h"] = cbf_h(s[:, f - 1], v[:, f], self.tau).min().item()
        out["focus_min_spacing"] = s[:, f - 1].min().item()
        for k, val in self.result.stats.items():
            out[k] = float(val[b].item())
        return out


def run_case(cfg: Config, scenario: str, controllers: dict[str, Controller], focus: int) -> CaseStudy:
    """Record one run of every controller under ``scenario`` (its config defaults)."""
    scfg = cfg.scenario.model_copy(update={"name": scenario})
    cfg = cfg.model_copy(update={"scenario": scfg})
    C = len(controllers)
    scen = make_scenario(scfg, cfg.platoon, C)
    stacked = StackedController(list(controllers.values()), [1] * C)
    res = run(cfg, stacked, batch_size=C, scenario=scen, record=True)
    return CaseStudy(scenario, list(controllers), res, focus, cfg.platoon.tau)


def plot_case(case: CaseStudy, cfg: Config, out: Path, stem: str) -> list[Path]:
    """``h`` and spacing of the focus vehicle for every controller (paper Figs. 4 and 5)."""
    from ..plotting import plt, save

    tr = case.result.trajectory
    assert tr is not None
    T = tr.s.shape[0]
    t = np.arange(T) * tr.dt
    f = case.focus
    paths = []
    for kind, ylabel in (("h", f"h_{f} = s_{f} - tau v_{f} (m)"), ("spacing", f"spacing s_{f} (m)")):
        fig, ax = plt.subplots(figsize=(6.5, 3.6))
        for b, name in enumerate(case.names):
            s = tr.s[:, b, f - 1].numpy()
            y = cbf_h(s, tr.v[:, b, f].numpy(), cfg.platoon.tau) if kind == "h" else s
            ax.plot(t, y, label=name.upper(), lw=1.6)
        ax.axhline(0.0, color="r", lw=0.8)
        ax.set_xlabel("t (s)")
        ax.set_ylabel(ylabel)
        ax.set_title(f"{case.scenario}: vehicle {f}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        paths.append(save(fig, out / f"{stem}_{kind}.png"))
    return paths


def plot_positions(case: CaseStudy, cfg: Config, names: list[str], path: Path) -> Path:
    """Positions of every vehicle relative to the head (paper Fig. 6), one panel per controller."""
    from ..plotting import plt, save

    tr = case.result.trajectory
    assert tr is not None
    t = np.arange(tr.s.shape[0]) * tr.dt
    fig, axes = plt.subplots(1, len(names), figsize=(5.2 * len(names), 3.8), sharey=True)
    axes = np.atleast_1d(axes)
    for ax, name in zip(axes, names, strict=True):
        b = case.names.index(name)
        rel = -np.cumsum(tr.s[:, b].numpy(), axis=1)  # x_i - x_0 = -(s_1 + ... + s_i)
        ax.plot(t, np.zeros_like(t), "k--", lw=1.0, label="head 0")
        for i in range(1, cfg.platoon.n + 1):
            cav = i in cfg.platoon.cavs
            ax.plot(t, rel[:, i - 1], lw=2.0 if cav else 1.0, label=("CAV " if cav else "HDV ") + str(i))
        ax.set_title(f"{name.upper()}, {case.scenario}")
        ax.set_xlabel("t (s)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("position relative to the head (m)")
    axes[-1].legend(fontsize=7, ncol=2)
    return save(fig, path)


def sine_table(cfg: Config, controllers: dict[str, Controller]) -> dict[str, dict[str, float]]:
    """Average time headway of the CAVs and AAVE under the sine disturbance (paper Table I)."""
    case = run_case(cfg, "sine", controllers, focus=min(cfg.platoon.cavs))
    out = {}
    for name in case.names:
        m = case.metrics(name)
        out[name] = {
            "avg_time_headway": m["avg_time_headway"],
            "aave": m["aave"],
            "collision": m["collision"],
            "min_h": m["min_h"],
        }
    return out
