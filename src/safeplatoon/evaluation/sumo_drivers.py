"""Evaluation under SUMO drivers: the case studies and a randomized evaluation
of the benchmark methods with the HDVs driven by Eclipse SUMO, beside the native simulator.

Driver settings (:data:`SETTINGS`), every one with the same controllers, disturbances and steps:

- ``sumo-idm``: SUMO's IDM (``sumo.hdv_model: idm``; the IDM fields of each HDV, mapping in
  :mod:`safeplatoon.config.sumo`);
- ``sumo-krauss``: SUMO's Krauss at its default driver imperfection ``sigma = 0.5`` (random,
  seeded per episode: :func:`safeplatoon.backends.sumo.sumo_seed`);
- ``native-idm``: the native simulator with the same IDM drivers, semi-implicit (SUMO's update):
  the like-for-like comparison of ``sumo-idm`` (they agree to ~1e-13 m/s, ``tests/test_backends_sumo.py``);
- ``native-fvd``: the native simulator with the paper's FVD drivers (randomized evaluation only;
  its case studies are ``reproduce``'s own).

M3-M5 use the predictor calibrated on the drivers they meet (:func:`~safeplatoon.backends.dispatch.
with_backend`: ``sumo-idm.pt`` for both IDM settings, ``sumo-krauss.pt`` for Krauss,
``default.pt`` for FVD). The trained policies are the shipped ones (trained on FVD drivers).

Randomized evaluation (:func:`randomized`): ``episodes`` scenario-1 episodes (head brakes at
``-a`` for ``d`` s, then back) and as many scenario-2 episodes (HDV 5 accelerates at ``+a`` for
``d`` s), ``a`` and ``d`` drawn uniformly from the region ranges
(:data:`~safeplatoon.evaluation.regions.DEFAULT_RANGES`) by a generator seeded with ``seed``:
the same draws for every controller and setting (paired). Per controller: collision rate (any
vehicle at or behind the first CAV) and violation rate (``h < 0`` at some step there), each with
a Wilson score interval (:func:`~.statistics.wilson_interval` at :data:`Z95`, 95 %).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Any

import torch

from ..backends.dispatch import with_backend
from ..backends.sumo import SumoUnavailable, import_libsumo
from ..config import REGION_SCENARIOS, Config
from ..loop.controllers import Controller
from ..methods import BENCHMARK_WITH_LINEAR, REGISTRY, Method
from ..runtime.distributed import ray_session
from .case_studies import CaseMetrics, run_case
from .claims import DriverEvidence
from .controllers import make_controller
from .experiment import EpisodeSet, run_experiment
from .regions import DEFAULT_RANGES
from .statistics import wilson_interval

SETTINGS: tuple[str, ...] = ("sumo-idm", "sumo-krauss", "native-idm", "native-fvd")
# M1-M5 and the classical baseline (methods.BENCHMARK_WITH_LINEAR), the section's rows
METHODS: tuple[Method, ...] = tuple(REGISTRY[m] for m in BENCHMARK_WITH_LINEAR)
# standard normal 97.5 % quantile (two-sided 95 %) as this section has always written it: one ulp
# above statistics.normal_quantile(0.95); kept so that the section's intervals stay unchanged
Z95 = 1.959963984540054


@dataclass(frozen=True)
class SumoEvalConfig:
    """How much of it to run (``reproduce`` budgets it to about a minute on 2 cores)."""

    steps: int = 300  # [ours] 30 s: every disturbance of the ranges is over by 17 s (brake 2 x 8 s)
    episodes: int = 8  # [ours] randomized episodes per scenario, controller and setting
    workers: int = 2  # [ours] Ray tasks per SUMO batch (sumo.workers)
    seed: int = 2024  # [ours] the randomized disturbances' draws
    case_studies: bool = True


QUICK_EVAL = SumoEvalConfig(steps=40, episodes=1, workers=1)  # reproduce --quick (tests)


def setting_config(cfg: Config, setting: str, ev: SumoEvalConfig) -> Config:
    """``cfg`` for one driver setting (module docstring), ``platoon.steps = ev.steps``; the
    predictor lookup of :func:`~safeplatoon.backends.dispatch.with_backend`."""
    pc = cfg.platoon.model_copy(update={"steps": ev.steps})
    cfg = cfg.model_copy(update={"platoon": pc, "sumo": cfg.sumo.model_copy(update={"workers": ev.workers})})
    if setting == "native-fvd":
        return with_backend(cfg, "native")
    model = "krauss" if setting == "sumo-krauss" else "idm"
    cfg = cfg.model_copy(update={"sumo": cfg.sumo.model_copy(update={"hdv_model": model})})
    if setting.startswith("sumo-"):
        return with_backend(cfg, "sumo")
    # native-idm: the SUMO IDM drivers natively (same predictor as sumo-idm)
    pred = with_backend(cfg.model_copy(update={"backend": "sumo"}), None).mappo.predictor_file
    pc = pc.model_copy(update={"hdv_model": "idm", "integrator": "semi-implicit"})
    return cfg.model_copy(update={"platoon": pc, "backend": "native",
                                  "mappo": cfg.mappo.model_copy(update={"predictor_file": pred})})


def draws(ev: SumoEvalConfig, scenario: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Magnitudes and durations of the randomized episodes of ``scenario`` (seeded, paired)."""
    g = torch.Generator().manual_seed(ev.seed + (0 if scenario == "brake" else 1))
    (mlo, mhi), (dlo, dhi) = DEFAULT_RANGES[scenario]
    u = torch.rand(2, ev.episodes, generator=g, dtype=torch.float64)
    return mlo + (mhi - mlo) * u[0], dlo + (dhi - dlo) * u[1]


