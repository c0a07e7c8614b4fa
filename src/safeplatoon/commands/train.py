"""``safeplatoon train``: validate everything, then train one method (see :func:`train_command`).

Bad input (unknown method, bad numbers, bad config, an output folder that already holds a run
without ``--resume``, a resume whose settings differ from the run's) is refused before any work
with one line; no folder is created.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..config import ConfigError, build_config, resolve_config
from ..io import check_output_folder
from ..marl.checkpoint import load_checkpoint
from ..marl.mappo import train
from ..methods import get_method


def _check_same(name: str, given: Any, saved: Any, out: Path) -> None:
    if given is not None and given != saved:
        raise ConfigError(
            f"field '{name}': the run in {str(out)!r} was started with {name}={saved!r}, got {given!r} "
            "(a resumed run keeps its settings)"
        )


def train_command(
    *, method: str, episodes: int | None, seed: int | None, envs: int | None, config_file: str | None,
    resume: bool, out: str, progress: bool = True,
) -> None:
    out_dir = Path(out)
    check_output_folder(out_dir)
    ck_path = out_dir / "checkpoint.pt"
    if resume:
        if not ck_path.is_file():
            raise ConfigError(f"field 'resume': no checkpoint.pt in {str(out_dir)!r} to resume from")
        ck = load_checkpoint(ck_path, kind="train")
        cfg = build_config(ck["config"])
        if config_file is not None:
            given = resolve_config(config_file, seed=cfg.seed)
            if given.model_dump(mode="json") != cfg.model_dump(mode="json"):
                raise ConfigError(
                    f"field 'config': differs from the configuration of the run in {str(out_dir)!r} "
                    "(a resumed run keeps its settings)"
                )
        mcfg = cfg.mappo
        _check_same("method", method, ck["method"], out_dir)
        _check_same("seed", seed, ck["seed"], out_dir)
        _check_same("episodes", episodes, mcfg.episodes, out_dir)
        _check_same("envs", envs, mcfg.envs, out_dir)
        run_seed = int(ck["seed"])
    else:
        if (out_dir / "checkpoint.pt").exists() or (out_dir / "log.csv").exists():
            raise ConfigError(
                f"field 'out': {str(out_dir)!r} already holds a training run; use --resume or another --out"
            )
        cfg = resolve_config(config_file, seed=seed, **{"mappo.episodes": episodes, "mappo.envs": envs})
        cfg = get_method(method).training_config(cfg)  # m2-robust / m5-robust: their training mix
        mcfg = cfg.mappo
        run_seed = cfg.seed
    # ---- the config is validated; train() builds the trainer (environments, layer, predictor),
    # which refuses a bad layout or predictor file, before it creates or writes anything in out
    path = train(cfg, mcfg, method, run_seed, out_dir, resume=resume, progress=progress)
    print(f"{method}: trained {mcfg.episodes} episodes (seed {run_seed}, {mcfg.envs} envs) -> {path}")
