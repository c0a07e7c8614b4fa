"""The controller of a registered method (:mod:`safeplatoon.methods`), from the shipped files or a
checkpoint."""

from __future__ import annotations

from typing import Any

from ..config import Config, ConfigError
from ..loop.controllers import CarFollowingController, Controller, LinearController
from ..methods import REGISTRY, Method, require_method
from ..runtime.io import load_torch_file

# the policy ids a learned method runs (the keys mappo.policy_files takes)
LEARNED_POLICIES: tuple[str, ...] = tuple(dict.fromkeys(m.policy for m in REGISTRY.values() if m.policy))


def check_checkpoint(path: str | None) -> dict[str, Any] | None:
    """Load a policy checkpoint, refusing missing or corrupt files with one clear line."""
    if path is None:
        return None
    ck = load_torch_file(path)
    if not isinstance(ck, dict) or "format" not in ck:
        raise ConfigError(f"field 'checkpoint': {str(path)!r} is not a safeplatoon checkpoint")
    return ck


def make_controller(method: Method, cfg: Config, checkpoint: dict[str, Any] | None = None) -> Controller:
    """The controller of ``method`` (resolved once where its name entered,
    :func:`~safeplatoon.methods.resolve_method`) for this config: the car-following CAVs or the
    classical CTH-ACC feedback (config ``linear``), behind the method's layer if it has one, or the
    method's MAPPO policy from ``checkpoint``, else the shipped one
    (``safeplatoon/data/policies/<policy>.pt``), behind its own layer. A config whose
    ``safety.cav_barrier`` is not ``"paper"`` must come with the method's variant with that barrier
    (``resolve_method("m5", "braking")`` -> ``m5-braking``); a layered method with another barrier
    is one :class:`ConfigError` line."""
    method = require_method(method, "make_controller")
    barrier = cfg.safety.cav_barrier
    if barrier != "paper" and method.layer is not None and method.cav_barrier != barrier:
        raise ConfigError(
            f"field 'safety.cav_barrier': the config has the {barrier} barrier, controller {method.id} "
            f"runs the {method.cav_barrier} one; resolve the controller with that barrier "
            f"(safeplatoon.methods.resolve_method({method.id!r}, {barrier!r}))")
    if not method.learned:
        if checkpoint is not None:
            raise ConfigError(f"field 'checkpoint': controller {method.id} takes no checkpoint")
        ctrl: Controller = (LinearController(cfg.platoon, cfg.linear) if method.controller == "linear"
                            else CarFollowingController(cfg.platoon))
        if method.layer is None:
            return ctrl
        # deferred: the numba QP solver loads only for a method with a layer
        from ..safety import with_safety

        return with_safety(ctrl, cfg, cfg.safety.model_copy(update={"mode": method.safety}))
    # deferred: the MAPPO stack (and the numba QP solver behind its layer) loads only for a learned
    # method, so an m1 command starts ~0.15 s faster
    from ..marl.policy import PolicyController, load_policy

    files = cfg.mappo.policy_files
    bad = sorted(k for k in files if k not in LEARNED_POLICIES)
    if bad:
        raise ConfigError(f"field 'mappo.policy_files': unknown policy {bad[0]!r}; allowed keys: "
                          f"{', '.join(LEARNED_POLICIES)}")
    if checkpoint is None and method.policy in files:
        checkpoint = check_checkpoint(files[method.policy])

    return PolicyController(checkpoint if checkpoint is not None else load_policy(method), cfg, method)
