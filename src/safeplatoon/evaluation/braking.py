"""The braking-aware CAV barrier beside the paper's (issue 12): what ``reproduce`` adds in its
section "A braking-aware barrier", its extra rows and its extra claims.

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

The claims are the issue's expectations, each a :class:`~.claims.ClaimResult` with its test; they
are checked, not assumed (``paper``: not in the paper).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from ..config import Config, ScenarioConfig
from ..controllers import Controller
from ..methods import BARRIER_VARIANTS, REGISTRY
from ..safety.barriers import braking_h, braking_spacing
from ..view import CAVView
from .case_studies import CaseMetrics, plot_case, run_case, sine_table
from .claims import H_TOL, ClaimResult
from .experiment import ControllerRun, EpisodeSet, run_experiment
from .figures import training_summary
from .regions import DEFAULT_RANGES, Region, plot_regions, safety_regions

PAIRS: tuple[tuple[str, str], ...] = tuple(
    (base, var) for (base, barrier), var in BARRIER_VARIANTS.items() if barrier == "braking"
)
"""``(paper method, its braking variant)`` from the registry: ``(m4, m4-braking), (m5, m5-braking)``."""
VARIANTS: tuple[str, ...] = tuple(v for _, v in PAIRS)
CLOSING_SPEEDS: tuple[float, ...] = (0.0, 1.0, 2.0, 3.0, 5.0)  # m/s, v - v_l at v = 15 m/s [ours]
GAP_SEEDS: tuple[int, ...] = (1001,)  # an unseen seed (the policies README's first test seed) [ours]
GAP_ENVS = 50  # episodes per controller and seed (one batched run: reproduce's time budget) [ours]
NOT_IN_PAPER = "not in the paper (issue 12 expectation)"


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
class BrakingEvidence:
    """What the braking claims are checked on (all keyed by registry id)."""

    case1: Mapping[str, CaseMetrics]  # the four in scenario 1 (stats with cav_min_h)
    case2: Mapping[str, CaseMetrics]
    held_out: Mapping[str, Mapping[str, Mapping[str, Any]]]
    regions: Mapping[str, Mapping[str, Mapping[str, Any]]]  # regions.json-like, variants with cav minima
    gap: Mapping[str, Mapping[str, float]]
    training: Mapping[str, Mapping[str, Any]] | None


def _claim(id: str, text: str, measured: dict[str, Any], ok: bool | None, test: str) -> dict[str, Any]:
    return ClaimResult(
        id, text, NOT_IN_PAPER, measured, test, bool(ok) if ok is not None else False, ok is not None
    ).to_json()


def _flat(x: list[list[float]]) -> list[float]:
    return [y for row in x for y in row]


def braking_claims(ev: BrakingEvidence) -> list[dict[str, Any]]:
    """The issue's expectations as ``claims.json`` records (appended after the paper's claims)."""
    out = []
    ok1 = all(
        ev.case1[v].stats["relaxed_steps"] == 0 and ev.case1[v].stats["cav_min_h"] >= -H_TOL for v in VARIANTS
    )
    meas1 = {
        f"{m}_{k}": ev.case1[m].stats[k]
        for m in [*VARIANTS, *(b for b, _ in PAIRS)]
        for k in ("relaxed_steps", "cav_min_h")
    }
    out.append(
        _claim(
            "braking_sc1_no_relaxation",
            "Braking barrier, scenario 1: no relaxed step and every CAV's h >= 0 at every step "
            "(M4- and M5-braking; the paper-barrier M4/M5 beside).",
            meas1,
            ok1,
            "relaxed steps == 0 and CAV min h >= -1e-9 m for m4-braking, m5-braking",
        )
    )
    hv = {
        f"{lab} / {v}": {"relaxed_steps": r[v]["relaxed_steps"], "cav_min_h": r[v]["cav_min_h"]}
        for lab, r in ev.held_out.items()
        for v in VARIANTS
    }
    hp = {f"{lab} / {b}": r[b]["relaxed_steps"] for lab, r in ev.held_out.items() for b, _ in PAIRS}
    ok2 = all(x["relaxed_steps"] == 0 and x["cav_min_h"] >= -H_TOL for x in hv.values()) if hv else None
    out.append(
        _claim(
            "braking_held_out_no_relaxation",
            "Braking barrier, held-out braking (each HDV ahead of a CAV at 4 and 5 m/s^2 for 3 s, "
            "the head at 5 m/s^2 for 8 s): no relaxed step and CAV h >= 0 at every step.",
            {"braking": hv, "paper_relaxed_steps": hp},
            ok2,
            "relaxed steps == 0 and CAV min h >= -1e-9 m in every case, both variants",
        )
    )
    grid = ev.regions.get("brake", {})
    if all(v in grid for v in VARIANTS):
        rel = {v: sum(_flat(grid[v]["relaxed_steps"])) for v in VARIANTS}
        mh = {v: min(_flat(grid[v]["cav_min_h"])) for v in VARIANTS}
        bad = {
            v: sum(
                1
                for r, h in zip(_flat(grid[v]["relaxed_steps"]), _flat(grid[v]["cav_min_h"]), strict=True)
                if r > 0 or h < -H_TOL
            )
            for v in VARIANTS
        }
        meas3 = {
            "cells": grid[VARIANTS[0]]["cells"],
            "relaxed_steps_total": rel,
            "cav_min_h": mh,
            "cells_failing": bad,
            "paper_relaxed_steps_total": {
                b: sum(_flat(grid[b]["relaxed_steps"])) for b, _ in PAIRS if b in grid
            },
        }
        ok3: bool | None = all(n == 0 for n in bad.values())
    else:
        meas3, ok3 = {}, None
    out.append(
        _claim(
            "braking_brake_grid_no_relaxation",
            "Braking barrier, every cell of the brake-region grid: no relaxed step and CAV h >= 0 "
            "at every step.",
            meas3,
            ok3,
            "no cell with a relaxed step or CAV min h < -1e-9 m, m4-braking and m5-braking",
        )
    )
    if all(k in grid for k in ("m1", "m5", "m5-braking")):
        fr = {k: grid[k]["safe_cells"] / grid[k]["cells"] for k in ("m1", "m5", "m5-braking")}
        ok4: bool | None = fr["m5-braking"] - fr["m5"] > fr["m1"] - fr["m5-braking"]
        meas4: dict[str, Any] = {f"{k}_safe_fraction": v for k, v in fr.items()}
        meas4 |= {f"{k}_safe_cells": grid[k]["safe_cells"] for k in ("m1", "m5", "m5-braking")}
    else:
        meas4, ok4 = {}, None
    out.append(
        _claim(
            "braking_brake_region_near_full",
            "Braking barrier: M5-braking's brake region approaches the full grid (M1's).",
            meas4,
            ok4,
            "M5-braking closes more than half of the gap between M5's safe fraction and M1's",
        )
    )
    g2 = ev.regions.get("hdv-accel", {})
    if "m5" in g2 and "m5-braking" in g2:
        a, b = _flat(g2["m5"]["safe"]), _flat(g2["m5-braking"]["safe"])
        lost = sum(1 for x, y in zip(a, b, strict=True) if x and not y)
        gained = sum(1 for x, y in zip(a, b, strict=True) if y and not x)
        meas5: dict[str, Any] = {
            "m5_safe_cells": sum(a),
            "m5_braking_safe_cells": sum(b),
            "lost": lost,
            "gained": gained,
        }
        ok5: bool | None = lost == 0
    else:
        meas5, ok5 = {}, None
    out.append(
        _claim(
            "braking_sc2_no_cells_lost",
            "Braking barrier, scenario 2 grid: M5-braking loses no safe cell of M5's.",
            meas5,
            ok5,
            "no cell safe for M5 and unsafe for M5-braking",
        )
    )
    if "m5" in ev.gap and "m5-braking" in ev.gap:
        p, q = ev.gap["m5"], ev.gap["m5-braking"]
        meas6 = {
            "m5_mean_spacing": p["mean_spacing"],
            "m5_braking_mean_spacing": q["mean_spacing"],
            "m5_avg_time_headway": p["avg_time_headway"],
            "m5_braking_avg_time_headway": q["avg_time_headway"],
            "m5_return": p["episode_return"],
            "m5_braking_return": q["episode_return"],
        }
        ok6: bool | None = q["mean_spacing"] > p["mean_spacing"]
    else:
        meas6, ok6 = {}, None
    out.append(
        _claim(
            "braking_equilibrium_gap_price",
            "Braking barrier: the price is a larger equilibrium gap (training disturbance, "
            f"{len(GAP_SEEDS) * GAP_ENVS} unseen episodes).",
            meas6,
            ok6,
            "mean CAV spacing M5-braking > M5 (the size of the difference is the price)",
        )
    )
    if ev.training is not None:
        tr = {v: ev.training.get(v, {}) for v in VARIANTS}
        out.append(
            _claim(
                "braking_training_converges",
                "The braking variants' MAPPO training converges within 450 episodes.",
                tr,
                all(bool(t.get("converged")) for t in tr.values()),
                "last 10% of updates: mean return within 5% of the total gain of the preceding 10%",
            )
        )
    return out


@dataclass
class BrakingSection:
    """What ``reproduce`` adds: ``claims`` (appended to claims.json); ``table``: the sine table
    (Table I) of the paper-barrier M4/M5 and their braking variants (table_braking.csv);
    ``regions[scenario][variant]`` (added to regions.json); ``cases`` (cases.json key ``braking``);
    the report section's ``lines`` and its ``figures``."""

    claims: list[dict[str, Any]]
    table: dict[str, dict[str, float]]
    regions: dict[str, dict[str, dict[str, Any]]]
    cases: dict[str, Any]
    lines: list[str]
    figures: list[Path]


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
    times: dict[str, float] = {}
    t0 = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal t0
        times[name] = round(time.perf_counter() - t0, 2)
        t0 = time.perf_counter()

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
    for scen in ("brake", "hdv-accel"):
        (mlo, mhi), (dlo, dhi) = DEFAULT_RANGES[scen]
        mags = torch.linspace(mlo, mhi, grid, dtype=torch.float64)
        durs = torch.linspace(dlo, dhi, grid, dtype=torch.float64)
        watches = grid_watch(cfg, {v: ctrls[v] for v in VARIANTS})
        regs = safety_regions(cfg, dict(watches), scen, mags, durs)  # type: ignore[arg-type]
        regions[scen] = {v: {**r.to_json(), **watch_cells(watches[v], (grid, grid))} for v, r in regs.items()}
    lap("regions")
    gap = equilibrium_gap(cfg, {m: ctrls[m] for m in four})
    lap("equilibrium_gap")
    return BrakingRuns(cases, sine, held, regions, gap, figs, times)


