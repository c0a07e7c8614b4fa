"""One shape for every evaluation: the same episodes for several controllers, run and sliced back.

An :class:`EpisodeSet` says *which* episodes (the scenario section and per-episode disturbance
parameters, seed, steps, drivers, V2V, backend); :func:`run_experiment` runs every controller on
them and returns one :class:`ControllerRun` per controller. It is the one place that stacks
controllers (:class:`~.stacked.StackedController`: controller ``c`` drives environments
``[c N, (c + 1) N)`` of one batched run), runs them on the backend of the config
(:class:`~safeplatoon.backends.dispatch.Backend`: native or SUMO) and slices the results back.

Pairing (the same episode ``i`` for every controller):

- the scenario: per-episode parameters (``params``) are repeated for every block; a scenario of
  its own (``build``) is given the number of blocks and repeats its draws itself (stress draws,
  the tiled training noise); ``from_simulator``: the run draws it from the simulator's generator
  over the whole batch (the same law for every controller, not the same realisations);
- ``replicas``: the simulator draws the drivers, HDV noise and V2V imperfections for one block and
  repeats them (:class:`~safeplatoon.platoon.simulator.PlatoonSimulator`). A backend that cannot (SUMO)
  runs each controller alone on the ``N`` episodes from the same seed instead: its episode ``i``
  depends only on ``(cfg, seed, i)`` (:mod:`safeplatoon.backends.sumo`), so it again meets the same
  drivers and disturbance under every controller.

Probes (:class:`Probe`, built per controller by a :data:`ProbeFactory`, e.g. the conformal
coverage of :mod:`safeplatoon.conformal.coverage`) measure a block beside the metrics: on a
backend with a per-step observer the probe drives the block (it wraps the controller) and sees the
true state after every step; otherwise the run is recorded and the probe scores the recording.

The factories (functions that build an :class:`EpisodeSet`): the region grids
(:func:`~.regions.region_episodes`), the case studies and the sine table
(:func:`~.case_studies.case_episodes`), the unseen training-disturbance seeds and the sine grid
(:func:`~.robustness.unseen_episodes`, :func:`~.robustness.sine_episodes`), the stress draws
(:func:`~.stress_draws.stress_episodes`), the held-out braking cases and the equilibrium gap
(:func:`~.braking.held_out_episodes`, :func:`~.braking.gap_episodes`), the randomized SUMO
evaluation (:func:`~.sumo_drivers.randomized_episodes`), the coverage rollouts
(:func:`~.coverage.coverage_episodes`) and the head-velocity profiles
(:func:`~.cycles.cycle_episodes`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Protocol

import torch
from torch import Tensor

from ..backends.dispatch import Backend, backend_of
from ..config import Config, ConfigError, ScenarioConfig
from ..config.drivers import DriversConfig, V2VConfig
from ..loop.controllers import Controller
from ..loop.rollout import Trajectory
from ..loop.view import CAVView, Layout
from ..platoon.scenarios import Scenario, make_scenario
from ..platoon.simulator import PlatoonState
from .stacked import StackedController

# the per-episode overrides make_scenario takes (safeplatoon.platoon.scenarios.make_scenario)
EPISODE_PARAMS: tuple[str, ...] = ("magnitude", "duration", "start", "speed")

ScenarioBuilder = Callable[[Config, int], Scenario]
"""``(run config, blocks) -> the batch's scenario``: ``blocks`` copies of the ``N`` episodes."""


@dataclass(frozen=True, eq=False)
class EpisodeSet:
    """``size`` episodes that every controller of an experiment runs (module docstring).

    ``scenario`` replaces the config's section for the run; ``params``: per-episode ``(size,)``
    overrides of it (:data:`EPISODE_PARAMS`), empty for the section's own values; ``build``: a
    scenario of its own instead; ``from_simulator``: no scenario here, the run draws it. ``seed``
    (``None``: the config's), ``steps`` (replaces ``platoon.steps``), ``drivers``, ``v2v`` and
    ``backend`` replace the config's when given. ``record``: keep the trajectories. ``label``: a
    progress bar's label, formatted with ``runs``, ``episodes``, ``controllers`` (counts) and
    ``names``; ``None``: no bar."""

    scenario: ScenarioConfig
    size: int
    params: Mapping[str, Tensor] = field(default_factory=dict)
    build: ScenarioBuilder | None = None
    from_simulator: bool = False
    seed: int | None = None
    steps: int | None = None
    drivers: DriversConfig | None = None
    v2v: V2VConfig | None = None
    backend: str | None = None
    replicas: bool = False
    record: bool = False
    label: str | None = None

    def __post_init__(self) -> None:
        if self.size < 1:
            raise ValueError(f"an episode set needs at least one episode, got {self.size}")
        bad = [k for k in self.params if k not in EPISODE_PARAMS]
        if bad:
            raise ValueError(f"episode parameters {bad}; allowed: {', '.join(EPISODE_PARAMS)}")
        shapes = {k: tuple(v.shape) for k, v in self.params.items() if tuple(v.shape) != (self.size,)}
        if shapes:
            raise ValueError(f"episode parameters need shape ({self.size},), got {shapes}")
        if sum((bool(self.params), self.build is not None, self.from_simulator)) > 1:
            raise ValueError("give at most one of params, build and from_simulator")

    def config(self, cfg: Config) -> Config:
        """``cfg`` as these episodes run it."""
        update: dict[str, object] = {"scenario": self.scenario}
        if self.steps is not None:
            update["platoon"] = cfg.platoon.model_copy(update={"steps": self.steps})
        for name in ("drivers", "v2v", "backend"):
            if getattr(self, name) is not None:
                update[name] = getattr(self, name)
        return cfg.model_copy(update=update)

    def scenario_for(self, cfg: Config, blocks: int) -> Scenario | None:
        """The scenario of a run of ``blocks`` copies of the episodes under ``cfg`` (the run
        config); ``None``: the run draws it (``from_simulator``)."""
        if self.build is not None:
            return self.build(cfg, blocks)
        if self.from_simulator:
            return None
        per_env = {k: v.repeat(blocks) for k, v in self.params.items()}
        return make_scenario(self.scenario, cfg.platoon, self.size * blocks, **per_env)