def randomized_episodes(cfg: Config, ev: SumoEvalConfig, scenario: str) -> EpisodeSet:
    """The randomized episodes of ``scenario`` (:func:`draws`) under ``cfg``'s backend."""
    mag, dur = draws(ev, scenario)
    return EpisodeSet(cfg.scenario.model_copy(update={"name": scenario}), ev.episodes,
                      params={"magnitude": mag, "duration": dur})


def randomized(cfg: Config, ctrls: dict[str, Controller], ev: SumoEvalConfig) -> dict[str, dict[str, Any]]:
    """Collision and violation rates per controller (module docstring), one stacked run per scenario."""
    hits: dict[str, list[torch.Tensor]] = {n: [] for n in ctrls}
    viol: dict[str, list[torch.Tensor]] = {n: [] for n in ctrls}
    for scen_name in REGION_SCENARIOS:
        for name, r in run_experiment(cfg, ctrls, randomized_episodes(cfg, ev, scen_name)).items():
            hits[name].append(r.metrics["collision"])
            viol[name].append(~r.metrics["h_nonnegative"])
    out: dict[str, dict[str, Any]] = {}
    for name in ctrls:
        k_c, k_v = int(torch.cat(hits[name]).sum()), int(torch.cat(viol[name]).sum())
        n = 2 * ev.episodes
        out[name] = {"episodes": n, "collisions": k_c, "collision_rate": k_c / n,
                     "collision_ci": wilson_interval(k_c, n, z=Z95),
                     "violations": k_v, "violation_rate": k_v / n,
                     "violation_ci": wilson_interval(k_v, n, z=Z95)}
    return out


def _case(cfg: Config, ctrls: dict[str, Controller]) -> tuple[dict[str, CaseMetrics], dict[str, CaseMetrics]]:
    c1 = run_case(cfg, "brake", ctrls, focus=min(cfg.platoon.cavs))
    c2 = run_case(cfg, "hdv-accel", ctrls, focus=int(cfg.scenario.vehicle or 5))
    return {m: c1.metrics(m) for m in c1.names}, {m: c2.metrics(m) for m in c2.names}


@dataclass
class SumoSection:
    """Everything of the report section: per setting its predictor, case metrics and rates."""

    settings: dict[str, dict[str, Any]]
    evidence: dict[str, DriverEvidence]
    config: SumoEvalConfig
    seconds: float

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"config": asdict(self.config), "seconds": round(self.seconds, 2)}
        for s, d in self.settings.items():
            out[s] = {
                "predictor": d["predictor"],
                **{k: {m: v.to_json() for m, v in d[k].items()} for k in ("case1", "case2") if k in d},
                "randomized": d["randomized"],
            }
        return out


def sumo_setting(cfg: Config, ev: SumoEvalConfig, setting: str,
                 methods: tuple[Method, ...] = METHODS) -> dict[str, Any]:
    """One driver setting of :data:`SETTINGS`: its predictor, case metrics (``case1``, ``case2``;
    not for ``native-fvd``) and randomized rates. A SUMO setting's batches run as ``ev.workers``
    Ray tasks in the caller's Ray session (one process without one)."""
    scfg = setting_config(cfg, setting, ev)
    ctrls = {m.id: make_controller(m, scfg, None) for m in methods}
    d: dict[str, Any] = {"predictor": scfg.mappo.predictor_file or "default.pt (shipped)"}
    if ev.case_studies and setting != "native-fvd":
        d["case1"], d["case2"] = _case(scfg, ctrls)
    d["randomized"] = randomized(scfg, ctrls, ev)
    return d


def sumo_section(settings: dict[str, dict[str, Any]], ev: SumoEvalConfig, seconds: float) -> SumoSection:
    """The section from its settings' :func:`sumo_setting` records (in :data:`SETTINGS` order)."""
    settings = {s: settings[s] for s in SETTINGS if s in settings}
    evidence = {s: DriverEvidence(d["case1"], d["case2"], d["randomized"])
                for s, d in settings.items() if "case1" in d}
    return SumoSection(settings, evidence, ev, seconds)


def under_sumo_drivers(cfg: Config, ev: SumoEvalConfig = SumoEvalConfig(),
                       methods: tuple[Method, ...] = METHODS) -> SumoSection:
    """Run every setting of :data:`SETTINGS` (SUMO ones in one Ray session of ``ev.workers``
    CPUs when above 1). Needs libsumo (:func:`~safeplatoon.backends.dispatch.check_backend`)."""
    t0 = time.perf_counter()
    settings: dict[str, dict[str, Any]] = {}
    if ev.workers > 1:
        with ray_session(num_cpus=ev.workers):
            for s in SETTINGS[:2]:
                settings[s] = sumo_setting(cfg, ev, s, methods)
    else:
        for s in SETTINGS[:2]:
            settings[s] = sumo_setting(cfg, ev, s, methods)
    for s in SETTINGS[2:]:
        settings[s] = sumo_setting(cfg, ev, s, methods)
    return sumo_section(settings, ev, time.perf_counter() - t0)


def _libsumo_installed() -> bool:
    try:
        import_libsumo()
    except SumoUnavailable:
        return False
    return True


def sumo_section_or_none(cfg: Config, ev: SumoEvalConfig) -> SumoSection | None:
    """:func:`under_sumo_drivers`, or ``None`` when libsumo is not installed (the report's note)."""
    return under_sumo_drivers(cfg, ev) if _libsumo_installed() else None


def sumo_setting_or_none(cfg: Config, ev: SumoEvalConfig, setting: str) -> dict[str, Any] | None:
    """:func:`sumo_setting`, or ``None`` when libsumo is not installed."""
    return sumo_setting(cfg, ev, setting) if _libsumo_installed() else None
