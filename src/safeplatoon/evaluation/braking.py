"""The braking-aware CAV barrier beside the paper's: the runs of ``reproduce``'s section "A
braking-aware barrier" (its claims, files and text: :mod:`safeplatoon.report.sections.braking`).

Every number is measured here, with the registered pairs ``(m4, m4-braking)`` and
``(m5, m5-braking)`` (:data:`safeplatoon.methods.BARRIER_VARIANTS`):

- scenario 1 and 2 case studies of the four, with each CAV's own ``h = s - tau v`` and the braking
  barrier's ``h_B`` tracked at every step the controllers act (:class:`CAVWatch`);
- held-out braking cases (:data:`HELD_OUT`): every HDV directly ahead of a CAV brakes at 4 and at
  5 m/s^2 (= ``lead_brake``) for 3 s, and the head brakes at 5 m/s^2 for 8 s (to a standstill);
- the region grids of both scenarios for the braking variants (the paper ones are reproduce's own),
  with per-cell relaxed steps and CAV minimum ``h``;
- the equilibrium-gap price: mean CAV spacing, time headway and return on the training
  disturbance (:data:`GAP_ENVS` environments per controller in one run of seed :data:`GAP_SEEDS`);
- the size of the safe set: the spacing each barrier needs at 15 m/s for several closing speeds
  (:func:`safe_set_sizes`, from :func:`safeplatoon.safety.barriers.braking_spacing`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from ..config import REGION_SCENARIOS, Config, ScenarioConfig
from ..loop.controllers import Controller
from ..loop.view import CAVView
from ..methods import BARRIER_VARIANTS
from ..runtime.progress import Laps
from ..safety.barriers import braking_h, braking_spacing
from .case_studies import CaseMetrics, plot_case, run_case, sine_table
from .experiment import ControllerRun, EpisodeSet, run_experiment
from .regions import DEFAULT_RANGES, safety_regions

PAIRS: tuple[tuple[str, str], ...] = tuple(
    (base, var) for (base, barrier), var in BARRIER_VARIANTS.items() if barrier == "braking"
)
"""``(paper method, its braking variant)`` from the registry: ``(m4, m4-braking), (m5, m5-braking)``."""
VARIANTS: tuple[str, ...] = tuple(v for _, v in PAIRS)
CLOSING_SPEEDS: tuple[float, ...] = (0.0, 1.0, 2.0, 3.0, 5.0)  # m/s, v - v_l at v = 15 m/s [ours]
GAP_SEEDS: tuple[int, ...] = (1001,)  # an unseen seed (the policies README's first test seed) [ours]
GAP_ENVS = 50  # episodes per controller and seed (one batched run: reproduce's time budget) [ours]


def held_out_cases(cfg: Config) -> list[tuple[int, float, float]]:
    """``(vehicle, magnitude m/s^2, duration s)`` of the held-out braking cases [ours]: every HDV
    directly ahead of a CAV at 4 and at 5 (= ``lead_brake`` by default) m/s^2 for 3 s, and the head
    at 5 m/s^2 for 8 s (to a standstill from 15 m/s)."""
    pc = cfg.platoon
    ahead = [j - 1 for j in pc.cavs if j - 1 >= 1 and j - 1 not in pc.cavs]
    return [(i, a, 3.0) for i in ahead for a in (4.0, 5.0)] + [(0, 5.0, 8.0)]


class CAVWatch:
    """A controller, unchanged, that also tracks per environment the smallest ``h = s - tau v`` and
    ``h_B`` (braking barrier, ``lead_brake`` of ``cfg.safety``) of every CAV's own spacing and the
    mean CAV spacing, over the steps it acts (the states ``0..T-1``)."""

    def __init__(self, inner: Controller, cfg: Config) -> None:
        self.inner = inner
        self.name = getattr(inner, "name", "controller")
        pc = cfg.platoon
        self._kw = {
            "tau": pc.tau,
            "a_min": pc.a_min,
            "lead_brake": cfg.safety.lead_brake_for(pc.a_min),
            "dt": pc.dt,
        }
        self.reset(1)

    def reset(self, batch_size: int) -> None:
        self.inner.reset(batch_size)
        self.min_h = torch.full((batch_size,), float("inf"), dtype=torch.float64)
        self.min_hB = self.min_h.clone()
        self.s_sum = torch.zeros(batch_size, dtype=torch.float64)
        self.steps = 0

    def act(self, view: CAVView) -> Tensor:
        s, v, vp = (x.to(torch.float64) for x in view.ego)
        self.min_h = torch.minimum(self.min_h, (s - self._kw["tau"] * v).amin(dim=1))
        self.min_hB = torch.minimum(self.min_hB, braking_h(s, v, vp, **self._kw).amin(dim=1))
        self.s_sum += s.mean(dim=1)
        self.steps += 1
        return self.inner.act(view)

    def stats(self) -> dict[str, Tensor]:
        out = dict(self.inner.stats())
        out.update(
            cav_min_h=self.min_h.clone(),
            cav_min_h_braking=self.min_hB.clone(),
            cav_mean_spacing=self.s_sum / max(self.steps, 1),
        )
        return out


def _stats(run: ControllerRun, env: int) -> dict[str, float]:
    """Episode ``env``'s relaxed steps and CAV minima of a run of a :class:`CAVWatch`."""
    return {
        "relaxed_steps": float(run.stat("relaxed_steps")[env]),
        "cav_min_h": float(run.stats["cav_min_h"][env]),
        "cav_min_h_braking": float(run.stats["cav_min_h_braking"][env]),
    }