class Probe(Protocol):
    """A measurement of one controller's block beside the metrics. It is a controller that drives
    the block in place of ``inner`` (:meth:`act` may look at the view first) and sees the true
    state after every step (:meth:`observe`, the block's rows); on a backend without a per-step
    observer ``inner`` drives and :meth:`score_recorded` scores the recorded run instead
    (``steps_run (N,)``: the steps each episode simulated, where the backend says)."""

    name: str
    inner: Controller

    def reset(self, batch_size: int) -> None: ...

    def act(self, view: CAVView) -> Tensor: ...

    def stats(self) -> dict[str, Tensor]: ...

    def observe(self, new: PlatoonState) -> None: ...

    def score_recorded(self, trajectory: Trajectory, steps_run: Tensor | None) -> None: ...


ProbeFactory = Callable[[Controller, Layout], Probe | None]
"""``(controller, layout) -> its probe``, or ``None`` for a controller it does not measure."""


@dataclass(frozen=True, eq=False)
class ControllerRun:
    """One controller's episodes: ``metrics`` (:class:`~safeplatoon.loop.metrics.MetricsAccumulator`,
    each ``(N,)``), the controller's counters ``stats`` (float64 ``(N,)``), the recorded
    ``trajectory`` (``(T, N, ...)``, when recorded) and its ``probe`` (when one was attached)."""

    name: str
    metrics: dict[str, Tensor]
    stats: dict[str, Tensor]
    trajectory: Trajectory | None = None
    probe: Probe | None = None

    @property
    def episodes(self) -> int:
        return int(next(iter(self.metrics.values())).shape[0])

    def stat(self, key: str) -> Tensor:
        """Counter ``key`` per episode, zeros where the controller keeps none (e.g.
        ``relaxed_steps`` of a controller without a layer)."""
        if key in self.stats:
            return self.stats[key]
        return torch.zeros(self.episodes, dtype=torch.float64)


def run_experiment(
    cfg: Config,
    controllers: Mapping[str, Controller],
    episodes: EpisodeSet,
    probes: ProbeFactory | None = None,
) -> dict[str, ControllerRun]:
    """Run every controller on ``episodes`` (one batched run, controllers in blocks; one run per
    controller where the backend cannot repeat a block's draws, module docstring) and return their
    :class:`ControllerRun`, in the order of ``controllers``."""
    if not controllers:
        raise ConfigError("field 'controllers': at least one controller")
    run_cfg = episodes.config(cfg)
    backend = backend_of(run_cfg)
    if episodes.replicas and not backend.replicas:
        with backend.session(run_cfg):
            return {n: _run(run_cfg, backend, {n: c}, episodes, probes)[n] for n, c in controllers.items()}
    return _run(run_cfg, backend, controllers, episodes, probes)


def _run(
    cfg: Config, backend: Backend, controllers: Mapping[str, Controller], episodes: EpisodeSet,
    probes: ProbeFactory | None,
) -> dict[str, ControllerRun]:
    """One batched run of ``controllers`` on ``episodes`` under ``cfg`` (the run config)."""
    names, N = list(controllers), episodes.size
    C = len(names)
    layout = Layout.from_config(cfg.platoon)
    attached = {n: probes(c, layout) if probes is not None else None for n, c in controllers.items()}
    stepwise = backend.observer
    drive: list[Controller] = [p if p is not None and stepwise else controllers[n]  # type: ignore[misc]
                               for n, p in attached.items()]
    ctrl: Controller = drive[0] if C == 1 else StackedController(drive, [N] * C)
    live = {c * N: p for c, p in enumerate(attached.values()) if p is not None and stepwise}

    def observer(new: PlatoonState) -> None:
        for o, p in live.items():
            p.observe(PlatoonState(new.s[o:o + N], new.v[o:o + N], new.a[o:o + N], new.k))

    label = episodes.label
    res = backend.run(
        cfg, ctrl, batch_size=C * N, scenario=episodes.scenario_for(cfg, C), seed=episodes.seed,
        record=episodes.record or (not stepwise and any(p is not None for p in attached.values())),
        progress=None if label is None else label.format(runs=C * N, episodes=N, controllers=C,
                                                         names=", ".join(names)),
        replicas=C if episodes.replicas else 1, observer=observer if live else None,
    )
    out: dict[str, ControllerRun] = {}
    for c, n in enumerate(names):
        lo, hi = c * N, (c + 1) * N
        metrics = {k: v[lo:hi] for k, v in res.metrics.items()}
        traj = None if res.trajectory is None else res.trajectory.batch_slice(lo, hi)
        probe = attached[n]
        if probe is not None and not stepwise:
            assert traj is not None
            probe.score_recorded(traj, metrics.get("episode_steps"))
        stats = {k: v[lo:hi].to(torch.float64) for k, v in res.stats.items()}
        out[n] = ControllerRun(n, metrics, stats, traj, probe)
    return out
