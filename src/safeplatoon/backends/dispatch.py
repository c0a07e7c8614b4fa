"""The one switch between the simulators (config field ``backend``: ``native`` | ``sumo``).

- :func:`with_backend`: the ``--backend`` flag of ``simulate``, ``regions``, ``calibrate`` (and
  ``stress``): sets ``backend``, refuses what the backend cannot run before any work
  (:func:`check_backend`) and, for SUMO drivers, points M3-M5 at the predictor calibrated on
  them (:func:`sumo_predictor_path`) unless the config names one (``mappo.predictor_file``).
- :class:`Backend`: what a simulator offers a batched run (:func:`backend_of` gives the one
  ``cfg.backend`` names): :class:`NativeBackend` (:func:`safeplatoon.loop.rollout.run`: replicated
  draws and a per-step observer) and :class:`SumoBackend` (:func:`safeplatoon.backends.sumo.run`,
  split into ``sumo.workers`` Ray tasks when above 1; neither replicas nor an observer, its runs
  share one Ray session through :meth:`Backend.session`).
- :func:`run_backend`: :func:`safeplatoon.loop.rollout.run` on the backend of ``cfg``. Every library
  function that simulates for a command (the experiments of
  :mod:`safeplatoon.evaluation.experiment`, predictor data, coverage) goes through it, so no
  command has per-backend code beyond the flag.
"""

from __future__ import annotations

import contextlib
import copy
import itertools
from collections.abc import Callable, Iterator
from importlib import resources
from pathlib import Path
from typing import Any, Protocol

from ..config import Config, ConfigError
from ..loop.controllers import Controller
from ..loop.rollout import RunResult, run
from ..platoon.scenarios import Scenario
from ..platoon.simulator import PlatoonState
from ..runtime.distributed import map_tasks, ray_session  # imports Ray only when tasks run
from . import BACKENDS
from . import sumo as sumo_backend

# Shipped predictors calibrated on SUMO drivers (data/predictors/README.md says how each was made),
# per sumo.hdv_model; the Krauss one is for its calibrated sigma only [ours].
SUMO_PREDICTORS: dict[str, str] = {"idm": "sumo-idm.pt", "krauss": "sumo-krauss.pt"}
KRAUSS_PREDICTOR_SIGMA = 0.5  # [SUMO default] the sigma sumo-krauss.pt was calibrated at


def sumo_predictor_path(cfg: Config) -> Path | None:
    """The shipped predictor calibrated on the SUMO drivers of ``cfg`` (``sumo.hdv_model``; for
    Krauss only at ``sigma = 0.5``), or ``None`` when there is none (the file may also be absent
    in a source tree that has not shipped it: the caller checks)."""
    sc = cfg.sumo
    name = SUMO_PREDICTORS.get(sc.hdv_model)
    if name is None or (sc.hdv_model == "krauss" and sc.sigma != KRAUSS_PREDICTOR_SIGMA):
        return None
    return Path(str(resources.files("safeplatoon") / "data" / "predictors" / name))


def check_backend(cfg: Config) -> None:
    """Refuse, before any work, what ``cfg.backend`` cannot run (one :class:`ConfigError` line):
    for ``sumo`` the missing extra (how to install it) and the SUMO-specific config checks."""
    if cfg.backend == "sumo":
        sumo_backend.import_libsumo()
        sumo_backend.check_sumo_config(cfg)


def with_backend(cfg: Config, backend: str | None, *, predictor: bool = True) -> Config:
    """``cfg`` with ``backend`` (``None``: the config's own), checked by :func:`check_backend`.

    ``predictor``: under ``sumo``, also point ``mappo.predictor_file`` at the shipped predictor
    calibrated on the SUMO drivers when the config names none and that file exists."""
    if backend is not None:
        if backend not in BACKENDS:
            raise ConfigError(f"field 'backend': got {backend!r}; allowed values: {', '.join(BACKENDS)}")
        cfg = cfg.model_copy(update={"backend": backend})
    check_backend(cfg)
    if predictor and cfg.backend == "sumo" and cfg.mappo.predictor_file is None:
        path = sumo_predictor_path(cfg)
        if path is not None and path.is_file():
            cfg = cfg.model_copy(update={"mappo": cfg.mappo.model_copy(update={"predictor_file": str(path)})})
    return cfg


def require_native(cfg: Config, what: str) -> None:
    """Refuse ``backend: sumo`` for a command that only runs the native simulator (one line)."""
    if cfg.backend != "native":
        raise ConfigError(f"field 'backend': {what} runs the native simulator only; allowed: native")


ObserverFn = Callable[[PlatoonState], None]


class Backend(Protocol):
    """A simulator for batched runs: :meth:`run` takes the arguments of
    :func:`safeplatoon.loop.rollout.run` and returns its :class:`~safeplatoon.loop.rollout.RunResult`.

    ``replicas``: whether it can repeat one block's drawn drivers, HDV noise and V2V draws for
    every block of the batch (``run(replicas=C)``); ``observer``: whether it calls an observer
    with the true state after every step. :meth:`session`: the context several runs share (the
    SUMO backend's Ray session)."""

    name: str
    replicas: bool
    observer: bool

    def run(self, cfg: Config, controller: Controller, *, batch_size: int = 1, steps: int | None = None,
            scenario: Scenario | None = None, record: bool = False, seed: int | None = None,
            progress: str | None = None, replicas: int = 1,
            observer: ObserverFn | None = None) -> RunResult: ...

    def session(self, cfg: Config) -> contextlib.AbstractContextManager[object]: ...


