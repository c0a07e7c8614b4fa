"""Multi-seed training sweeps (``safeplatoon sweep``): one Ray task per (method, seed), resumable,
with per-run and aggregated training and evaluation metrics.

Layout of a sweep folder ``DIR``::

    DIR/<method>/seed<k>/      exactly what ``safeplatoon train`` writes (marl.mappo.train): log.csv,
                               checkpoint.pt, policy.pt, complete.json, tb/
    DIR/eval/<method>/seed<k>.json   the run's evaluation (keyed by the sha256 of its policy.pt)
    DIR/summary.json, summary.csv    per-run rows and per-method mean and 95 % CI

A run's training is :func:`safeplatoon.marl.mappo.train` with the config ``safeplatoon train``
builds from the same arguments (:func:`cell_config`), so its ``policy.pt`` and ``checkpoint.pt``
are byte-identical to ``safeplatoon train --method M --seed k ...`` (tested).

Resuming (:func:`plan_cells`): a run folder with ``complete.json`` is finished and not trained
again; one with ``checkpoint.pt`` but no marker was interrupted and resumes from the checkpoint
(bitwise where an uninterrupted run ends); anything else starts from scratch. A folder whose
checkpoint was written with other settings is refused before Ray starts, and so is one whose lock
another writer holds (:func:`safeplatoon.runtime.io.folder_lock`, which :func:`train` holds in each task).
At most :data:`MAX_SWEEP_RUNS` runs per sweep; :func:`estimate_seconds` is the CPU time printed
before Ray starts.

Evaluation of each run (:func:`evaluate_policy`), with the run's own config:

- ``train_return``: mean ``ep_return`` of the last :data:`TRAIN_TAIL` updates of the run's log
  (the stochastic policy's training episodes);
- ``unseen_*``: the deterministic policy on the 100 unseen training-disturbance episodes of the
  shipped policies' README (:func:`safeplatoon.evaluation.robustness.unseen_training`): mean
  return, mean CAV time headway, collided episodes;
- ``sine_<phase>_*``: the Table I sine (``A = 2 m/s^2``, ``T = 10 s``) under both readings
  (``sin``: the head's mean speed rises by ``A T / 2 pi``; ``cos``: zero-mean), average CAV time
  headway, largest CAV spacing, collision (:func:`~safeplatoon.evaluation.robustness.sine_grid`).

Aggregation (:func:`~.statistics.t_interval`): mean over the seeds and the two-sided 95 % Student-t interval
``mean +- t_{0.975, n-1} s / sqrt(n)`` (``s`` the sample standard deviation); with one seed the
interval is undefined (``NaN`` in the files).
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import re
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..config import Config, ConfigError, build_config, resolve_config, split_list
from ..config.train_mix import TRAIN_MIXES
from ..marl.checkpoint import load_checkpoint
from ..marl.mappo import RUN_COMPLETE, train
from ..marl.policy import PolicyController, load_policy
from ..methods import TRAINABLE, Method, get_method, require_method
from ..platoon.population import check_config
from ..presets import with_drivers
from ..runtime.distributed import map_tasks, ray_session
from ..runtime.io import check_output_folder, check_unlocked, write_json, write_with
from .robustness import sine_grid, summarise, unseen_training
from .statistics import t_interval

SUMMARY_FORMAT = "safeplatoon.sweep/1"
TRAIN_TAIL = 10  # [ours] updates at the end of a run whose training return is reported
SINE_AMPLITUDE, SINE_PERIOD = 2.0, 10.0  # [paper Sec. IV-B; SPEC default T] the Table I sine
# [ours] most runs (methods x seeds) in one sweep: 50 times the paper's 4 x 5 sweep, some 28
# CPU-hours at the paper's budget (RUN_STEP_S, RUN_EVAL_S). The driver builds and checks every
# run's config and folder before Ray starts and rewrites the summary (every row) after each run,
# which grows with the square of the runs; a larger study is several sweeps into several folders.
MAX_SWEEP_RUNS = 1000
# [measured, README "Speed": the 20 paper-budget runs of `sweep --methods m2,m3,m4,m5 --seeds 0-4`
# on one core each of the idle 2-core machine] training seconds per environment step of one run:
# M2 53-56 s and M3-M5 84-90 s for 450 episodes of 1000 steps, without and with the safety layer
RUN_STEP_S = {"none": 56 / 450_000, "layer": 90 / 450_000}
# [measured, same sweep] seconds per run besides training (its evaluation, Ray's start, the task):
# 942 s of wall on 2 cores (1884 CPU-s) less 1578 s of training, over 20 runs
RUN_EVAL_S = 15.0
# [measured, README "the presets' speed": benchmarks/train_speed.py --presets, CPU per update of
# the candidate preset (32 minibatches x 10 epochs = 320 gradient steps) against the paper's 40:
# 2.98x for M2, 3.07x for M5] the share of a paper-preset run's time that grows with the gradient
# steps per update: (3.0 - 1) / (320 / 40 - 1), the rest (rollouts, the per-sample work) fixed
GRAD_STEP_SHARE = 2.0 / 7.0
PAPER_GRAD_STEPS = 40  # [SPEC default / ours] 10 epochs x 4 minibatches, the runs RUN_STEP_S timed
METRICS: tuple[str, ...] = (
    "train_return", "unseen_return", "unseen_time_headway", "unseen_collisions",
    "sine_sin_time_headway", "sine_sin_max_spacing", "sine_sin_collision",
    "sine_cos_time_headway", "sine_cos_max_spacing", "sine_cos_collision", "train_wall_s",
)


# ---------------------------------------------------------------------------------------- input
def parse_seeds(text: str) -> list[int]:
    """``"A-B"`` (inclusive), ``"k"`` or ``"a,b,c"``; one :class:`ConfigError` line otherwise."""
    t = text.replace(" ", "")
    bad = ConfigError(f"field 'seeds': got {text!r}; allowed: A-B (inclusive, 0 <= A <= B), k or a,b,c")
    if re.fullmatch(r"\d+-\d+", t):
        a, b = (int(x) for x in t.split("-"))
        if a > b or b > 2**32 - 1:
            raise bad
        check_sweep_size(1, b - a + 1, text)  # before a list of that many seeds is built
        seeds = list(range(a, b + 1))
    elif re.fullmatch(r"\d+(,\d+)*", t):
        seeds = [int(x) for x in t.split(",")]
    else:
        raise bad
    if len(set(seeds)) != len(seeds) or max(seeds) > 2**32 - 1:
        raise bad
    check_sweep_size(1, len(seeds), text)
    return seeds


def check_sweep_size(n_methods: int, n_seeds: int, seeds_text: str | None = None) -> None:
    """At most :data:`MAX_SWEEP_RUNS` runs (methods x seeds); one :class:`ConfigError` line naming
    ``seeds`` otherwise (checked before anything is built)."""
    runs = n_methods * n_seeds
    if runs > MAX_SWEEP_RUNS:
        got = f"{seeds_text!r}, " if seeds_text is not None else ""
        raise ConfigError(
            f"field 'seeds': got {got}{n_seeds} seeds x {n_methods} method(s) = {runs} runs; allowed: "
            f"at most {MAX_SWEEP_RUNS} runs per sweep (split a larger study into several sweeps)")


def estimate_seconds(cells: Sequence[Cell]) -> float:
    """CPU-seconds the cells should take (:data:`RUN_STEP_S` per environment step of a run still to
    train, resumed ones counted whole, plus :data:`RUN_EVAL_S` each): the estimate ``sweep`` prints
    before Ray starts. More gradient steps per update than the paper preset's scale a run by
    :data:`GRAD_STEP_SHARE` of it per extra multiple (the candidate preset: 3x)."""
    total = 0.0
    for c in cells:
        cfg = build_config(c.config)
        if c.state != "done":
            cost = RUN_STEP_S["none" if c.method.safety == "none" else "layer"]
            grad = cfg.mappo.epochs * cfg.mappo.minibatches / PAPER_GRAD_STEPS
            total += cfg.mappo.episodes * cfg.platoon.steps * cost * (1 + GRAD_STEP_SHARE * (grad - 1))
        total += RUN_EVAL_S
    return total


def parse_methods(text: str) -> list[Method]:
    """Comma-separated trainable method ids (registry :data:`~safeplatoon.methods.TRAINABLE`), each
    resolved once to its :class:`~safeplatoon.methods.Method`."""
    allowed = ", ".join(TRAINABLE)
    items = split_list(text, "methods", f"distinct ids of {allowed}")
    if not items or len(set(items)) != len(items):
        raise ConfigError(f"field 'methods': got {text!r}; allowed: distinct ids of {allowed}")
    for m in items:
        if m not in TRAINABLE:
            raise ConfigError(f"field 'methods': got {m!r}; allowed: {allowed}")
    return [get_method(m, "methods") for m in items]


def run_config(
    config_file: str | None, method: Method, seed: int | None, *, episodes: int | None = None,
    envs: int | None = None, drivers: str | None = None, train_mix: str | None = None,
) -> Config:
    """The config of one training run, the one place ``safeplatoon train --method method --seed
    seed --episodes --envs --drivers --config`` and every run of ``safeplatoon sweep`` (which adds
    ``--train-mix``) build it: the file and flags (checked across sections,
    :func:`~safeplatoon.platoon.population.check_config`), the driver population (with its shipped
    predictor for M3-M5, :func:`~safeplatoon.presets.with_drivers`), then the method's barrier and
    training mix (:meth:`~safeplatoon.methods.Method.training_config`)."""
    if train_mix is not None and train_mix not in TRAIN_MIXES:
        raise ConfigError(f"field 'train_mix': got {train_mix!r}; allowed: {', '.join(TRAIN_MIXES)}")
    cfg = resolve_config(config_file, seed=seed, **{
        "mappo.episodes": episodes, "mappo.envs": envs, "train_mix.name": train_mix})
    check_config(cfg)
    cfg = with_drivers(cfg, drivers)
    return require_method(method, "run_config").training_config(cfg, explicit_mix=train_mix)


def cell_config(
    config_file: str | None, method: Method, seed: int, *, episodes: int | None = None,
    envs: int | None = None, drivers: str | None = None, train_mix: str | None = None,
) -> Config:
    """The config of one (method, seed) run of a sweep: :func:`run_config`, what ``safeplatoon
    train`` builds with the same flags."""
    return run_config(config_file, method, seed, episodes=episodes, envs=envs, drivers=drivers,
                      train_mix=train_mix)


@dataclass(frozen=True)
class Cell:
    """One (method, seed) run of a sweep and what :func:`plan_cells` found in its folder:
    ``state`` is ``done`` (``complete.json``), ``resume`` (``checkpoint.pt``, no marker) or ``fresh``.
    ``method``: the resolved method (a frozen dataclass: the cell pickles into its Ray task)."""

    method: Method
    seed: int
    out: str
    state: str
    config: dict[str, Any]


def run_dir(root: str | Path, method: str, seed: int) -> Path:
    return Path(root) / method / f"seed{seed}"


def eval_path(root: str | Path, method: str, seed: int) -> Path:
    return Path(root) / "eval" / method / f"seed{seed}.json"


def _same_settings(ck: dict[str, Any], method: Method, seed: int, cfg: Config) -> bool:
    return (ck.get("method") == method.id and int(ck.get("seed", -1)) == seed
            and build_config(ck["config"]).model_dump(mode="json") == cfg.model_dump(mode="json"))


def plan_cells(
    root: str | Path, methods: Sequence[Method], seeds: Sequence[int],
    configs: dict[tuple[Method, int], Config],
) -> list[Cell]:
    """Inspect every run folder (creates nothing); refuses a folder whose run has other settings."""
    cells = []
    for m in methods:
        for k in seeds:
            d = run_dir(root, m.id, k)
            cfg = configs[(m, k)]
            check_output_folder(d)
            check_unlocked(d)  # a run another process is writing now (an earlier sweep's worker)
            ck_path, done = d / "checkpoint.pt", d / RUN_COMPLETE
            state = "fresh"
            if ck_path.is_file():
                ck = load_checkpoint(ck_path, kind="train")
                if not _same_settings(ck, m, k, cfg):
                    raise ConfigError(
                        f"field 'out': {str(d)!r} holds a {ck.get('method')} run (seed {ck.get('seed')}) "
                        "with other settings than this sweep's; use another --out")
                state = "done" if done.is_file() else "resume"
            elif done.is_file():
                raise ConfigError(f"field 'out': {str(d)!r} holds {RUN_COMPLETE} without checkpoint.pt; "
                                  "remove the folder or use another --out")
            cells.append(Cell(m, k, str(d), state, cfg.model_dump(mode="json")))
    return cells


# ---------------------------------------------------------------------------------------- one run
def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def evaluate_policy(cfg: Config, method: Method, policy_path: str | Path) -> dict[str, float]:
    """The evaluation metrics of one trained policy (module docstring), deterministic."""
    ck = load_policy(method, policy_path)
    ctrl = PolicyController(ck, cfg, method)
    u = summarise(unseen_training(cfg, ctrl))
    out: dict[str, float] = {"unseen_return": u["mean_return"], "unseen_time_headway": u["avg_time_headway"],
                             "unseen_collisions": float(u["collisions"])}
    for row in sine_grid(cfg, ctrl, [SINE_AMPLITUDE], [SINE_PERIOD]):
        p = row["phase"]
        out[f"sine_{p}_time_headway"] = row["avg_time_headway"]
        out[f"sine_{p}_max_spacing"] = row["max_spacing"]
        out[f"sine_{p}_collision"] = float(row["collision"])
    return out


def _train_metrics(run: Path) -> dict[str, float]:
    log = load_checkpoint(run / "checkpoint.pt", kind="train")["log"]
    tail = [r["ep_return"] for r in log[-TRAIN_TAIL:] if math.isfinite(r["ep_return"])]
    wall = math.nan
    try:
        with (run / "log.csv").open(newline="", encoding="utf-8") as fh:
            wall = sum(float(r["wall_s"]) for r in csv.DictReader(fh) if r.get("wall_s"))
    except (OSError, ValueError, KeyError):
        pass
    return {"train_return": sum(tail) / len(tail) if tail else math.nan, "train_wall_s": wall}


def run_cell(cell: Cell) -> dict[str, Any]:
    """Train the cell (unless done; resumed when interrupted), then evaluate it. One Ray task."""
    cfg = build_config(cell.config)
    out = Path(cell.out)
    t0 = time.perf_counter()
    if cell.state != "done":
        train(cfg, cfg.mappo, cell.method, cell.seed, out, resume=cell.state == "resume", progress=False)
    t_train = time.perf_counter() - t0
    policy = out / "policy.pt"
    row: dict[str, Any] = {"method": cell.method.id, "seed": cell.seed, "policy_sha256": _sha256(policy),
                           "trained_now": cell.state != "done", "task_train_s": t_train}
    row.update(_train_metrics(out))
    row.update(evaluate_policy(cfg, cell.method, policy))
    return row


# ---------------------------------------------------------------------------------------- summary
def aggregate(rows: Sequence[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per method: ``n`` seeds and ``{metric: {mean, ci95: [lo, hi]}}``."""
    out: dict[str, dict[str, Any]] = {}
    for m in dict.fromkeys(r["method"] for r in rows):
        rs = [r for r in rows if r["method"] == m]
        agg: dict[str, Any] = {"n": len(rs), "seeds": [r["seed"] for r in rs]}
        for k in METRICS:
            mean, lo, hi = t_interval([r[k] for r in rs if k in r])
            agg[k] = {"mean": mean, "ci95": [lo, hi]}
        out[m] = agg
    return out


