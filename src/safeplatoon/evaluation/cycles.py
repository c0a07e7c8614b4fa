"""Head-velocity profiles and drive cycles for evaluation (:data:`~safeplatoon.config.PROFILES`:
cruise-speed steps up and down, a stop-and-go, the normalised ECE-15 urban and EUDC highway
cycles; :mod:`safeplatoon.platoon.scenarios`).

:func:`cycle_episodes` is the :class:`~.experiment.EpisodeSet` of one episode per profile (each
with its config defaults, side by side in one batch: :func:`~safeplatoon.platoon.scenarios.stack_profiles`),
recorded; :func:`run_cycles` runs every controller on it through
:func:`~.experiment.run_experiment` (one batched run) and returns a :class:`CycleRow` per profile
and controller.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import torch

from ..config import PROFILES, Config, ScenarioConfig
from ..loop.controllers import Controller
from ..loop.metrics import time_headway
from ..platoon.scenarios import Scenario, make_scenario, stack_profiles
from .experiment import ControllerRun, EpisodeSet, run_experiment


@dataclass(frozen=True)
class CycleRow:
    """One controller on one profile. Means and the CAV maxima run over the states before the
    first collision (:class:`~safeplatoon.loop.metrics.MetricsAccumulator`); ``min_spacing`` and
    ``min_h`` (at or behind the first CAV) over every state."""

    collision: bool
    first_collision_time: float | None  # s
    relaxed_steps: int  # steps the safety layer relaxed a CAV constraint (0 without a layer)
    th_mean: float  # s, CAV time headway s / v, mean over the CAVs and the states
    th_max: float  # s, its largest value at any CAV and state
    cav_min_spacing: float  # m
    cav_max_spacing: float  # m
    min_spacing: float  # m
    min_h: float  # m
    aave: float  # m/s
    fuel_rate: float  # mL/s per vehicle behind the head (safeplatoon.loop.metrics.fuel_rate)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def profile_scenarios(cfg: Config, profiles: Sequence[str] = PROFILES) -> list[Scenario]:
    """One environment of each profile, with its defaults (``SCENARIO_DEFAULTS``)."""
    return [make_scenario(ScenarioConfig(name=p), cfg.platoon, 1) for p in profiles]  # type: ignore[arg-type]


def cycle_episodes(profiles: Sequence[str] = PROFILES, steps: int | None = None) -> EpisodeSet:
    """One recorded episode per profile of ``profiles`` (in that order), ``steps`` steps each
    (``None``: ``platoon.steps``)."""

    def build(run_cfg: Config, blocks: int) -> Scenario:
        return stack_profiles(profile_scenarios(run_cfg, profiles), blocks)

    return EpisodeSet(ScenarioConfig(name=profiles[0]), len(profiles), build=build, steps=steps,  # type: ignore[arg-type]
                      record=True)


def cycle_rows(run: ControllerRun, cfg: Config, profiles: Sequence[str]) -> dict[str, CycleRow]:
    """The :class:`CycleRow` of each profile from one controller's run of :func:`cycle_episodes`."""
    tr = run.trajectory
    assert tr is not None
    pc = cfg.platoon
    cav = torch.tensor(pc.cavs)
    s, v = tr.s[:, :, cav - 1], tr.v[:, :, cav]  # (T, N, m)
    T = s.shape[0]
    met = run.metrics
    fct = met["first_collision_time"]
    never = torch.full_like(fct, T, dtype=torch.long)
    first = torch.where(fct >= 0, torch.round(fct / pc.dt).to(torch.long), never)
    live = torch.arange(T)[:, None] < first[None, :]  # (T, N): the states the means run over
    th = time_headway(s, v, pc.th_v_min)
    inf = torch.tensor(float("inf"), dtype=s.dtype)
    th_max = torch.where(live[:, :, None], th, -inf).amax(dim=(0, 2))
    s_min = torch.where(live[:, :, None], s, inf).amin(dim=(0, 2))
    s_max = torch.where(live[:, :, None], s, -inf).amax(dim=(0, 2))
    relaxed = run.stat("relaxed_steps")
    out = {}
    for i, p in enumerate(profiles):
        t = float(fct[i])
        out[p] = CycleRow(
            collision=bool(met["collision"][i]),
            first_collision_time=None if t < 0 else round(t, 9),
            relaxed_steps=int(relaxed[i]),
            th_mean=float(met["avg_time_headway"][i]),
            th_max=float(th_max[i]),
            cav_min_spacing=float(s_min[i]),
            cav_max_spacing=float(s_max[i]),
            min_spacing=float(met["min_spacing"][i]),
            min_h=float(met["min_h"][i]),
            aave=float(met["aave"][i]),
            fuel_rate=float(met["fuel_rate"][i]),
        )
    return out


def run_cycles(
    cfg: Config, controllers: Mapping[str, Controller], profiles: Sequence[str] = PROFILES,
    steps: int | None = None,
) -> dict[str, dict[str, CycleRow]]:
    """``rows[profile][controller]``: every controller on every profile (module docstring)."""
    runs = run_experiment(cfg, controllers, cycle_episodes(profiles, steps))
    per = {n: cycle_rows(r, cfg, profiles) for n, r in runs.items()}
    return {p: {n: per[n][p] for n in runs} for p in profiles}
