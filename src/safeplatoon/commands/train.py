"""``safeplatoon train``: validate everything, then train one method (see :func:`train_command`).

Bad input (unknown method, bad numbers, bad config, a size above the stated limits, an output
folder that already holds a run without ``--resume``, a resume whose settings differ from the
run's) is refused before any work with one line; no folder is created. The run folder follows
:func:`safeplatoon.marl.mappo.prepare_run_dir`: it is live while training runs (each file atomic,
``complete.json`` written last, one writer at a time: a folder another process is training into is
refused, :func:`safeplatoon.runtime.io.folder_lock`), a folder whose run stopped before its first
checkpoint is started again from scratch (with a note), and a non-finite loss, gradient or
parameter stops training with one line and exit code 3
(:data:`~safeplatoon.commands.common.EXIT_DIVERGED`), the last good checkpoint kept.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..backends.dispatch import require_native
from ..config import ConfigError, build_config
from ..evaluation.sweep import run_config
from ..marl.checkpoint import load_checkpoint
from ..marl.mappo import TrainingDivergedError, prepare_run_dir, train
from ..methods import BARRIER_VARIANTS, REGISTRY, get_method, resolve_method
from ..runtime.io import check_unlocked
from .common import check_barrier_applies, check_train_size
from .exits import EXIT_DIVERGED, CommandError


def _check_same(name: str, given: Any, saved: Any, out: Path) -> None:
    if given is not None and given != saved:
        raise ConfigError(
            f"field '{name}': the run in {str(out)!r} was started with {name}={saved!r}, got {given!r} "
            "(a resumed run keeps its settings)"
        )


def train_command(
    *, method: str, episodes: int | None, seed: int | None, envs: int | None, config_file: str | None,
    resume: bool, out: str, progress: bool = True, drivers: str | None = None,
    cav_barrier: str | None = None,
) -> None:
    # the one lookup of --method; --cav-barrier picks the registered variant (m5 + braking ->
    # m5-braking, methods.resolve_method)
    m = resolve_method(method, cav_barrier)
    check_barrier_applies(cav_barrier, [m])  # m2 has no layer: the flag would do nothing
    if not m.trainable:  # m5 + informed / jerk: a variant that runs m5's own policy
        have = sorted({REGISTRY[v].cav_barrier for (b, _), v in BARRIER_VARIANTS.items()
                       if b == method and REGISTRY[v].trainable})
        raise ConfigError(
            f"field 'safety.cav_barrier': {m.id} runs {m.policy}'s policy behind the {m.cav_barrier} "
            f"barrier; no policy is trained with it; allowed for {method}: {', '.join(have)}")
    if out.strip():  # another process trains into out now (train() itself holds the lock)
        check_unlocked(out)
    plan = prepare_run_dir(out, resume)  # the raw string: "" is refused, not read as "."
    out_dir = plan.out
    if plan.resume:
        ck = load_checkpoint(out_dir / "checkpoint.pt", kind="train")
        cfg = build_config(ck["config"])
        if config_file is not None:  # the file with the run's flags must give the run's config
            # built as the run's own config was (run_config: the method's barrier and training
            # mix, the population's predictor), so a braking or robust-mix run resumes too
            given = run_config(
                config_file, get_method(str(ck["method"]), "checkpoint"), cfg.seed,
                episodes=cfg.mappo.episodes if episodes is None else episodes,
                envs=cfg.mappo.envs if envs is None else envs,
                drivers=cfg.drivers.population if drivers is None else drivers)
            if given.model_dump(mode="json") != cfg.model_dump(mode="json"):
                raise ConfigError(
                    f"field 'config': differs from the configuration of the run in {str(out_dir)!r} "
                    "(a resumed run keeps its settings)"
                )
        mcfg = cfg.mappo
        _check_same("method", m.id, ck["method"], out_dir)
        _check_same("seed", seed, ck["seed"], out_dir)
        _check_same("episodes", episodes, mcfg.episodes, out_dir)
        _check_same("envs", envs, mcfg.envs, out_dir)
        _check_same("drivers", drivers, cfg.drivers.population, out_dir)
        run_seed = int(ck["seed"])
    else:
        # the run's config as every training builds it (each sweep run too): the method's barrier
        # recorded, the population's predictor, m2-robust / m5-robust their training mix
        cfg = run_config(config_file, m, seed, episodes=episodes, envs=envs, drivers=drivers)
        mcfg = cfg.mappo
        run_seed = cfg.seed
    require_native(cfg, "train")
    check_train_size(cfg)
    if plan.note:
        print(f"note: {plan.note}")
    # ---- the config is validated; train() builds the trainer (environments, layer, predictor),
    # which refuses a bad layout or predictor file, before it creates or writes anything in out
    try:
        path = train(cfg, mcfg, m, run_seed, out_dir, resume=plan.resume, progress=progress)
    except TrainingDivergedError as exc:
        raise CommandError(str(exc), EXIT_DIVERGED) from None
    print(f"{m.id}: trained {mcfg.episodes} episodes (seed {run_seed}, {mcfg.envs} envs) -> {path}")