def write_summary(root: str | Path, rows: Sequence[dict[str, Any]], meta: dict[str, Any]) -> None:
    """``summary.json`` (meta, runs, aggregate) and ``summary.csv`` (one row per run, then rows
    ``mean`` / ``ci95_lo`` / ``ci95_hi`` per method in the ``seed`` column)."""
    root = Path(root)
    rows = sorted(rows, key=lambda r: (meta["methods"].index(r["method"]), r["seed"]))
    agg = aggregate(rows)
    write_json(root / "summary.json", {"format": SUMMARY_FORMAT, **meta, "ci_method":
               "two-sided 95% Student-t interval over seeds: mean +- t(0.975, n-1) * s / sqrt(n)",
               "runs": list(rows), "aggregate": agg})
    cols = ["method", "seed", *METRICS]

    def write(tmp: str) -> None:
        with open(tmp, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(cols)
            for r in rows:
                w.writerow([r["method"], r["seed"], *(repr(float(r[k])) for k in METRICS)])
            for m, a in agg.items():
                for label, pick in (("mean", lambda d: d["mean"]), ("ci95_lo", lambda d: d["ci95"][0]),
                                    ("ci95_hi", lambda d: d["ci95"][1])):
                    w.writerow([m, label, *(repr(float(pick(a[k]))) for k in METRICS)])

    write_with(root / "summary.csv", write)


def _cached_eval(root: Path, cell: Cell) -> dict[str, Any] | None:
    p = eval_path(root, cell.method.id, cell.seed)
    if cell.state != "done" or not p.is_file():
        return None
    try:
        row = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    pol = Path(cell.out) / "policy.pt"
    if not pol.is_file() or row.get("policy_sha256") != _sha256(pol) or any(k not in row for k in METRICS):
        return None
    return {**row, "trained_now": False}


def sweep(
    cells: Sequence[Cell], root: str | Path, meta: dict[str, Any], *, address: str | None = None,
    num_cpus: int | None = None, progress: bool | None = None,
) -> dict[str, Any]:
    """Run every cell that is not done and evaluated, as Ray tasks (one CPU each); write each
    run's evaluation as it finishes and the summary after every run. Returns the summary meta with
    ``wall_s``, ``trained`` (runs trained or resumed now) and ``skipped``."""
    root = Path(root)
    rows: dict[tuple[str, int], dict[str, Any]] = {}
    todo = []
    for c in cells:
        cached = _cached_eval(root, c)
        if cached is None:
            todo.append(c)
        else:
            rows[(c.method.id, c.seed)] = cached
    t0 = time.perf_counter()

    def finished(i: int, row: Any) -> None:
        if isinstance(row, BaseException):
            return
        c = todo[i]
        eval_path(root, c.method.id, c.seed).parent.mkdir(parents=True, exist_ok=True)
        write_json(eval_path(root, c.method.id, c.seed), row)
        rows[(c.method.id, c.seed)] = row
        write_summary(root, list(rows.values()), {**meta, "complete": False})

    failures: list[str] = []
    if todo:
        # a local Ray of no more CPUs than runs to do: each CPU starts a worker process (torch and
        # the package imported), which a resumed single run would start for nothing
        cpus = None if address is not None else min(num_cpus or os.cpu_count() or 1, len(todo))
        with ray_session(address=address, num_cpus=cpus):
            res = map_tasks(run_cell, [(c,) for c in todo], desc=f"sweep ({len(todo)} runs)",
                            on_result=finished, return_exceptions=True, progress=progress)
        failures = [f"{c.method.id}/seed{c.seed}: {type(r).__name__}: {r}".replace("\n", " ")
                    for c, r in zip(todo, res, strict=True) if isinstance(r, BaseException)]
    wall = time.perf_counter() - t0
    done_meta = {**meta, "complete": not failures, "failures": failures, "wall_s": wall,
                 "trained": sum(1 for c in todo if c.state != "done" and (c.method.id, c.seed) in rows),
                 "skipped": len(cells) - len(todo)}
    write_summary(root, list(rows.values()), done_meta)
    return done_meta
