"""``safeplatoon calibrate``: train the acceleration predictors and calibrate the conformal bound
(paper Sec. III-C) with :func:`safeplatoon.conformal.fit_predictor`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..backends.dispatch import with_backend
from ..config import Config, ConfigError
from ..conformal.calibrate import fit_predictor, fit_predictor_layouts, plot_conformal
from ..conformal.config import QUICK
from ..conformal.data import VehicleSet
from ..evaluation.controllers import check_checkpoint, make_controller
from ..loop.view import Layout
from ..methods import Method, resolve_method
from ..presets import with_drivers
from ..rl.layouts import draw_layouts
from ..runtime.io import check_staged_output, staged_output, write_json
from .common import check_calibrate_size, resolve, under_config


def calibrate_command(
    *,
    out: str,
    config_file: str | None,
    seed: int | None,
    controller: str,
    checkpoint: str | None,
    quick: bool,
    backend: str | None = None,
    drivers: str | None = None,
) -> None:
    """``safeplatoon calibrate``: validate everything, then collect, train, calibrate, write
    ``predictor.pt``, ``coverage.json`` and ``conformal.png`` into ``out``."""
    quick_flags = {f"conformal.{k}": v for k, v in QUICK.items()} if quick else {}
    cfg = with_backend(with_drivers(resolve(config_file, seed=seed, **quick_flags), drivers), backend,
                       predictor=False)
    ccfg = cfg.conformal
    method = under_config(resolve_method(controller, None, "controller"), cfg)  # the one lookup
    ck = check_checkpoint(checkpoint)
    if ccfg.layouts is not None:
        _calibrate_layouts(cfg, method, ck, out, controller)
        return
    ctrl = make_controller(method, cfg, ck)
    vs = VehicleSet.from_layout(Layout.from_config(cfg.platoon))
    if ccfg.plot_vehicle not in vs.vehicles.tolist():
        raise ConfigError(
            f"field 'conformal.plot_vehicle': got {ccfg.plot_vehicle}; allowed: vehicles in range "
            f"{vs.vehicles.tolist()}"
        )
    check_calibrate_size(cfg)
    check_staged_output(out)  # the raw string: "" is refused, not read as "."
    # ---- all input validated (fit_predictor builds the data scenario before its first step and
    # refuses a bad one before any work): work starts here
    res = fit_predictor(cfg, ctrl, ccfg)
    with staged_output(out) as out_dir:  # published as a whole at the end (safeplatoon.runtime.io)
        res.predictor.save(out_dir / "predictor.pt")
        cov = dict(res.coverage)
        cov["seconds"] = {k: round(v, 3) for k, v in res.seconds.items()}
        cov["provenance"] = {k: v for k, v in res.predictor.provenance.items() if k != "config"}
        write_json(out_dir / "coverage.json", cov)
        test_env = int(res.splits["test"][0])
        plot_conformal(
            res.predictor, res.data, test_env, ccfg.plot_vehicle, ccfg.plot_seconds, out_dir / "conformal.png"
        )
    t = res.coverage["test"]
    print(
        f"calibrated ({controller}, seed {res.predictor.provenance['seed']}): "
        f"C = {res.predictor.threshold:.4g} "
        f"at eps = {ccfg.eps:g} from N = {res.coverage['n_cal']}; test coverage {t['coverage']:.4f} "
        f"(N = {t['n']}) -> {Path(out)}"
    )


def _calibrate_layouts(cfg: Config, method: Method, ck: dict[str, Any] | None, out: str, name: str) -> None:
    """``conformal.layouts``: one type-shared predictor fitted and calibrated on the pooled rollouts
    of the drawn layouts (:func:`~safeplatoon.conformal.calibrate.fit_predictor_layouts`); every
    layout's controller is built (and refused, if it cannot run there) before any work."""
    ccfg = cfg.conformal
    assert ccfg.layouts is not None
    seed = ccfg.seed if ccfg.seed is not None else cfg.seed
    pairs = []
    for n, cavs in draw_layouts(ccfg.layouts, seed):
        pc = cfg.platoon.model_copy(update={"n": n, "cavs": cavs, "hdv_params": {}})
        lcfg = cfg.model_copy(update={"platoon": pc})
        check_calibrate_size(lcfg)
        pairs.append((pc, make_controller(method, lcfg, ck)))
    first = VehicleSet.from_layout(Layout.from_config(pairs[0][0]))
    if ccfg.plot_vehicle not in first.vehicles.tolist():
        raise ConfigError(
            f"field 'conformal.plot_vehicle': got {ccfg.plot_vehicle}; allowed: vehicles in range of "
            f"the first layout (n={pairs[0][0].n}, cavs={pairs[0][0].cavs}): {first.vehicles.tolist()}")
    check_staged_output(out)
    # ---- all input validated: work starts here
    res = fit_predictor_layouts(cfg, pairs, ccfg)
    with staged_output(out) as out_dir:
        res.predictor.save(out_dir / "predictor.pt")
        cov = dict(res.coverage)
        cov["seconds"] = {k: round(v, 3) for k, v in res.seconds.items()}
        cov["provenance"] = {k: v for k, v in res.predictor.provenance.items() if k != "config"}
        write_json(out_dir / "coverage.json", cov)
        plot_conformal(res.predictor.for_layout(pairs[0][0]), res.data[0], int(res.splits[0]["test"][0]),
                       ccfg.plot_vehicle, ccfg.plot_seconds, out_dir / "conformal.png")
    t = res.coverage["test"]
    worst = min(res.coverage["per_layout"], key=lambda r: r["test"]["coverage"])
    print(
        f"calibrated ({name}, seed {seed}, {len(pairs)} layouts): C = {res.predictor.threshold:.4g} at "
        f"eps = {ccfg.eps:g} from N = {res.coverage['n_cal']}; pooled test coverage {t['coverage']:.4f} "
        f"(N = {t['n']}), lowest {worst['test']['coverage']:.4f} (n={worst['n']}, cavs={worst['cavs']}) "
        f"-> {Path(out)}"
    )
