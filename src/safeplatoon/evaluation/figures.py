"""Figs. 2 and 7 of the paper from a predictor file and training logs."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from ..config import Config
from ..conformal import collect_rollouts, coverage_report, load_predictor
from ..conformal.calibrate import plot_conformal
from ..conformal.predictor import default_predictor_path
from ..loop.controllers import CarFollowingController
from ..marl.logs import plot_training_curves, read_log_csv


def conformal_figure(
    cfg: Config, path: Path, predictor_file: Path | None = None, *, quick: bool = False, seed: int = 12345
) -> tuple[Path, dict[str, Any]]:
    """Paper Fig. 2 (prediction, bounds and truth for HDV 1) on *fresh* rollouts (a seed the
    predictor never saw), with the empirical coverage of its bound on them."""
    pfile = predictor_file or default_predictor_path()
    pred = load_predictor(pfile, cfg.platoon)
    ccfg = cfg.conformal
    envs = 2 if quick else 8
    data = collect_rollouts(
        cfg, CarFollowingController(cfg.platoon), ccfg, envs=envs, steps=cfg.platoon.steps, seed=seed
    )
    cov = coverage_report(pred, data, torch.arange(envs))
    plot_conformal(pred, data, 0, ccfg.plot_vehicle, ccfg.plot_seconds, path)
    summary = {
        "predictor": str(pfile.name),
        "eps": cov["eps"],
        "threshold_C": cov["threshold"],
        "coverage": cov["test"]["coverage"],
        "n_scores": cov["test"]["n"],
        "target": cov["target_coverage"],
        "binomial_std": cov["test"]["binomial_std"],
    }
    return path, summary


def training_summary(logs: Mapping[str, Path], window: float = 0.1) -> dict[str, dict[str, Any]]:
    """Convergence of each training log: mean episode return of the last ``window`` of updates
    against the preceding ``window``; *converged* when the change is within 5 % of the total
    gain from the first to the last window (paper Fig. 7 claims convergence by 450 episodes)."""
    out: dict[str, dict[str, Any]] = {}
    for name, p in logs.items():
        if not Path(p).is_file():
            continue
        d = read_log_csv(p)
        ys = [y for y in d.get("ep_return", []) if math.isfinite(y)]
        if len(ys) < 10:
            out[name] = {"updates": len(ys), "converged": None}
            continue
        w = max(1, int(len(ys) * window))
        first, prev, last = ys[:w], ys[-2 * w : -w], ys[-w:]
        mean = lambda xs: sum(xs) / len(xs)  # noqa: E731
        gain = mean(last) - mean(first)
        change = mean(last) - mean(prev)
        out[name] = {
            "updates": len(ys),
            "first_return": mean(first),
            "last_return": mean(last),
            "change_last_window": change,
            "converged": abs(change) <= 0.05 * max(abs(gain), 1e-9),
        }
    return out


def training_figure(logs: Mapping[str, Path], path: Path) -> Path | None:
    present = {k.upper(): v for k, v in logs.items() if Path(v).is_file()}
    if not present:
        return None
    return plot_training_curves(present, path)
