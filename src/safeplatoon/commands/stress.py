"""``safeplatoon stress``: randomized safety-critical episodes for several controllers in one
batched run (:func:`safeplatoon.evaluation.stress.stress_test`), written as ``stress.json``
(keyed by controller), ``stress.csv`` (one row per episode and controller), ``run.json`` (the
settings) and ``stress.png`` (the rates with their intervals). ``--backend sumo``: the HDVs driven
by SUMO (:mod:`safeplatoon.backends.sumo`), the same files."""

from __future__ import annotations

import csv

from ..backends.dispatch import check_backend, with_backend
from ..config import Config, ConfigError
from ..conformal import load_predictor
from ..evaluation.stress import stress_run_config, stress_test
from ..evaluation.stress_draws import check_stress
from ..evaluation.stress_results import CSV_COLUMNS
from ..methods import resolve_method
from ..plotting import draw_stress_summary
from ..presets import with_drivers
from ..runtime.io import atomic_open, check_staged_output, staged_output, write_json
from .common import check_barrier_applies, check_escape_applies, resolve, under_config
from .regions import build_controllers, parse_controllers


def check_stress_backend(cfg: Config) -> None:
    """:func:`~safeplatoon.backends.dispatch.check_backend` at the episodes' length
    (``stress.steps``, which replaces ``platoon.steps`` in a stress run): a lane too short for
    them is refused naming ``stress.steps``."""
    try:
        check_backend(stress_run_config(cfg))
    except ConfigError as err:
        msg = str(err)
        if msg.startswith("field 'platoon.steps'"):
            raise ConfigError("field 'stress.steps'" + msg[len("field 'platoon.steps'"):]) from None
        raise


def stress_command(
    *,
    controllers: str,
    drivers: str | None,
    scenario: str | None,
    episodes: int | None,
    seed: int | None,
    predictor: str | None,
    config_file: str | None,
    out: str,
    backend: str | None = None,
    cav_barrier: str | None = None,
    escape_tau: float | None = None,
    progress: bool = True,
) -> None:
    """Validate everything (controllers, population, backend, ranges, episode count, predictor
    file, output folder), then run and write the files of the module docstring into ``out``."""
    cfg = resolve(
        config_file,
        seed=seed,
        **{"stress.scenario": scenario, "stress.episodes": episodes, "mappo.predictor_file": predictor,
           "safety.cav_barrier": cav_barrier, "safety.escape_tau": escape_tau},
    )
    cfg = with_backend(with_drivers(cfg, drivers), backend)
    check_stress(cfg)
    check_stress_backend(cfg)
    # --cav-barrier: m4/m5 run their variant trained with it (m5 -> m5-braking, the result keys)
    # the one lookup of each --controllers name (with --cav-barrier)
    methods = [resolve_method(n, cav_barrier, "controllers") for n in parse_controllers(controllers)]
    names = [m.id for m in methods]
    if len(set(names)) != len(names):
        raise ConfigError(f"field 'controllers': got {controllers!r}; names must be distinct")
    check_barrier_applies(cav_barrier, methods)  # none of them has a layer: the flag would do nothing
    check_escape_applies(cfg, [m.cav_barrier for m in (under_config(x, cfg) for x in methods) if m.layer])
    if predictor is not None:
        load_predictor(predictor, cfg.platoon)  # refuses a missing / foreign / corrupt file now
    ctrls = build_controllers(methods, cfg)  # refuses unavailable controllers
    check_staged_output(out)
    if not any(True for _ in ctrls):
        raise ConfigError("field 'controllers': at least one controller")
    # ---- all input validated: work starts here
    sc = cfg.stress
    seed_used = sc.seed if sc.seed is not None else cfg.seed
    res = stress_test(cfg, ctrls, seed=seed_used, progress=progress)
    summary = res.to_json(sc, seed_used)
    with staged_output(out) as st:
        write_json(st / "stress.json", summary)
        with atomic_open(st / "stress.csv") as fh:
            w = csv.writer(fh)
            w.writerow(CSV_COLUMNS)
            w.writerows(res.rows())
        write_json(st / "run.json", {
            "population": cfg.drivers.population,
            "backend": cfg.backend,
            **({"sumo": cfg.sumo.model_dump(mode="json")} if cfg.backend == "sumo" else {}),
            "predictor_file": cfg.mappo.predictor_file or "default.pt (shipped)",
            "seed": seed_used,
            "stress": sc.model_dump(mode="json"),
            "v2v": cfg.v2v.model_dump(mode="json"),
            "controllers": names,
            "wall_s": round(res.seconds, 3),
            "episodes_per_s": round(sc.episodes * len(names) / max(res.seconds, 1e-9), 1),
        })
        draw_stress_summary(summary, f"stress: {sc.scenario}, drivers {cfg.drivers.population}, "
                            f"N = {sc.episodes}", st / "stress.png", level=sc.confidence)
    line = ", ".join(
        f"{n}: collisions {s['collision_rate']:.3f} [{s['collision_ci'][0]:.3f}, {s['collision_ci'][1]:.3f}]"
        f" violations {s['violation_rate']:.3f}"
        for n, s in summary.items()
    )
    on = "" if cfg.backend == "native" else f", {cfg.backend}"
    print(f"stress {sc.scenario} ({cfg.drivers.population}{on}, {sc.episodes} episodes, "
          f"{res.seconds:.1f} s): {line} -> {out}")
