"""Measurement groundwork for the robust-mix / baseline comparison (issue 13): a controller on the
unseen training-disturbance episodes and on sine disturbances of other amplitudes and periods.

- :func:`unseen_training` runs the 100 episodes of the shipped policies' README
  (``data/policies/README.md``: seeds 1001-1010 x 10 environments, ``rollout.run`` with the
  training disturbance, 1000 steps, deterministic mean). Every controller sees the same episodes
  (same seed -> same head noise), so results are paired per episode.
- :func:`sine_grid` runs the sine scenario for every ``(A, T, phase)`` of a grid (one batched run
  per ``(T, phase)``, the amplitudes as environments).

Both return per-episode tensors of ``episode_return``, ``avg_time_headway`` (CAVs, all steps),
``max_spacing`` (largest CAV spacing over the run, m) and ``collision`` (a vehicle at or behind the
first CAV, paper Definition 2); :func:`summarise` turns them into plain means / counts.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import torch
from torch import Tensor

from ..config import Config, ScenarioConfig
from ..controllers import Controller
from ..rollout import run
from ..scenarios import make_scenario

UNSEEN_SEEDS: tuple[int, ...] = tuple(range(1001, 1011))  # [policies README] test seeds
UNSEEN_ENVS = 10  # [policies README] environments per seed


def _episode_metrics(
    cfg: Config, ctrl: Controller, batch: int, seed: int, scenario: Any = None
) -> dict[str, Tensor]:
    res = run(cfg, ctrl, batch_size=batch, seed=seed, scenario=scenario, record=True)
    tr = res.trajectory
    assert tr is not None
    cav = torch.tensor(cfg.platoon.cavs) - 1
    s_cav = torch.cat([tr.s[:, :, cav], tr.final_s[None, :, cav]], dim=0)
    return {
        "episode_return": res.metrics["episode_return"],
        "avg_time_headway": res.metrics["avg_time_headway"],
        "max_spacing": s_cav.amax(dim=(0, 2)),
        "collision": res.metrics["collision"],
    }


def _cat(parts: list[dict[str, Tensor]]) -> dict[str, Tensor]:
    return {k: torch.cat([p[k] for p in parts]) for k in parts[0]}


def unseen_training(
    cfg: Config, ctrl: Controller, seeds: Iterable[int] = UNSEEN_SEEDS, envs: int = UNSEEN_ENVS
) -> dict[str, Tensor]:
    """Per-episode metrics ``(len(seeds) * envs,)`` under the paper's training disturbance."""
    tcfg = cfg.model_copy(update={"scenario": ScenarioConfig(name="training",
                                                             head_noise_std=cfg.scenario.head_noise_std)})
    return _cat([_episode_metrics(tcfg, ctrl, envs, int(s)) for s in seeds])


def sine_grid(
    cfg: Config, ctrl: Controller, amplitudes: Sequence[float], periods: Sequence[float],
    phases: Sequence[str] = ("sin", "cos"),
) -> list[dict[str, Any]]:
    """One row per ``(phase, T, A)``: the sine scenario from ``t = 0`` for ``platoon.steps``."""
    rows: list[dict[str, Any]] = []
    A = torch.tensor(list(amplitudes), dtype=torch.float64)
    for phase in phases:
        for T in periods:
            sc = ScenarioConfig(name="sine", period=float(T), sine_phase=phase)  # type: ignore[arg-type]
            scen = make_scenario(sc, cfg.platoon, len(A), magnitude=A)
            m = _episode_metrics(cfg.model_copy(update={"scenario": sc}), ctrl, len(A), cfg.seed, scen)
            for i, a in enumerate(A.tolist()):
                vals = {k: (bool(v[i]) if v.dtype == torch.bool else float(v[i])) for k, v in m.items()}
                rows.append({"phase": phase, "period": float(T), "amplitude": a, **vals})
    return rows


def summarise(m: dict[str, Tensor]) -> dict[str, float]:
    """Means of the per-episode metrics; ``collisions`` counts episodes."""
    return {
        "mean_return": float(m["episode_return"].mean()),
        "avg_time_headway": float(m["avg_time_headway"].mean()),
        "max_spacing": float(m["max_spacing"].max()),
        "collisions": int(m["collision"].sum()),
        "episodes": int(m["collision"].numel()),
    }


def paired_wins(a: dict[str, Tensor], b: dict[str, Tensor]) -> int:
    """Episodes (paired) on which ``a``'s return exceeds ``b``'s."""
    return int((a["episode_return"] > b["episode_return"]).sum())
