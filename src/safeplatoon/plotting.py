"""Figures (matplotlib, Agg backend: no display needed). Every figure is written atomically."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from .config import PlatoonConfig
from .io import write_with
from .metrics import cbf_h
from .rollout import Trajectory


def save(fig: plt.Figure, path: str | Path) -> Path:
    write_with(path, lambda tmp: fig.savefig(tmp, dpi=120, bbox_inches="tight", format="png"))
    plt.close(fig)
    return Path(path)


def _label(i: int, cfg: PlatoonConfig) -> str:
    return f"CAV {i}" if i in cfg.cavs else f"HDV {i}"


def plot_trajectory(traj: Trajectory, cfg: PlatoonConfig, out: str | Path, env: int = 0) -> list[Path]:
    """Spacing, velocity and ``h`` over time for one environment of a recorded run."""
    out = Path(out)
    T = traj.s.shape[0]
    t = np.arange(T) * traj.dt
    s = traj.s[:, env].numpy()
    v = traj.v[:, env].numpy()
    h = cbf_h(s, v[:, 1:], cfg.tau)
    paths = []
    for name, data, ylabel, with_head in (
        ("spacing", s, "spacing s_i (m)", False),
        ("velocity", v, "velocity v_i (m/s)", True),
        ("h", h, "h_i = s_i - tau v_i (m)", False),
    ):
        fig, ax = plt.subplots(figsize=(7, 3.6))
        if with_head:
            ax.plot(t, data[:, 0], "k--", lw=1.2, label="head 0")
        shift = 0 if with_head else 1  # velocity has a head column, spacing/h do not
        for i in range(1, cfg.n + 1):
            ax.plot(t, data[:, i - shift], lw=2.0 if i in cfg.cavs else 1.0, label=_label(i, cfg))
        if not with_head:
            ax.axhline(0.0, color="r", lw=0.8)
        ax.set_xlabel("t (s)")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=4)
        paths.append(save(fig, out / f"{name}.png"))
    return paths
