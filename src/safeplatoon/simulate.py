"""``safeplatoon simulate``: one platoon, one scenario, one controller -> CSV + JSON (+ PNGs)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from .config import Config, ConfigError
from .controllers import CarFollowingController, Controller
from .io import check_output_folder, load_torch_file, write_json
from .metrics import cbf_h
from .rollout import RunResult, run
from .safety.config import safety_config
from .scenarios import make_scenario


def check_checkpoint(path: str | None) -> dict[str, Any] | None:
    """Load a policy checkpoint, refusing missing or corrupt files with one clear line."""
    if path is None:
        return None
    ck = load_torch_file(path)
    if not isinstance(ck, dict) or "format" not in ck:
        raise ConfigError(f"field 'checkpoint': {str(path)!r} is not a safeplatoon checkpoint")
    return ck


def make_controller(name: str, cfg: Config, checkpoint: dict[str, Any] | None) -> Controller:
    """The controller ``name`` (m1..m5) for this config."""
    if name == "m1":
        if checkpoint is not None:
            raise ConfigError("field 'checkpoint': controller m1 takes no checkpoint")
        return CarFollowingController(cfg.platoon)
    from .marl.policy import PolicyController, load_policy

    # m2..m5: a MAPPO policy from --checkpoint, else the shipped one (safeplatoon/data/policies)
    return PolicyController(checkpoint if checkpoint is not None else load_policy(name), cfg, name)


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


def simulate_command(
    *, scenario: str | None, magnitude: float | None, duration: float | None,
    start: float | None, vehicle: int | None, period: float | None, trace: str | None,
    controller: str, checkpoint: str | None, steps: int | None, seed: int | None,
    safety: str | None = None,
    n_vehicles: int | None, cavs: str | None, config_file: str | None, plot: bool, out: str,
) -> None:
    from .cli import _parse_cavs, resolve_config, write_trajectory_csv

    cfg = resolve_config(
        config_file,
        **{
            "scenario.name": scenario, "scenario.magnitude": magnitude,
            "scenario.duration": duration, "scenario.start": start, "scenario.vehicle": vehicle,
            "scenario.period": period, "scenario.trace": trace, "platoon.steps": steps,
            "seed": seed, "platoon.n": n_vehicles,
            "platoon.cavs": _parse_cavs(cavs) if cavs is not None else None,
            "safety.mode": safety,
        },
    )
    sc = safety_config(cfg)  # validates the safety section now
    own = {"m3": "noncoop", "m4": "coop", "m5": "coop-cp"}.get(controller)  # policy's own layer
    if own is not None and safety not in (None, "none"):
        raise ConfigError(
            f"field 'safety': controller {controller} carries its own {own} layer; "
            "--safety applies to m1 and m2"
        )
    safety_mode = own or sc.mode
    ck = check_checkpoint(checkpoint)
    ctrl = make_controller(controller, cfg, ck)
    if own is None and sc.enabled:
        from .safety import with_safety

        ctrl = with_safety(ctrl, cfg, sc)  # builds the layer: refuses a bad layout / k now
    scen = make_scenario(cfg.scenario, cfg.platoon, 1, dtype=torch.float64)  # validates now
    out_dir = Path(out)
    check_output_folder(out_dir)
    # ---- all input validated: work starts here
    del scen  # run() rebuilds it on the simulator's seeded generator
    res = run(cfg, ctrl, batch_size=1, record=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_trajectory_csv(out_dir / "trajectory.csv", trajectory_rows(res, cfg))
    metrics = metrics_to_json(res)
    metrics.update({"controller": controller, "scenario": cfg.scenario.name, "steps": cfg.platoon.steps})
    metrics["safety"] = safety_mode
    write_json(out_dir / "metrics.json", metrics)
    write_json(out_dir / "config.json", cfg.model_dump(mode="json"))
    if plot:
        from .plotting import plot_trajectory

        assert res.trajectory is not None
        plot_trajectory(res.trajectory, cfg.platoon, out_dir)
    if own is None and sc.mode == "coop-cp":
        print("note: coop-cp without a calibrated conformal predictor: the default last-acceleration "
              "predictor gives bound C = 0, so E_con = 0 (same as coop)")
    print(
        f"{controller} on {cfg.scenario.name}: collision={metrics['collision']} "
        f"min_h={metrics['min_h']:.3f} aave={metrics['aave']:.3f} -> {out_dir}"
    )
