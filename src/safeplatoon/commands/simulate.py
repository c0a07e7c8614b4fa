"""``safeplatoon simulate``: one platoon, one scenario, one controller -> CSV + JSON (+ PNGs)."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import torch

from ..backends.dispatch import run_backend, with_backend
from ..config import Config, ConfigError, parse_cavs
from ..evaluation.controllers import check_checkpoint, make_controller
from ..loop.metrics import cbf_h
from ..loop.rollout import RunResult
from ..methods import UNLAYERED, Method, resolve_method
from ..platoon.scenarios import make_scenario
from ..presets import with_drivers
from ..runtime.io import atomic_open, check_staged_output, staged_output, write_json
from .common import check_barrier_applies, check_escape_applies, check_simulate_size, resolve, under_config


def metrics_to_json(res: RunResult, env: int = 0) -> dict[str, Any]:
    """Metrics of environment ``env`` as plain JSON values."""
    out: dict[str, Any] = {}
    for k, v in res.metrics.items():
        x = v[env].item()
        out[k] = bool(x) if v.dtype == torch.bool else x
    fct = out["first_collision_time"]
    out["first_collision_time"] = None if fct < 0 else round(fct, 9)
    relaxed = res.stats.get("relaxed_steps")
    out["relaxed_steps"] = int(relaxed[env].item()) if relaxed is not None else 0
    for k, v in res.stats.items():
        if k != "relaxed_steps":
            out[k] = v[env].item()
    return out


def trajectory_rows(res: RunResult, cfg: Config, env: int = 0) -> list[list[Any]]:
    tr = res.trajectory
    assert tr is not None
    pc = cfg.platoon
    s = tr.s[:, env].tolist()
    v = tr.v[:, env].tolist()
    a = tr.a[:, env].tolist()
    kinds = ["head"] + ["cav" if i in pc.cavs else "hdv" for i in range(1, pc.n + 1)]
    rows: list[list[Any]] = []
    for k in range(len(s)):
        t = round(k * pc.dt, 10)
        rows.append([t, 0, "head", "", v[k][0], a[k][0], ""])
        for i in range(1, pc.n + 1):
            si = s[k][i - 1]
            rows.append([t, i, kinds[i], si, v[k][i], a[k][i], cbf_h(si, v[k][i], pc.tau)])
    return rows


def write_trajectory_csv(path: Path, rows: list[list[Any]]) -> None:
    with atomic_open(path) as fh:
        w = csv.writer(fh)
        w.writerow(["t", "vehicle", "kind", "s", "v", "a", "h"])
        w.writerows(rows)


def simulate_command(
    *, scenario: str | None, magnitude: float | None, duration: float | None,
    start: float | None, vehicle: int | None, period: float | None, trace: str | None,
    speed: float | None = None,
    controller: str, checkpoint: str | None, steps: int | None, seed: int | None,
    safety: str | None = None,
    n_vehicles: int | None, cavs: str | None, config_file: str | None, plot: bool, out: str,
    animate: bool = False, backend: str | None = None, drivers: str | None = None,
    cav_barrier: str | None = None, escape_tau: float | None = None,
) -> None:
    # --cav-barrier: the layer's CAV barrier, and for m4/m5 their variant trained with it (registry)
    # the one lookup of the user's --controller (with --cav-barrier); below it a Method
    method = resolve_method(controller, cav_barrier, "controller")
    cfg = resolve(
        config_file,
        **{
            "scenario.name": scenario, "scenario.magnitude": magnitude,
            "scenario.duration": duration, "scenario.start": start, "scenario.vehicle": vehicle,
            "scenario.period": period, "scenario.speed": speed, "scenario.trace": trace,
            "platoon.steps": steps,
            "seed": seed, "platoon.n": n_vehicles,
            "platoon.cavs": parse_cavs(cavs) if cavs is not None else None,
            "safety.mode": safety, "safety.cav_barrier": cav_barrier, "safety.escape_tau": escape_tau,
        },
    )
    # refuses an unknown population, a missing SUMO extra or a bad sumo section now
    cfg = with_backend(with_drivers(cfg, drivers), backend)
    sc = cfg.safety
    own = method.layer  # the method's own layer (m3-m5), None for m1, m2
    if own is not None and safety not in (None, "none"):
        raise ConfigError(
            f"field 'safety': controller {method.id} carries its own {own} layer; "
            f"--safety applies to {', '.join(UNLAYERED)}"
        )
    check_barrier_applies(cav_barrier, [method], sc.mode)  # m1/m2 without a layer: refused
    eff = under_config(method, cfg)
    check_escape_applies(cfg, [eff.cav_barrier] if eff.layer
                         else [sc.cav_barrier] if sc.mode != "none" else [])
    safety_mode = own or sc.mode
    ck = check_checkpoint(checkpoint)
    ctrl = make_controller(under_config(method, cfg), cfg, ck)
    if own is None and sc.enabled:
        from ..safety import with_safety  # deferred: the numba QP solver loads only with a layer

        ctrl = with_safety(ctrl, cfg, sc)  # builds the layer: refuses a bad layout / k now
    check_simulate_size(cfg)
    make_scenario(cfg.scenario, cfg.platoon, 1)  # refuses a bad scenario (a replay trace too short) now
    check_staged_output(out)  # the raw string: "" is refused, not read as "."
    # ---- the config is validated; run() refuses a bad scenario (e.g. a replay trace) before its
    # first step, and nothing is written before it returns
    res = run_backend(cfg, ctrl, batch_size=1, record=True)
    with staged_output(out) as out_dir:  # published as a whole at the end (safeplatoon.runtime.io)
        _write(res, cfg, method, safety_mode, out_dir, plot=plot, animate=animate,
               cav_barrier=cav_barrier)
    if own is None and sc.mode == "coop-cp":
        print("note: coop-cp without a calibrated conformal predictor: the default last-acceleration "
              "predictor gives bound C = 0, so E_con = 0 (same as coop)")
    m = metrics_to_json(res)
    print(
        f"{method.id} on {cfg.scenario.name}: collision={m['collision']} "
        f"min_h={m['min_h']:.3f} aave={m['aave']:.3f} fuel={m['fuel_rate']:.3f} mL/s -> {Path(out)}"
    )


def _write(
    res: RunResult, cfg: Config, method: Method, safety_mode: str, out_dir: Path, *,
    plot: bool, animate: bool, cav_barrier: str | None = None,
) -> None:
    """Every file of ``simulate`` into ``out_dir`` (the staging folder)."""
    controller = method.id
    write_trajectory_csv(out_dir / "trajectory.csv", trajectory_rows(res, cfg))
    metrics = metrics_to_json(res)
    metrics.update({"controller": controller, "scenario": cfg.scenario.name, "steps": cfg.platoon.steps})
    if cfg.backend != "native":
        metrics["backend"] = f"{cfg.backend} ({cfg.sumo.hdv_model} HDVs)"
    metrics["safety"] = safety_mode
    if cav_barrier is not None or cfg.safety.cav_barrier != "paper":  # (default runs: the same keys)
        metrics["cav_barrier"] = method.cav_barrier if method.layer else cfg.safety.cav_barrier
    write_json(out_dir / "metrics.json", metrics)
    write_json(out_dir / "config.json", cfg.model_dump(mode="json"))
    if plot:
        from ..plotting import plot_trajectory  # deferred: matplotlib loads only for --plot

        assert res.trajectory is not None
        plot_trajectory(res.trajectory, cfg.platoon, out_dir)
    if animate:
        from ..plotting import animate_trajectory  # deferred: matplotlib loads only for --animate

        assert res.trajectory is not None
        animate_trajectory(res.trajectory, cfg.platoon, out_dir / "animation.gif", lanes=[controller],
                           title=f"{controller.upper()}, {cfg.scenario.name}")