def braking_finish(
    cfg: Config,
    runs: BrakingRuns,
    paper_regions: Mapping[str, Mapping[str, Mapping[str, Any]]],
    grid: int,
    fig_dir: Path,
    logs: Mapping[str, Path] | None,
) -> BrakingSection:
    """The section from its :func:`braking_runs`, beside reproduce's own ``paper_regions``
    (regions.json: the M1 and paper-barrier grids are not rerun): the region figures, the claims,
    the report lines."""
    figs = list(runs.figures)
    for scen, recs in runs.regions.items():
        shown = {
            m: _region(recs[m] if m in recs else paper_regions[scen][m])
            for m in ("m1", "m5", "m5-braking")
            if m in recs or m in paper_regions[scen]
        }
        figs.append(plot_regions(shown, scen, fig_dir / f"braking_regions_{scen}.png"))
    merged = {s: {**paper_regions.get(s, {}), **runs.regions[s]} for s in runs.regions}
    training = training_summary(logs) if logs is not None else None
    ev = BrakingEvidence(runs.cases[1], runs.cases[2], runs.held, merged, runs.gap, training)
    claims = braking_claims(ev)
    sizes = safe_set_sizes(cfg)
    lines = _report_lines(cfg, ev, runs.sine, sizes, claims, grid)
    out_cases = {f"scenario{k}": {m: v.to_json() for m, v in c.items()} for k, c in runs.cases.items()}
    out_cases |= {
        "held_out": runs.held,
        "equilibrium_gap": runs.gap,
        "safe_set_spacing_at_15": sizes,
        "timings_s": runs.times,
    }
    return BrakingSection(claims, runs.sine, runs.regions, out_cases, lines, figs)