class NativeBackend:
    """The native batched simulator (:func:`safeplatoon.loop.rollout.run`)."""

    name, replicas, observer = "native", True, True

    def run(self, cfg: Config, controller: Controller, *, batch_size: int = 1, steps: int | None = None,
            scenario: Scenario | None = None, record: bool = False, seed: int | None = None,
            progress: str | None = None, replicas: int = 1, observer: ObserverFn | None = None) -> RunResult:
        return run(cfg, controller, batch_size=batch_size, steps=steps, scenario=scenario, record=record,
                   seed=seed, progress=progress, replicas=replicas, observer=observer)

    def session(self, cfg: Config) -> contextlib.AbstractContextManager[object]:
        return contextlib.nullcontext()


class SumoBackend:
    """Eclipse SUMO (:func:`safeplatoon.backends.sumo.run`: the episodes one after the other,
    split into ``sumo.workers`` Ray tasks when above 1, :func:`run_sumo_parallel`)."""

    name, replicas, observer = "sumo", False, False

    def run(self, cfg: Config, controller: Controller, *, batch_size: int = 1, steps: int | None = None,
            scenario: Scenario | None = None, record: bool = False, seed: int | None = None,
            progress: str | None = None, replicas: int = 1, observer: ObserverFn | None = None) -> RunResult:
        bad = [n for n, on in (("observer", observer is not None), ("replicas", replicas != 1)) if on]
        if bad:
            raise ConfigError(f"field 'backend': {', '.join(bad)} need the native backend")
        kw: dict[str, Any] = {"batch_size": batch_size, "steps": steps, "scenario": scenario,
                              "record": record, "seed": seed, "progress": progress}
        chunks = episode_chunks(batch_size, cfg.sumo.workers)
        if len(chunks) == 1:
            return sumo_backend.run(cfg, controller, **kw)
        return run_sumo_parallel(cfg, controller, chunks, **kw)

    @contextlib.contextmanager
    def session(self, cfg: Config) -> Iterator[object]:
        """One Ray session of ``sumo.workers`` CPUs for the runs of the block (none for 1)."""
        if cfg.sumo.workers > 1:
            with ray_session(num_cpus=cfg.sumo.workers) as s:
                yield s
        else:
            yield None


def backend_of(cfg: Config) -> Backend:
    """The :class:`Backend` that ``cfg.backend`` names."""
    if cfg.backend == "sumo":
        return SumoBackend()
    return NativeBackend()


def run_backend(
    cfg: Config,
    controller: Controller,
    *,
    batch_size: int = 1,
    steps: int | None = None,
    scenario: Scenario | None = None,
    record: bool = False,
    seed: int | None = None,
    progress: str | None = None,
    **native_only: Any,
) -> RunResult:
    """:func:`safeplatoon.loop.rollout.run` on the simulator ``cfg.backend`` names (same arguments,
    same :class:`~safeplatoon.loop.rollout.RunResult`). Options only the native loop has
    (``native_only``: ``replicas``, ``observer``) are refused under ``sumo``."""
    backend = backend_of(cfg)
    if native_only and not backend.observer:
        raise ConfigError(f"field 'backend': {', '.join(sorted(native_only))} need the native backend")
    return backend.run(cfg, controller, batch_size=batch_size, steps=steps, scenario=scenario, record=record,
                       seed=seed, progress=progress, **native_only)


def episode_chunks(batch_size: int, workers: int) -> list[range]:
    """Episodes ``0..batch_size-1`` in ``min(workers, batch_size)`` contiguous parts, sizes
    differing by at most one (the first ones larger)."""
    k = max(1, min(workers, batch_size))
    q, r = divmod(batch_size, k)
    bounds = [0]
    for i in range(k):
        bounds.append(bounds[-1] + q + (i < r))
    return [range(lo, hi) for lo, hi in itertools.pairwise(bounds)]


def _sumo_part(cfg: Config, controller: Controller, envs: range, kw: dict[str, Any]) -> RunResult:
    """One Ray task: episodes ``envs`` of the batch in this worker's SUMO simulation."""
    return sumo_backend.run(cfg, controller, envs=envs, **kw)


def run_sumo_parallel(cfg: Config, controller: Controller, chunks: list[range], *,
                      progress: str | None = None, scenario: Scenario | None = None, **kw: Any) -> RunResult:
    """:func:`safeplatoon.backends.sumo.run` with the batch split into ``chunks``, one Ray task
    each (:func:`safeplatoon.runtime.distributed.map_tasks`; libsumo holds one simulation per process),
    joined by :func:`~safeplatoon.backends.sumo.merge_results`. Episode ``b`` depends only on
    ``(cfg, seed, b)``, so the result equals the sequential run's (``tests/test_backends_dispatch.py``).
    The scenario travels without its generator: every episode draws from its own, seeded by
    ``(seed, b)`` (:func:`~safeplatoon.backends.sumo.scenario_row`)."""
    if scenario is not None:
        scenario = copy.copy(scenario)
        scenario.generator = None
    kw = {**kw, "scenario": scenario}
    parts = map_tasks(_sumo_part, [(cfg, controller, c, kw) for c in chunks],
                      desc=progress or "sumo episodes", progress=None if progress else False)
    return sumo_backend.merge_results(parts)  # type: ignore[arg-type]
