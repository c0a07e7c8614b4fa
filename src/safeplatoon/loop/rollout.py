"""Closed-loop batched runs: simulator + scenario + controller + metrics.

:func:`closed_loop` is the one loop over time steps: :func:`run` (the native batched simulator,
used by ``simulate``, the safety regions and the evaluation) and the SUMO backend's episodes
(:mod:`safeplatoon.backends.sumo`, one platoon at a time, stopping at the first collision) both
step through it; everything inside a step is batched over environments and vehicles.

:func:`run` builds the simulator with ``cfg.drivers`` (driver population, drawn afresh for the
run by the simulator's reset; :mod:`safeplatoon.platoon.population`) and, when ``cfg.v2v`` is on, puts an
:class:`~safeplatoon.loop.observation.ObservationFilter` between the true state and the CAVs' view;
its counters then join the metrics (``v2v_delayed_steps``, ``v2v_dropped``, ``v2v_noisy``,
``v2v_clamped``: only present when the filter is, so that default runs report exactly the same
keys as before).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import torch
from torch import Tensor

from ..config import Config
from ..platoon.scenarios import Scenario, make_scenario
from ..platoon.simulator import PlatoonSimulator, PlatoonState
from ..runtime.progress import progress_bar
from .controllers import Controller
from .metrics import MetricsAccumulator, reward
from .observation import ObservationFilter, make_observation_filter
from .view import Layout, make_view


@dataclass
class Trajectory:
    """Recorded run: ``s (T, B, n)`` and ``v, a (T, B, n+1)`` at steps ``k = 0..T-1``, where
    ``a[k]`` is the acceleration applied from step ``k`` to ``k+1``; ``final_s/final_v`` is step T."""

    s: Tensor
    v: Tensor
    a: Tensor
    final_s: Tensor
    final_v: Tensor
    dt: float
    # what the CAVs observed at each step (only with V2V imperfections; else None = the truth):
    # obs_s (T, B, n), obs_v and obs_a (T, B, n+1), obs_a[k] = observed a_last at step k
    obs_s: Tensor | None = None
    obs_v: Tensor | None = None
    obs_a: Tensor | None = None

    def batch_slice(self, lo: int, hi: int) -> Trajectory:
        """Environments ``lo..hi-1`` (views of the same tensors)."""

        def cut(x: Tensor | None) -> Tensor | None:
            return None if x is None else x[:, lo:hi]

        return Trajectory(self.s[:, lo:hi], self.v[:, lo:hi], self.a[:, lo:hi], self.final_s[lo:hi],
                          self.final_v[lo:hi], self.dt, cut(self.obs_s), cut(self.obs_v), cut(self.obs_a))


def join_trajectories(parts: Sequence[Trajectory]) -> Trajectory:
    """The trajectories of batch parts joined along the batch, in the given order (each part
    observed, or none)."""
    if not parts:
        raise ValueError("join_trajectories needs at least one part")

    def cat(xs: list[Tensor | None], dim: int) -> Tensor | None:
        if any(x is None for x in xs):
            return None
        return torch.cat(xs, dim)  # type: ignore[arg-type]

    out = Trajectory(
        torch.cat([t.s for t in parts], 1), torch.cat([t.v for t in parts], 1),
        torch.cat([t.a for t in parts], 1),
        torch.cat([t.final_s for t in parts]), torch.cat([t.final_v for t in parts]), parts[0].dt,
    )
    if parts[0].obs_s is not None:
        out.obs_s = cat([t.obs_s for t in parts], 1)
        out.obs_v = cat([t.obs_v for t in parts], 1)
        out.obs_a = cat([t.obs_a for t in parts], 1)
    return out


@dataclass
class RunResult:
    metrics: dict[str, Tensor]
    stats: dict[str, Tensor]
    trajectory: Trajectory | None


class Stepper(Protocol):
    """What :func:`closed_loop` steps: the native :class:`~safeplatoon.platoon.simulator.PlatoonSimulator`
    or one SUMO simulation (:class:`safeplatoon.backends.sumo.SumoPlatoon`)."""

    @property
    def state(self) -> PlatoonState | None: ...

    @property
    def dtype(self) -> torch.dtype: ...

    def step(self, u_cav: Tensor, scenario: Scenario) -> PlatoonState: ...


@dataclass
class Recording:
    """The per-step records of :func:`closed_loop` (empty lists when it did not record)."""

    s: list[Tensor] = field(default_factory=list)
    v: list[Tensor] = field(default_factory=list)
    a: list[Tensor] = field(default_factory=list)
    observed: list[tuple[Tensor, Tensor, Tensor]] = field(default_factory=list)

    def trajectory(self, final: PlatoonState, dt: float, steps: int) -> Trajectory:
        """The :class:`Trajectory` of ``steps`` steps ending in ``final``; a loop stopped early
        (a SUMO episode's first collision) holds the last state frozen (``a = 0``) after it."""
        pad = steps - len(self.s)
        s = self.s + [final.s] * pad
        v = self.v + [final.v] * pad
        a = self.a + [torch.zeros_like(final.v)] * pad
        traj = Trajectory(torch.stack(s), torch.stack(v), torch.stack(a), final.s.clone(), final.v.clone(),
                          dt)
        if self.observed:
            obs = self.observed + [self.observed[-1]] * (steps - len(self.observed))
            traj.obs_s, traj.obs_v, traj.obs_a = (torch.stack(x) for x in zip(*obs, strict=True))
        return traj


def closed_loop(
    cfg: Config,
    sim: Stepper,
    controller: Controller,
    scenario: Scenario,
    filt: ObservationFilter | None,
    *,
    batch_size: int,
    steps: int,
    record: bool = False,
    observer: Callable[[PlatoonState], None] | None = None,
    bar: Any = None,
    stop: Callable[[], bool] | None = None,
) -> tuple[MetricsAccumulator, Recording]:
    """The loop over ``steps`` time steps from ``sim``'s current state (SPEC 1): the CAVs act on
    their view (the filter's observed state when ``filt`` is given, else the truth), the simulator
    steps, the reward and the safety metrics accumulate. ``observer``: called with the true state
    after every step; ``bar``: a progress bar updated per step; ``stop``: asked after every step,
    ends the loop when true (a SUMO episode at its first collision). The controller is reset to
    ``batch_size`` first. Returns the accumulator (safety already observed on the final state) and
    the records."""
    pc = cfg.platoon
    layout = Layout.from_config(pc)
    st = sim.state
    assert st is not None, "the simulator holds no state (reset or begin it first)"
    seen = None if filt is None else filt.reset(st)
    controller.reset(batch_size)
    acc = MetricsAccumulator(pc, cfg.reward, batch_size, sim.dtype)
    rec = Recording()
    with torch.no_grad():
        for k in range(steps):
            st = sim.state
            assert st is not None
            acc.observe_action_state(st)
            if seen is None:
                u = controller.act(make_view(layout, st, pc.dt))
            else:
                assert filt is not None
                u = controller.act(make_view(layout, seen, pc.dt, filt.readings()))
                if record:
                    rec.observed.append((seen.s, seen.v, seen.a))
            if record:
                rec.s.append(st.s)
                rec.v.append(st.v)
            new = sim.step(u, scenario)
            if observer is not None:
                observer(new)
            if record:
                rec.a.append(new.a)
            acc.observe_reward(reward(new, pc, cfg.reward)[0])
            if bar is not None:
                bar.update()
            if stop is not None and stop():
                break
            if filt is not None and k + 1 < steps:
                seen = filt.observe(new)
        final = sim.state
        assert final is not None
        acc.observe_safety(final)
    return acc, rec


def run(
    cfg: Config,
    controller: Controller,
    *,
    batch_size: int = 1,
    steps: int | None = None,
    scenario: Scenario | None = None,
    record: bool = False,
    seed: int | None = None,
    progress: str | None = None,
    replicas: int = 1,
    observer: Callable[[PlatoonState], None] | None = None,
) -> RunResult:
    """Simulate ``batch_size`` platoons for ``steps`` steps (default ``platoon.steps``).

    ``progress``: label of a bar over the steps (:func:`~safeplatoon.runtime.progress.progress_bar`: shown
    on a terminal only, removed when done); ``None`` (default): no bar, no per-step cost.
    ``replicas``: the batch is that many copies of ``batch_size / replicas`` episodes with the same
    drawn drivers, HDV noise and V2V draws (:class:`~safeplatoon.platoon.simulator.PlatoonSimulator`);
    the scenario's own draws are not repeated. ``observer``: called with the true state after
    every step (e.g. to score predictions against the accelerations applied)."""
    pc = cfg.platoon
    T = pc.steps if steps is None else steps
    seed = cfg.seed if seed is None else seed
    sim = PlatoonSimulator(pc, batch_size, seed=seed, drivers=cfg.drivers, replicas=replicas)
    scen = scenario or make_scenario(cfg.scenario, pc, batch_size, generator=sim.generator, dtype=sim.dtype)
    sim.reset(v0=scen.initial_head_velocity())
    filt = make_observation_filter(cfg.v2v, batch_size, pc.n, seed=seed, dtype=sim.dtype, replicas=replicas,
                                   dt=pc.dt)
    bar = progress_bar(T, progress, unit="step", leave=False) if progress is not None else None
    if bar is not None and bar.disable:
        bar = None
    acc, rec = closed_loop(cfg, sim, controller, scen, filt, batch_size=batch_size, steps=T, record=record,
                           observer=observer, bar=bar)
    if bar is not None:
        bar.close()
    traj = rec.trajectory(sim.state, pc.dt, T) if record else None
    metrics = acc.summary(pc.dt)
    if filt is not None:
        metrics |= filt.counts()
    return RunResult(metrics, controller.stats(), traj)
