"""The controller of a benchmark method (m1..m5), from the shipped files or a checkpoint."""

from __future__ import annotations

from typing import Any

from ..config import Config, ConfigError
from ..controllers import CarFollowingController, Controller
from ..io import load_torch_file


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
    # deferred: the MAPPO stack (and the numba QP solver behind its layer) loads only for a learned
    # method, so an m1 command starts ~0.15 s faster
    from ..marl.policy import PolicyController, load_policy

    # m2..m5: a MAPPO policy from --checkpoint, else the shipped one (safeplatoon/data/policies)
    return PolicyController(checkpoint if checkpoint is not None else load_policy(name), cfg, name)
