"""What every command shares: the one place a command's config is resolved, the stated size
limits checked before any work, and the exit codes.

Exit codes: :mod:`.exits` (light, so that the CLI answers ``--help`` without loading torch).

Size limits [ours]
    A command's memory is estimated from its sizes before any work, with per-element costs
    measured on this package (peak resident memory of two runs of different size, the
    difference divided by the extra elements, rounded up), and compared with
    :data:`MEMORY_BUDGET`; the refusal states the largest allowed value.

    ===========  ======================================================  ==================
    command      estimate                                                measured
    ===========  ======================================================  ==================
    simulate     ``steps x (n + 1) x 600 B`` (recorded trajectory and     535 B, n = 7,
                 its CSV rows)                                            steps 2e4 vs 2e5
    regions      ``grid^2 x controllers x (n + 1) x 400 B`` (the batch of  300 B, n = 7, M1-M5,
                 every cell; no trajectory is recorded)                   grid 20 vs 60
    train        ``(batch_size + envs) x (n + 1) x 1300 B`` (the rollout   1030 B, n = 7, M4,
                 buffer of one update)                                    batch 1024 vs 32768
    calibrate    ``conformal.envs x steps x (n + 1) x 512 B`` (recorded   [ours] bound, not
                 rollouts and their feature rows)                         measured
    ===========  ======================================================  ==================

    ``train`` also refuses more than :data:`MAX_UPDATES` PPO updates (``log.csv`` is rewritten
    after every update), and ``regions`` more than :data:`MAX_REGION_STEPS` steps per run (its
    memory does not grow with the steps, its time does: every cell runs every step).
"""

from __future__ import annotations

import math
from typing import Any

from ..config import Config, ConfigError, resolve_config
from ..methods import BARRIER_VARIANTS, UNLAYERED, Method
from ..platoon.population import check_config

MEMORY_BUDGET = 4 * 2**30  # [ours] bytes a command may plan to hold (4 GiB)
SIMULATE_BYTES = 600  # [ours, measured 535] per recorded vehicle-step of ``simulate``
REGIONS_BYTES = 400  # [ours, measured 300] per vehicle of one cell of ``regions``
TRAIN_BYTES = 1300  # [ours, measured 1030] per vehicle of one stored transition of ``train``
CALIBRATE_BYTES = 512  # [ours] per recorded vehicle-step of ``calibrate``'s rollouts
MAX_UPDATES = 10_000  # [ours] PPO updates of one run (the paper's budget is 220)
MAX_REGION_STEPS = 100_000  # [ours] steps per run of ``regions`` (100 x the paper's 1000)


def resolve(config_file: str | None, **flags: Any) -> Config:
    """The command's config (:func:`~safeplatoon.config.resolve_config`: file, then flags) with
    the checks that need several sections (:func:`safeplatoon.platoon.population.check_config`: driver
    population against the platoon), so every command refuses a bad combination before any work."""
    cfg = resolve_config(config_file, **flags)
    check_config(cfg)
    return cfg


def _gib(b: float) -> str:
    return f"{b / 2**30:.2f} GiB"


def check_memory(field: str, got: int, per_unit: float, what: str) -> None:
    """Refuse ``got`` units of ``per_unit`` bytes each above :data:`MEMORY_BUDGET`, naming
    ``field`` and the largest allowed value."""
    need = got * per_unit
    if need > MEMORY_BUDGET:
        most = math.floor(MEMORY_BUDGET / per_unit)
        raise ConfigError(
            f"field '{field}': got {got}, about {_gib(need)} of memory ({what}); allowed: at most "
            f"{most} within the {_gib(MEMORY_BUDGET)} budget"
        )


def check_simulate_size(cfg: Config) -> None:
    """``simulate`` records every step of every vehicle: ``steps x (n + 1) x`` :data:`SIMULATE_BYTES`."""
    pc = cfg.platoon
    check_memory("platoon.steps", pc.steps, (pc.n + 1) * SIMULATE_BYTES,
                 f"{SIMULATE_BYTES} B per recorded vehicle-step, n = {pc.n}")


