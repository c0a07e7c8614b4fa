"""``safeplatoon cocalibrate``: closed-loop calibration of a layered method (M3-M5): calibrate the
conformal predictor on the deployed policy, retrain the policy with it, repeat until ``C`` settles
(:mod:`safeplatoon.evaluation.cocalibration`).

A command of its own rather than an option of ``calibrate`` or ``train``: it does both, round
after round, and its folder is resumable like a ``train`` run (``--resume``), while ``calibrate``
publishes one staged folder at the end. Bad input (a method without a layer, bad numbers or
config, a size above the stated limits, a checkpoint of another method or trained with another
predictor, a folder that is not empty, a run without ``--resume``, a resume with other settings)
is refused before any work with one line; nothing is created.
"""

from __future__ import annotations

from pydantic import ValidationError

from ..backends.dispatch import require_native
from ..config import ConfigError, format_validation_error
from ..config.cocalibration import CocalibrationConfig
from ..conformal.config import QUICK
from ..evaluation.cocalibration import plan_cocalibration, run_cocalibration
from ..evaluation.sweep import run_config
from ..methods import resolve_method
from ..runtime.io import check_unlocked
from .common import check_barrier_applies, check_calibrate_size, check_train_size


def cocalibrate_command(
    *, method: str, rounds: int | None, rel_tol: float | None, refit: bool | None,
    coverage_envs: int | None,
    coverage_steps: int | None, episodes: int | None, envs: int | None, seed: int | None,
    checkpoint: str | None, config_file: str | None, drivers: str | None = None,
    cav_barrier: str | None = None, quick: bool = False, resume: bool = False, out: str,
    progress: bool = True, update: str | None = None,
) -> None:
    m = resolve_method(method, cav_barrier)
    check_barrier_applies(cav_barrier, [m])
    given = {"rounds": rounds, "rel_tol": rel_tol, "refit": refit, "coverage_envs": coverage_envs,
             "coverage_steps": coverage_steps, "update": update}
    try:
        settings = CocalibrationConfig.model_validate({k: v for k, v in given.items() if v is not None})
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, "cocalibration")) from None
    cfg = run_config(config_file, m, seed, episodes=episodes, envs=envs, drivers=drivers)
    if quick:  # the calibrate command's --quick budget for each round's predictor
        cfg = cfg.model_copy(update={"conformal": cfg.conformal.model_copy(update=QUICK)})
    require_native(cfg, "cocalibrate")
    check_train_size(cfg)
    check_calibrate_size(cfg)
    if out.strip():
        check_unlocked(out)
    plan = plan_cocalibration(cfg, m, settings, out, checkpoint=checkpoint, resume=resume)
    if plan.note:
        print(f"note: {plan.note}")
    # ---- everything validated: work starts here
    rec = run_cocalibration(plan, progress=progress)
    fin = rec["final"]
    cov = "none scored" if fin["coverage"] is None else f"{fin['coverage']:.4f}"
    print(f"{m.id}: {rec['status']} after round {fin['round']}: C = {fin['C']:.4g}, own coverage {cov} "
          f"-> {plan.out}")
