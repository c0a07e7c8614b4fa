"""Closed-loop calibration: conformal prediction on the policy it protects (paper Sec. III-C).

The split-conformal bound ``C`` holds for the behaviour its calibration scores come from. A
layered learned method (M3-M5) is trained with a predictor in its layer, so its behaviour depends
on that predictor, and a predictor calibrated on other CAVs (the shipped ``default.pt``: M1 CAVs)
does not cover it (endogenous distribution shift; iterated as in iterative conformal prediction).
:func:`run_cocalibration` iterates, from the config's predictor ``P_0`` and a policy ``pi_0``
trained with it (a given checkpoint, or trained in round 0):

- round ``r >= 1``: calibrate ``P_r`` on rollouts of ``pi_{r-1}`` behind its layer with
  ``P_{r-1}`` (the deployed behaviour, :func:`~safeplatoon.conformal.fit_predictor`: the nets refit
  warm-started from ``P_{r-1}``'s, ``C`` on held-out calibration rollouts; or, with
  ``refit: false``, :func:`~safeplatoon.conformal.recalibrate_threshold`: only ``C``), then train
  ``pi_r`` with ``P_r``, then measure ``P_r``'s coverage on fresh rollouts of ``pi_r`` with ``P_r``
  (:func:`~safeplatoon.evaluation.coverage.own_coverage`): the pair that would be deployed;
- round 0 measures ``P_0`` on ``pi_0`` the same way (for the shipped M5 and ``default.pt``: the
  coverage the issue measured);
- stop once ``C`` changed by less than ``rel_tol`` between two rounds (:func:`c_converged`) or
  after ``rounds`` rounds.

With ``update: ratchet`` a round's ``C`` is ``max(C_{r-1}, C_hat_r)``, ``C_hat_r`` the quantile
calibrated on ``pi_{r-1}``'s rollouts (the predictor's ``threshold_floor``; both are recorded):
``C`` never falls, so the rounds stop once ``C_hat_r <= (1 + rel_tol) C_{r-1}``, i.e. once the
bound a policy was trained with also covers, up to ``rel_tol``, the policy trained with it, which
the last round's coverage on its own fresh rollouts then measures.

Files in ``out``: ``rounds.json`` (every finished round: ``C``, its change, the coverage with its
Wilson interval, the sha256 of policy and predictor, returns; rewritten atomically after each
round), ``round-<r>/predictor.pt`` and ``calibration.json`` (the fit's own held-out coverage),
``round-<r>/policy/`` (a ``train`` run folder). A killed run resumes from its last finished round
(a round's finished predictor is kept, its training resumes from its checkpoint).
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..config import Config, ConfigError
from ..config.cocalibration import CocalibrationConfig
from ..conformal import (
    ConformalPredictor,
    default_predictor_path,
    fit_predictor,
    load_predictor,
    recalibrate_threshold,
)
from ..marl.checkpoint import load_checkpoint
from ..marl.logs import read_log_csv
from ..marl.mappo import prepare_run_dir, train
from ..methods import Method
from ..runtime.io import RUN_COMPLETE, check_output_folder, folder_lock, write_json
from .controllers import make_controller
from .coverage import own_coverage

FORMAT, VERSION = "safeplatoon.cocalibration", 1
ROUNDS_FILE = "rounds.json"
RETURN_WINDOW = 10  # [ours] last logged updates averaged for a round's training return


def c_converged(c_prev: float, c_new: float, rel_tol: float) -> bool:
    """The stopping rule: ``|C_new - C_prev| < rel_tol * C_prev``. An infinite ``C`` never
    converges; from ``C_prev = 0`` only ``C_new = 0`` does."""
    if not (math.isfinite(c_prev) and math.isfinite(c_new)):
        return False
    if c_prev == 0:
        return c_new == 0
    return abs(c_new - c_prev) < rel_tol * abs(c_prev)


def relative_change(c_prev: float, c_new: float) -> float | None:
    """``|C_new - C_prev| / C_prev`` (``None`` where undefined: ``C_prev`` 0 or infinite)."""
    if not (math.isfinite(c_prev) and math.isfinite(c_new)) or c_prev == 0:
        return None
    return abs(c_new - c_prev) / abs(c_prev)


def sha256_of(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _train_return(policy_dir: Path) -> float | None:
    """Mean ``ep_return`` of the last :data:`RETURN_WINDOW` logged updates that finished episodes."""
    log = policy_dir / "log.csv"
    if not log.is_file():
        return None
    vals = [v for v in read_log_csv(log).get("ep_return", []) if math.isfinite(v)]
    tail = vals[-RETURN_WINDOW:]
    return sum(tail) / len(tail) if tail else None


@dataclass(frozen=True)
class CocalPlan:
    """What :func:`plan_cocalibration` validated: the run's config (``mappo.predictor_file`` is
    ``P_0``), method, settings, folder, round-0 checkpoint and the record to resume (or ``None``)."""

    cfg: Config
    method: Method
    settings: CocalibrationConfig
    out: Path
    checkpoint: Path | None
    p0: Path
    record: dict[str, Any] | None
    note: str | None = None


def _identity(cfg: Config, method: Method, settings: CocalibrationConfig, checkpoint: Path | None,
              p0: Path) -> dict[str, Any]:
    """What a resumed run must share with the run in its folder (``rounds`` may differ)."""
    return {
        "method": method.id,
        "config": cfg.model_dump(mode="json"),
        "settings": settings.model_dump(mode="json", exclude={"rounds"}),
        "checkpoint_sha256": None if checkpoint is None else sha256_of(checkpoint),
        "predictor_0_sha256": sha256_of(p0),
    }


def plan_cocalibration(
    cfg: Config, method: Method, settings: CocalibrationConfig, out: str, *, checkpoint: str | None = None,
    resume: bool = False,
) -> CocalPlan:
    """Validate everything before any work; creates nothing. Refusals are one
    :class:`~safeplatoon.config.ConfigError` line: a method without a layer, a missing or wrong
    checkpoint (another method, or trained with another predictor than ``P_0``), an output folder
    that is not empty and holds no run, a run without ``--resume``, a resume with other settings."""
    if method.layer is None or not method.trainable:
        raise ConfigError(f"field 'method': got {method.id!r}; allowed: a trainable method with a safety "
                          "layer (m3, m4, m5 and their variants)")
    p0 = Path(cfg.mappo.predictor_file) if cfg.mappo.predictor_file is not None else default_predictor_path()
    load_predictor(p0, cfg.platoon)  # refuses a missing file or another layout
    ck_path = None
    if checkpoint is not None:
        ck = load_checkpoint(checkpoint)  # the path as given ("" is refused, not read as ".")
        ck_path = Path(checkpoint).resolve()
        make_controller(method, cfg, ck)  # refuses another method or another layout
        trained = (ck.get("predictor") or {}).get("sha256")
        if trained != sha256_of(p0):
            raise ConfigError(
                f"field 'checkpoint': the policy was trained with predictor {trained}, round 0's is "
                f"{p0.name} ({sha256_of(p0)}); pass the predictor it was trained with (mappo.predictor_file)")
    folder = check_output_folder(out)
    ident = _identity(cfg, method, settings, ck_path, p0)
    rec_path = folder / ROUNDS_FILE
    record, note = None, None
    if rec_path.is_file():
        try:
            record = json.loads(rec_path.read_text())
        except (OSError, ValueError) as exc:
            raise ConfigError(f"field 'out': {str(rec_path)!r} is not readable ({exc})") from None
        if not isinstance(record, dict) or record.get("format") != FORMAT:
            raise ConfigError(f"field 'out': {str(rec_path)!r} is not a {FORMAT} record; use another --out")
        if not resume:
            raise ConfigError(f"field 'out': {str(folder)!r} already holds a cocalibration run "
                              f"({ROUNDS_FILE}); use --resume or another --out")
        for key, want in ident.items():
            if record.get("identity", {}).get(key) != want:
                raise ConfigError(f"field '{key}': differs from the cocalibration run in {str(folder)!r} "
                                  "(a resumed run keeps its settings)")
    else:
        if folder.is_dir() and any(folder.iterdir()):
            raise ConfigError(f"field 'out': {str(folder)!r} is not empty and holds no cocalibration run "
                              f"({ROUNDS_FILE}); use another --out")
        if resume:
            note = f"no {ROUNDS_FILE} in {str(folder)!r} (nothing to resume): starting from scratch"
    return CocalPlan(cfg, method, settings, folder, ck_path, p0, record, note)


def _with_predictor(cfg: Config, path: Path) -> Config:
    return cfg.model_copy(update={"mappo": cfg.mappo.model_copy(update={"predictor_file": str(path)})})


def _policy(cfg: Config, method: Method, policy_dir: Path, progress: bool) -> Path:
    """Train ``method`` into ``policy_dir`` unless it finished there (resumed from its checkpoint
    if one is there)."""
    policy = policy_dir / "policy.pt"
    if (policy_dir / RUN_COMPLETE).is_file() and policy.is_file():
        return policy
    plan = prepare_run_dir(policy_dir, resume=True)
    return train(cfg, cfg.mappo, method, cfg.seed, policy_dir, resume=plan.resume, progress=progress)


def _calibrate(cfg_prev: Config, method: Method, policy: Path, prev: ConformalPredictor, rdir: Path,
               refit: bool, floor: float | None = None) -> tuple[Path, dict[str, Any]]:
    """``P_r`` from rollouts of the policy ``policy`` behind its layer with ``P_{r-1}`` (``cfg_prev``
    points at it), saved in ``rdir`` with its own held-out coverage (``calibration.json``); with
    ``floor`` (the ratchet) its ``C`` is at least ``floor``."""
    path, info = rdir / "predictor.pt", rdir / "calibration.json"
    if path.is_file() and info.is_file():  # this round's calibration finished before a kill
        return path, json.loads(info.read_text())
    ctrl = make_controller(method, cfg_prev, load_checkpoint(policy))
    res = (fit_predictor(cfg_prev, ctrl, init=prev) if refit
           else recalibrate_threshold(cfg_prev, ctrl, prev))
    t = res.coverage["test"]
    pred = res.predictor if floor is None else res.predictor.with_threshold_floor(floor)
    cal = {
        "refit": refit,
        "calibrated_on": {"policy_sha256": sha256_of(policy),
                          "predictor_sha256": sha256_of(str(cfg_prev.mappo.predictor_file))},
        "C": pred.threshold,
        **({} if floor is None else {"C_calibrated": res.predictor.threshold, "C_floor": floor}),
        "n_cal": res.coverage["n_cal"],
        "held_out": {"n": t["n"], "coverage": t["coverage"]},
        "collided_rollouts": res.data.provenance["collided_envs"],
        "seconds": {k: round(v, 3) for k, v in res.seconds.items()},
    }
    rdir.mkdir(parents=True, exist_ok=True)
    pred.save(path)
    write_json(info, cal)
    return path, cal


def _rel(path: Path, out: Path) -> str:
    """``path`` relative to the run folder where it lies inside it (the folder may move), else
    absolute (round 0's given predictor and checkpoint)."""
    p = path.resolve()
    try:
        return str(p.relative_to(out.resolve()))
    except ValueError:
        return str(p)


def _final(last: dict[str, Any]) -> dict[str, Any]:
    """The pair a finished run hands over: the last round's policy and predictor."""
    return {"round": last["round"], "C": last["C"], "policy": last["policy"]["path"],
            "predictor": last["predictor"]["path"], "coverage": last["coverage"]["coverage"],
            "wilson": last["coverage"]["wilson"]}


def _line(rd: dict[str, Any]) -> str:
    """One round in one line."""
    cov, ch = rd["coverage"], rd["C_change"]
    text = f"round {rd['round']}: C = {rd['C']:.4g}" + ("" if ch is None else f" (change {ch:.1%})")
    if cov["coverage"] is None:
        return text + "; no step scored"
    lo, hi = cov["wilson"]
    return text + f"; own coverage {cov['coverage']:.4f} [{lo:.4f}, {hi:.4f}] (N = {cov['n']})"


def run_cocalibration(plan: CocalPlan, *, progress: bool = False,
                      log: Callable[[str], None] = print) -> dict[str, Any]:
    """Run (or resume) the rounds of ``plan`` (module docstring); returns the final record."""
    cfg, m, st, out = plan.cfg, plan.method, plan.settings, plan.out
    out.mkdir(parents=True, exist_ok=True)
    cov_cfg = cfg.model_copy(update={"scenario": cfg.conformal.scenario})  # the calibration data's
    cov_steps = st.coverage_steps or cfg.platoon.steps
    rec_path = out / ROUNDS_FILE
    with folder_lock(out):
        record = plan.record or {
            "format": FORMAT, "version": VERSION, "method": m.id, "seed": cfg.seed,
            "identity": _identity(cfg, m, st, plan.checkpoint, plan.p0),
            "status": "running", "rounds": [],
        }
        record["settings"] = st.model_dump(mode="json")
        rounds: list[dict[str, Any]] = record["rounds"]
        if record["status"] == "converged":
            return record
        record["status"] = "running"
        write_json(rec_path, record)
        while len(rounds) <= st.rounds:
            r = len(rounds)
            rdir = out / f"round-{r}"
            t0 = time.perf_counter()
            if r == 0:
                p_path, cal = plan.p0, None
                cfg_r = _with_predictor(cfg, p_path)
                if plan.checkpoint is not None:
                    policy, trained = plan.checkpoint, False
                else:
                    policy, trained = _policy(cfg_r, m, rdir / "policy", progress), True
            else:
                prev = rounds[-1]
                prev_pred, prev_policy = out / prev["predictor"]["path"], out / prev["policy"]["path"]
                cfg_prev = _with_predictor(cfg, prev_pred)
                p_prev = load_predictor(prev_pred, cfg.platoon)
                floor = prev["C"] if st.update == "ratchet" else None
                p_path, cal = _calibrate(cfg_prev, m, prev_policy, p_prev, rdir, st.refit, floor)
                cfg_r = _with_predictor(cfg, p_path)
                policy, trained = _policy(cfg_r, m, rdir / "policy", progress), True
            t1 = time.perf_counter()
            pred = load_predictor(p_path, cfg.platoon)
            ctrl = make_controller(m, cfg_r, load_checkpoint(policy))
            cov = own_coverage(cov_cfg, ctrl, pred, envs=st.coverage_envs, steps=cov_steps,
                               seed=st.coverage_seed)
            C = float(pred.threshold)
            change = None if r == 0 else relative_change(rounds[-1]["C"], C)
            done = r > 0 and c_converged(rounds[-1]["C"], C, st.rel_tol)
            rounds.append({
                "round": r,
                "C": C,
                "C_change": change,
                "converged": done,
                "predictor": {"path": _rel(p_path, out), "sha256": sha256_of(p_path), "calibration": cal},
                "policy": {"path": _rel(policy, out), "sha256": sha256_of(policy), "trained": trained,
                           "train_return": _train_return(Path(policy).parent) if trained else None},
                "coverage": cov,
                "seconds": {"calibrate_and_train": round(t1 - t0, 3),
                            "coverage": round(time.perf_counter() - t1, 3)},
            })
            log(_line(rounds[-1]))
            if done:
                record["status"] = "converged"
            elif len(rounds) > st.rounds:
                record["status"] = "max_rounds"
            if record["status"] != "running":
                record["final"] = _final(rounds[-1])
            write_json(rec_path, record)
            if done:
                break
        if record["status"] == "running":  # resumed with no more rounds than it had finished
            record["status"] = "max_rounds"
            record["final"] = _final(rounds[-1])
            write_json(rec_path, record)
        return record
