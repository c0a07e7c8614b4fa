"""``log.csv`` of a training run (one row per PPO update) and the training-curve figure
(paper Fig. 7, "accumulated training rewards per episode")."""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

from ..methods import PAPER_LEARNED, REGISTRY
from ..plotting import draw_training_curves
from ..runtime.io import atomic_open
from .policy import shipped_log_path


def _fmt(v: object) -> object:
    if isinstance(v, float):
        return "" if not math.isfinite(v) else f"{v:.9g}"
    return v


def write_log_csv(path: str | Path, rows: Sequence[Mapping[str, object]], columns: Sequence[str]) -> None:
    """Rewrite the whole log atomically (a few hundred rows: cheap, and never half-written)."""
    with atomic_open(path) as fh:
        w = csv.writer(fh)
        w.writerow(columns)
        for r in rows:
            w.writerow([_fmt(r.get(c, "")) for c in columns])


def read_log_csv(path: str | Path) -> dict[str, list[float]]:
    """Columns of a ``log.csv`` as float lists (blank cells -> NaN)."""
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        return {}
    return {k: [float(r[k]) if r[k] not in ("", None) else math.nan for r in rows] for k in rows[0]}


def shipped_logs() -> dict[str, Path]:
    """``{"M2": path, ...}``: the training logs shipped with the learned benchmark policies
    (for Fig. 7)."""
    paths = {m.upper(): shipped_log_path(REGISTRY[m]) for m in PAPER_LEARNED}
    return {k: p for k, p in paths.items() if p.is_file()}


def plot_training_curves(logs: Mapping[str, str | Path], out: str | Path) -> Path:
    """Episode return during training vs episodes for each method (paper Fig. 7).

    ``logs`` maps a label (e.g. ``"M2"``) to a ``log.csv``. The x axis is the training progress
    in episodes (environment steps / episode length, over all environments); each point is the
    mean return of the episodes that finished in one update.
    """
    curves = {}
    for label, path in logs.items():
        d = read_log_csv(path)
        pts = [(x, y) for x, y in zip(d.get("episode", []), d.get("ep_return", []), strict=True)
               if math.isfinite(y)]
        if pts:
            xs, ys = zip(*pts, strict=True)
            curves[label] = (xs, ys)
    return draw_training_curves(curves, out)
