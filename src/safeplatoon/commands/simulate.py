"""``safeplatoon simulate``: one platoon, one scenario, one controller -> CSV + JSON (+ PNGs)."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import torch

from ..config import Config, ConfigError, parse_cavs, resolve_config
from ..evaluation.controllers import check_checkpoint, make_controller
from ..io import atomic_open, check_output_folder, write_json
from ..methods import METHOD_IDS, get_method, with_barrier
from ..metrics import cbf_h
from ..rollout import RunResult, run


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
    controller: str, checkpoint: str | None, steps: int | None, seed: int | None,
    safety: str | None = None,
    n_vehicles: int | None, cavs: str | None, config_file: str | None, plot: bool, out: str,
    animate: bool = False, cav_barrier: str | None = None,
) -> None:
    # --cav-barrier: the layer's CAV barrier, and for m4/m5 their variant trained with it (registry)
    controller = with_barrier(controller, cav_barrier, "controller")
    cfg = resolve_config(
        config_file,
        **{
            "scenario.name": scenario, "scenario.magnitude": magnitude,
            "scenario.duration": duration, "scenario.start": start, "scenario.vehicle": vehicle,
            "scenario.period": period, "scenario.trace": trace, "platoon.steps": steps,
            "seed": seed, "platoon.n": n_vehicles,
            "platoon.cavs": parse_cavs(cavs) if cavs is not None else None,
            "safety.mode": safety, "safety.cav_barrier": cav_barrier,
        },
    )
    sc = cfg.safety
    own = get_method(controller).layer  # the method's own layer (m3-m5), None for m1, m2
    if own is not None and safety not in (None, "none"):
        bare = ", ".join(m for m in METHOD_IDS if get_method(m).layer is None)
        raise ConfigError(
            f"field 'safety': controller {controller} carries its own {own} layer; "
            f"--safety applies to {bare}"
        )
    safety_mode = own or sc.mode
    ck = check_checkpoint(checkpoint)
    ctrl = make_controller(controller, cfg, ck)
    if own is None and sc.enabled:
        from ..safety import with_safety  # deferred: the numba QP solver loads only with a layer

        ctrl = with_safety(ctrl, cfg, sc)  # builds the layer: refuses a bad layout / k now
    out_dir = Path(out)
    check_output_folder(out_dir)
    # ---- the config is validated; run() refuses a bad scenario (e.g. a replay trace) before its
    # first step, and nothing is written before it returns
    res = run(cfg, ctrl, batch_size=1, record=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_trajectory_csv(out_dir / "trajectory.csv", trajectory_rows(res, cfg))
    metrics = metrics_to_json(res)
    metrics.update({"controller": controller, "scenario": cfg.scenario.name, "steps": cfg.platoon.steps})
    metrics["safety"] = safety_mode
    if cav_barrier is not None or cfg.safety.cav_barrier != "paper":  # (default runs: the same keys)
        metrics["cav_barrier"] = get_method(controller).cav_barrier if own else cfg.safety.cav_barrier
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
    if own is None and sc.mode == "coop-cp":
        print("note: coop-cp without a calibrated conformal predictor: the default last-acceleration "
              "predictor gives bound C = 0, so E_con = 0 (same as coop)")
    print(
        f"{controller} on {cfg.scenario.name}: collision={metrics['collision']} "
        f"min_h={metrics['min_h']:.3f} aave={metrics['aave']:.3f} -> {out_dir}"
    )