def safe_set_sizes(cfg: Config) -> list[dict[str, float]]:
    """Spacing (m) each barrier needs at ``v = 15`` m/s with the vehicle ahead at ``15 - c``: the
    paper's ``tau v`` and the braking barrier's ``S_B`` (``lead_brake`` of ``cfg``, and 8 m/s^2)."""
    pc = cfg.platoon
    v = torch.full((len(CLOSING_SPEEDS),), 15.0, dtype=torch.float64)
    vl = v - torch.tensor(CLOSING_SPEEDS, dtype=torch.float64)
    b = cfg.safety.lead_brake_for(pc.a_min)
    S = braking_spacing(v, vl, tau=pc.tau, a_min=pc.a_min, lead_brake=b, dt=pc.dt)
    S8 = braking_spacing(v, vl, tau=pc.tau, a_min=pc.a_min, lead_brake=8.0, dt=pc.dt)
    return [
        {"closing_speed": c, "paper": pc.tau * 15.0, "braking": float(S[i]), "braking_lead8": float(S8[i])}
        for i, c in enumerate(CLOSING_SPEEDS)
    ]


def held_out_episodes(cfg: Config, vehicle: int) -> EpisodeSet:
    """The :func:`held_out_cases` of braking vehicle ``vehicle`` as episodes (native simulator)."""
    mine = [c for c in held_out_cases(cfg) if c[0] == vehicle]
    return EpisodeSet(
        ScenarioConfig(name="brake", vehicle=vehicle), len(mine),
        params={"magnitude": torch.tensor([c[1] for c in mine], dtype=torch.float64),
                "duration": torch.tensor([c[2] for c in mine], dtype=torch.float64)},
        backend="native",
    )


def held_out(cfg: Config, ctrls: Mapping[str, Controller]) -> dict[str, dict[str, dict[str, Any]]]:
    """``{case label: {method: {relaxed_steps, cav_min_h, cav_min_h_braking, collision}}}`` of
    :func:`held_out_cases`, one batched run per braking vehicle."""
    out: dict[str, dict[str, dict[str, Any]]] = {}
    cases = held_out_cases(cfg)
    for veh in sorted({c[0] for c in cases}):
        mine = [c for c in cases if c[0] == veh]
        watches = {n: CAVWatch(c, cfg) for n, c in ctrls.items()}
        runs = run_experiment(cfg, watches, held_out_episodes(cfg, veh))
        for i, (_, a, d) in enumerate(mine):
            label = f"{'head' if veh == 0 else f'vehicle {veh}'} brakes {a:g} m/s^2 for {d:g} s"
            out[label] = {name: {**_stats(r, i), "collision": bool(r.metrics["collision"][i])}
                          for name, r in runs.items()}
    return out


def gap_episodes(cfg: Config, seed: int) -> EpisodeSet:
    """:data:`GAP_ENVS` episodes of the training disturbance from ``seed``, the head noise drawn
    by the simulator over the run's batch (native simulator)."""
    sc = ScenarioConfig(name="training", head_noise_std=cfg.scenario.head_noise_std)
    return EpisodeSet(sc, GAP_ENVS, from_simulator=True, seed=seed, backend="native")


