"""Measurement groundwork for the robust-mix / baseline comparison: a controller on the unseen
training-disturbance episodes and on sine disturbances of other amplitudes and periods.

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
from ..loop.controllers import Controller
from ..platoon.scenarios import HeadCommand, Scenario
from ..platoon.simulator import DTYPES
from ..runtime.seeding import torch_generator
from .experiment import ControllerRun, EpisodeSet, run_experiment

UNSEEN_SEEDS: tuple[int, ...] = tuple(range(1001, 1011))  # [policies README] test seeds
UNSEEN_ENVS = 10  # [policies README] environments per seed


def _episode_metrics(cfg: Config, run: ControllerRun) -> dict[str, Tensor]:
    """The module docstring's per-episode metrics of one controller's recorded episodes."""
    tr = run.trajectory
    assert tr is not None
    cav = torch.tensor(cfg.platoon.cavs) - 1
    s_cav = torch.cat([tr.s[:, :, cav], tr.final_s[None, :, cav]], dim=0)
    return {
        "episode_return": run.metrics["episode_return"],
        "avg_time_headway": run.metrics["avg_time_headway"],
        "max_spacing": s_cav.amax(dim=(0, 2)),
        "collision": run.metrics["collision"],
    }


def _cat(parts: list[dict[str, Tensor]]) -> dict[str, Tensor]:
    return {k: torch.cat([p[k] for p in parts]) for k in parts[0]}


class _TiledTraining(Scenario):
    """The training disturbance of ``envs`` environments, the same draws repeated for ``copies``
    blocks (one per controller): block ``c``'s environment ``i`` sees what environment ``i`` of a
    run of ``envs`` environments with the same generator sees."""

    def __init__(self, cfg: Config, envs: int, copies: int, generator: torch.Generator) -> None:
        super().__init__("training", cfg.platoon, envs * copies, head_noise_std=cfg.scenario.head_noise_std,
                         generator=generator, dtype=DTYPES[cfg.platoon.dtype])
        self.envs, self.copies = envs, copies

    def head(self, k: int, v0: Tensor) -> HeadCommand:
        w = torch.randn(self.envs, generator=self.generator, dtype=self.dtype).repeat(self.copies)
        return HeadCommand("velocity", self.p.v_star + self.head_noise_std * w)


def unseen_episodes(cfg: Config, seed: int, envs: int = UNSEEN_ENVS, *, tiled: bool = False) -> EpisodeSet:
    """``envs`` recorded episodes of the paper's training disturbance from ``seed`` (the policies
    README's test episodes: ``platoon.steps`` steps, native simulator). The head noise is drawn by
    the simulator's generator over the run's batch, or with ``tiled`` once for ``envs``
    environments from a generator seeded like it and repeated for every controller
    (:class:`_TiledTraining`; the same episodes where the simulator draws nothing else)."""
    sc = ScenarioConfig(name="training", head_noise_std=cfg.scenario.head_noise_std)

    def build(run_cfg: Config, blocks: int) -> Scenario:
        return _TiledTraining(run_cfg, envs, blocks, torch_generator(int(seed)))

    return EpisodeSet(sc, envs, build=build if tiled else None, from_simulator=not tiled, seed=int(seed),
                      backend="native", record=True)


def unseen_training(
    cfg: Config, ctrl: Controller, seeds: Iterable[int] = UNSEEN_SEEDS, envs: int = UNSEEN_ENVS
) -> dict[str, Tensor]:
    """Per-episode metrics ``(len(seeds) * envs,)`` under the paper's training disturbance."""
    parts = []
    for s in seeds:
        run = run_experiment(cfg, {"controller": ctrl}, unseen_episodes(cfg, s, envs))["controller"]
        parts.append(_episode_metrics(cfg, run))
    return _cat(parts)


def unseen_training_many(
    cfg: Config, ctrls: dict[str, Controller], seeds: Iterable[int] = UNSEEN_SEEDS, envs: int = UNSEEN_ENVS
) -> dict[str, dict[str, Tensor]]:
    """:func:`unseen_training` of every controller, all of them in one batched run per seed (the
    controllers in blocks, each block with the same head disturbance: ``tiled``). Deterministic
    drivers only (the ``paper`` population: the simulator then draws nothing, so the scenario's
    own generator seeded like the simulator's gives the same draws); otherwise one
    :func:`unseen_training` each."""
    if cfg.drivers.population != "paper" or cfg.v2v != type(cfg.v2v)():
        return {n: unseen_training(cfg, c, seeds, envs) for n, c in ctrls.items()}
    parts: dict[str, list[dict[str, Tensor]]] = {n: [] for n in ctrls}
    for s in seeds:
        runs = run_experiment(cfg, ctrls, unseen_episodes(cfg, s, envs, tiled=True))
        for n, r in runs.items():
            parts[n].append(_episode_metrics(cfg, r))
    return {n: _cat(p) for n, p in parts.items()}


def sine_episodes(amplitudes: Sequence[float], period: float, phase: str) -> EpisodeSet:
    """The sine scenario from ``t = 0`` for ``platoon.steps``, one recorded episode per amplitude
    (m/s^2) of period ``period`` (s) and phase ``phase`` (``sin``, ``cos``), native simulator."""
    sc = ScenarioConfig(name="sine", period=float(period), sine_phase=phase)  # type: ignore[arg-type]
    A = torch.tensor(list(amplitudes), dtype=torch.float64)
    return EpisodeSet(sc, len(A), params={"magnitude": A}, backend="native", record=True)


def sine_grid(
    cfg: Config, ctrl: Controller, amplitudes: Sequence[float], periods: Sequence[float],
    phases: Sequence[str] = ("sin", "cos"),
) -> list[dict[str, Any]]:
    """One row per ``(phase, T, A)``: the sine scenario from ``t = 0`` for ``platoon.steps``."""
    return sine_grid_many(cfg, {"controller": ctrl}, amplitudes, periods, phases)["controller"]


def sine_grid_many(
    cfg: Config, ctrls: dict[str, Controller], amplitudes: Sequence[float], periods: Sequence[float],
    phases: Sequence[str] = ("sin", "cos"),
) -> dict[str, list[dict[str, Any]]]:
    """:func:`sine_grid` of every controller, all of them in one batched run per ``(T, phase)``."""
    rows: dict[str, list[dict[str, Any]]] = {n: [] for n in ctrls}
    A = [float(a) for a in torch.tensor(list(amplitudes), dtype=torch.float64).tolist()]
    for phase in phases:
        for T in periods:
            runs = run_experiment(cfg, ctrls, sine_episodes(amplitudes, T, phase))
            for n, r in runs.items():
                m = _episode_metrics(cfg, r)
                for i, a in enumerate(A):
                    vals = {k: (bool(v[i]) if v.dtype == torch.bool else float(v[i])) for k, v in m.items()}
                    rows[n].append({"phase": phase, "period": float(T), "amplitude": a, **vals})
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