def braking_section(
    cfg: Config,
    ctrls: Mapping[str, Controller],
    paper_regions: Mapping[str, Mapping[str, Mapping[str, Any]]],
    grid: int,
    fig_dir: Path,
    logs: Mapping[str, Path] | None,
) -> BrakingSection:
    """Run everything of the module doc for ``ctrls`` (registry ids: M1, the paper M4/M5 and their
    braking variants), beside reproduce's own ``paper_regions``: :func:`braking_runs`, then
    :func:`braking_finish`."""
    return braking_finish(cfg, braking_runs(cfg, ctrls, grid, fig_dir), paper_regions, grid, fig_dir, logs)


def _region(d: Mapping[str, Any]) -> Region:
    """A :class:`~.regions.Region` back from its regions.json record (for the figure)."""
    t = torch.tensor
    return Region(
        t(d["magnitudes"]), t(d["durations"]), t(d["safe"]).bool(), t(d["min_h"]), t(d["relaxed_steps"])
    )


def _f(x: Any, nd: int = 2) -> str:
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        return f"{x:.{nd}f}"
    return str(x)


def _report_lines(
    cfg: Config,
    ev: BrakingEvidence,
    sine: Mapping[str, Mapping[str, float]],
    sizes: list[dict[str, float]],
    claims: list[dict[str, Any]],
    grid: int,
) -> list[str]:
    pc = cfg.platoon
    b = cfg.safety.lead_brake_for(pc.a_min)
    four = [m for pair in PAIRS for m in pair]
    L = [
        "## A braking-aware barrier\n",
        "Not in the paper (issue 12). The paper's CAV barrier `h = s - tau v` ignores the actuator limit: "
        "once the closing speed is more than full braking absorbs within `tau`, no admissible "
        "acceleration meets its row and the layer relaxes it. The braking barrier "
        "`h_B = min_m (s_m - tau e_m)` over the worst-case continuation (the ego at `a_min`, the vehicle "
        f"ahead at `-lead_brake` = -{b:g} m/s^2, forward Euler with clip and velocity floor; "
        "`safety/barriers.py`) keeps its row feasible at every state of its set, and `h_B >= 0` implies "
        "`h >= 0`. M4- and M5-braking are trained with it (same budget and settings as M4/M5; "
        "`data/policies/README.md`). Every number below is measured; the claims are the issue's "
        "expectations, checked.\n",
        "| claim | measured | holds |",
        "| --- | --- | --- |",
    ]
    for c in claims:
        meas = c["measured"]
        short = (
            ", ".join(f"{k}={_f(v)}" for k, v in meas.items() if not isinstance(v, dict))
            if isinstance(meas, dict)
            else ""
        )
        L.append(
            f"| {c['claim']} | {short or 'see claims.json'} | {'**yes**' if c['reproduced'] else 'no'} |"
        )
    L += [
        "",
        "**Headway and AAVE with each barrier** (Table I sine; scenario 1; training disturbance, "
        f"{len(GAP_SEEDS) * GAP_ENVS} unseen episodes)\n",
        "| method | sine TH (s) | sine AAVE (m/s) | sc. 1 TH (s) | sc. 1 AAVE (m/s) | training: mean CAV "
        "spacing (m) | training TH (s) | training return |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for m in four:
        row = sine[m]
        c1, g = ev.case1[m], ev.gap[m]
        L.append(
            f"| {label(m)} | {row['avg_time_headway']:.2f} | {row['aave']:.2f} | {c1.avg_time_headway:.2f} "
            f"| {c1.aave:.2f} | {g['mean_spacing']:.2f} | {g['avg_time_headway']:.2f} | "
            f"{g['episode_return']:.3f} |"
        )
    L += [
        "",
        "**Size of the safe set**: the spacing each barrier needs at 15 m/s (m), vehicle ahead at "
        "15 - closing speed\n",
        "| closing speed (m/s) | paper `tau v` | braking `S_B` (lead_brake "
        f"{b:g}) | braking `S_B` (lead_brake 8) |",
        "| --- | --- | --- | --- |",
    ]
    for r in sizes:
        L.append(
            f"| {r['closing_speed']:g} | {r['paper']:.2f} | {r['braking']:.2f} | {r['braking_lead8']:.2f} |"
        )
    L += [
        "",
        "**Relaxed steps and CAV minimum h** (CAVs' own `h = s - tau v`, every step they act)\n",
        "| case | " + " | ".join(m.upper() for m in four) + " |",
        "| --- " * (len(four) + 1) + "|",
    ]
    for lab, cs in (("scenario 1", ev.case1), ("scenario 2", ev.case2)):
        L.append(
            f"| {lab} | "
            + " | ".join(
                f"{cs[m].stats.get('relaxed_steps', 0.0):.0f} / {cs[m].stats['cav_min_h']:.2f}" for m in four
            )
            + " |"
        )
    for lab, r in ev.held_out.items():
        L.append(
            f"| {lab} | "
            + " | ".join(f"{r[m]['relaxed_steps']:.0f} / {r[m]['cav_min_h']:.2f}" for m in four)
            + " |"
        )
    for scen in ("brake", "hdv-accel"):
        g = ev.regions.get(scen, {})
        cells = [
            f"{sum(_flat(g[m]['relaxed_steps'])):.0f} / "
            + (f"{min(_flat(g[m]['cav_min_h'])):.2f}" if "cav_min_h" in g[m] else "n/a")
            if m in g
            else "n/a"
            for m in four
        ]
        L.append(f"| {scen} grid {grid} x {grid} (total, min) | " + " | ".join(cells) + " |")
    L += [
        "",
        "Entries: relaxed steps / min CAV h (m). The paper-barrier grids report no CAV-only minimum "
        "(n/a): their `min_h` in regions.json covers every vehicle at or behind the first CAV.",
        "",
        f"**Regions** ({grid} x {grid}): safe cells",
    ]
    for scen in ("brake", "hdv-accel"):
        g = ev.regions.get(scen, {})
        L.append(
            f"- {scen}: "
            + ", ".join(f"{m.upper()} {g[m]['safe_cells']}/{g[m]['cells']}" for m in ("m1", *four) if m in g)
        )
    L += [
        "",
        "![scenario 1 h, both barriers](figures/braking_scenario1_h.png)\n",
        "![brake regions, M1, M5, M5-braking](figures/braking_regions_brake.png)\n",
        "![hdv-accel regions, M1, M5, M5-braking](figures/braking_regions_hdv-accel.png)\n",
    ]
    return L


def label(method: str) -> str:
    return REGISTRY[method].label