def equilibrium_gap(cfg: Config, ctrls: Mapping[str, Controller]) -> dict[str, dict[str, float]]:
    """Mean CAV spacing (m), CAV time headway (s), AAVE and return on the training disturbance
    (:data:`GAP_SEEDS` x :data:`GAP_ENVS` episodes each; all controllers in one run per seed: the
    same head-noise law, not the same realisations)."""
    acc: dict[str, dict[str, list[Tensor]]] = {n: {} for n in ctrls}
    for seed in GAP_SEEDS:
        runs = run_experiment(cfg, {n: CAVWatch(c, cfg) for n, c in ctrls.items()}, gap_episodes(cfg, seed))
        for name, r in runs.items():
            vals = {
                "mean_spacing": r.stats["cav_mean_spacing"],
                "avg_time_headway": r.metrics["avg_time_headway"],
                "aave": r.metrics["aave"],
                "episode_return": r.metrics["episode_return"],
            }
            for k, t in vals.items():
                acc[name].setdefault(k, []).append(t)
    return {n: {k: float(torch.cat(v).mean()) for k, v in d.items()} for n, d in acc.items()}


def grid_watch(cfg: Config, ctrls: Mapping[str, Controller]) -> dict[str, CAVWatch]:
    """The controllers wrapped in :class:`CAVWatch` (for :func:`~.regions.safety_regions`: read
    each wrapper's per-cell minima after the run)."""
    return {n: CAVWatch(c, cfg) for n, c in ctrls.items()}


def watch_cells(w: CAVWatch, shape: tuple[int, int]) -> dict[str, list[list[float]]]:
    """Per-cell CAV minima of a region run, ``[magnitude][duration]``."""
    return {
        "cav_min_h": w.min_h.reshape(shape).tolist(),
        "cav_min_h_braking": w.min_hB.reshape(shape).tolist(),
    }


@dataclass
class BrakingRuns:
    """The simulations of the section (:func:`braking_runs`), before anything reads the paper's own
    regions: per scenario ``cases[k][method]``, the sine table, the held-out braking cases, the
    variants' ``regions[scenario][variant]`` records (with the CAVs' own minima per cell), the
    equilibrium gap, the case-study figures and the seconds of each part."""

    cases: dict[int, dict[str, CaseMetrics]]
    sine: dict[str, dict[str, float]]
    held: dict[str, dict[str, dict[str, Any]]]
    regions: dict[str, dict[str, dict[str, Any]]]
    gap: dict[str, dict[str, float]]
    figures: list[Path]
    times: dict[str, float]


def braking_runs(cfg: Config, ctrls: Mapping[str, Controller], grid: int, fig_dir: Path) -> BrakingRuns:
    """Every simulation of the module doc for ``ctrls`` (registry ids: the paper M4/M5 and their
    braking variants); independent of the rest of ``reproduce`` (a job of its own there)."""
    four = [m for pair in PAIRS for m in pair]
    first = min(cfg.platoon.cavs)
    figs: list[Path] = []
    lap = Laps()

    cases = {}
    for k, scen, focus in ((1, "brake", first), (2, "hdv-accel", int(cfg.scenario.vehicle or 5))):
        case = run_case(cfg, scen, {m: CAVWatch(ctrls[m], cfg) for m in four}, focus=focus)  # type: ignore[misc]
        cases[k] = {m: case.metrics(m) for m in four}
        figs += plot_case(case, cfg, fig_dir, f"braking_scenario{k}")
    lap("case_studies")
    sine = sine_table(cfg, {m: ctrls[m] for m in four})  # Table I of the four (own run)
    lap("sine_table")
    held = held_out(cfg, {m: ctrls[m] for m in four})
    lap("held_out")
    regions: dict[str, dict[str, dict[str, Any]]] = {}
    for scen in REGION_SCENARIOS:
        (mlo, mhi), (dlo, dhi) = DEFAULT_RANGES[scen]
        mags = torch.linspace(mlo, mhi, grid, dtype=torch.float64)
        durs = torch.linspace(dlo, dhi, grid, dtype=torch.float64)
        watches = grid_watch(cfg, {v: ctrls[v] for v in VARIANTS})
        regs = safety_regions(cfg, dict(watches), scen, mags, durs)  # type: ignore[arg-type]
        regions[scen] = {v: {**r.to_json(), **watch_cells(watches[v], (grid, grid))} for v, r in regs.items()}
    lap("regions")
    gap = equilibrium_gap(cfg, {m: ctrls[m] for m in four})
    lap("equilibrium_gap")
    return BrakingRuns(cases, sine, held, regions, gap, figs, lap.times)