def check_regions_size(cfg: Config, grid: int, controllers: int) -> None:
    """``regions`` runs ``grid^2 x controllers`` platoons in one batch, for at most
    :data:`MAX_REGION_STEPS` steps."""
    n = cfg.platoon.n
    if cfg.platoon.steps > MAX_REGION_STEPS:
        raise ConfigError(
            f"field 'platoon.steps': got {cfg.platoon.steps}; allowed: at most {MAX_REGION_STEPS} steps per "
            "run of regions"
        )
    check_memory("grid", grid * grid * controllers, (n + 1) * REGIONS_BYTES,
                 f"grid^2 x {controllers} controllers platoons, {REGIONS_BYTES} B per vehicle, n = {n}")


def check_train_size(cfg: Config) -> None:
    """``train``: at most :data:`MAX_UPDATES` updates, one update's transitions within the budget."""
    mc, pc = cfg.mappo, cfg.platoon
    updates = mc.num_updates(pc.steps)
    if updates > MAX_UPDATES:
        most = MAX_UPDATES * mc.batch_size // pc.steps
        raise ConfigError(
            f"field 'mappo.episodes': got {mc.episodes}, {updates} PPO updates; allowed: at most "
            f"{MAX_UPDATES} updates, i.e. episodes <= {most} with batch_size {mc.batch_size} and "
            f"{pc.steps} steps"
        )
    check_memory("mappo.batch_size", mc.batch_size + mc.envs, (pc.n + 1) * TRAIN_BYTES,
                 f"transitions of one update plus envs, {TRAIN_BYTES} B per vehicle, n = {pc.n}")


def check_calibrate_size(cfg: Config) -> None:
    """``calibrate`` records ``conformal.envs`` rollouts of ``steps`` steps."""
    cc, pc = cfg.conformal, cfg.platoon
    steps = cc.steps or pc.steps
    check_memory("conformal.envs", cc.envs, steps * (pc.n + 1) * CALIBRATE_BYTES,
                 f"rollouts of {steps} steps, {CALIBRATE_BYTES} B per vehicle-step, n = {pc.n}")


def check_barrier_applies(
    cav_barrier: str | None, controllers: list[Method], safety: str | None = None
) -> None:
    """Refuse ``--cav-barrier`` where no controller of the run has a safety layer (``m2``, ``m1``
    without ``--safety``): the barrier would do nothing. ``controllers``: the methods the run uses
    (resolved with the flag, :func:`~safeplatoon.methods.resolve_method`); ``safety``: for a
    command with ``--safety`` (``simulate``), the layer mode a layer-less controller runs behind
    (``"none"``: no layer). One line in the words of :meth:`~safeplatoon.methods.Method.with_barrier`'s
    refusal (m3 with braking)."""
    if cav_barrier is None or safety not in (None, "none"):
        return
    if any(c.layer is not None for c in controllers):
        return
    have = sorted({k for (k, b) in BARRIER_VARIANTS if b == cav_barrier and k not in UNLAYERED})
    bare = ", ".join(UNLAYERED)
    also = f"; or {bare} with --safety" if safety is not None else ""
    names = ", ".join(c.id for c in controllers)
    raise ConfigError(
        f"field 'safety.cav_barrier': {names} run{'s' if len(controllers) == 1 else ''} without a safety "
        f"layer, so the {cav_barrier} barrier would do nothing; {cav_barrier} is available for: "
        f"{', '.join(have) or 'none'}{also}"
    )


def check_escape_applies(cfg: Config, barriers: list[str]) -> None:
    """Refuse ``safety.escape_tau`` (``--escape-tau`` or the config) where no controller of the
    run has the jerk barrier, the only one that reads it; ``barriers``: the CAV barrier of each
    controller's layer (none for a layer-less one)."""
    if cfg.safety.escape_tau is None or "jerk" in barriers:
        return
    raise ConfigError(
        f"field 'safety.escape_tau': only the jerk barrier reads it and no controller of the run has "
        f"it (barriers: {', '.join(barriers) or 'no layer'}); allowed: with --cav-barrier jerk, m4-jerk "
        f"or m5-jerk"
    )


def under_config(method: Method, cfg: Config) -> Method:
    """The method a command runs for ``method`` (resolved from the user's name and
    ``--cav-barrier``) under ``cfg``: its variant with the config's ``safety.cav_barrier`` where a
    config file sets one other than the paper's (with the flag the config holds the flag's
    barrier, and this is ``method`` itself)."""
    b = cfg.safety.cav_barrier
    return method.with_barrier(b if b != "paper" else None)
