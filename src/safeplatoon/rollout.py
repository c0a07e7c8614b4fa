"""Closed-loop batched runs: simulator + scenario + controller + metrics.

:func:`run` is the one loop over time steps used by ``simulate``, the safety regions and the
evaluation; everything inside a step is batched over environments and vehicles.

It builds the simulator with ``cfg.drivers`` (driver population, drawn afresh for the run by
the simulator's reset; :mod:`safeplatoon.population`) and, when ``cfg.v2v`` is on, puts an
:class:`~safeplatoon.observation.ObservationFilter` between the true state and the CAVs' view;
its counters then join the metrics (``v2v_delayed_steps``, ``v2v_dropped``, ``v2v_noisy``,
``v2v_clamped``: only present when the filter is, so that default runs report exactly the same
keys as before).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from .config import Config
from .controllers import Controller
from .metrics import MetricsAccumulator, reward
from .observation import make_observation_filter
from .progress import progress_bar
from .scenarios import Scenario, make_scenario
from .simulator import PlatoonSimulator, PlatoonState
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


@dataclass
class RunResult:
    metrics: dict[str, Tensor]
    stats: dict[str, Tensor]
    trajectory: Trajectory | None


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

    ``progress``: label of a bar over the steps (:func:`~safeplatoon.progress.progress_bar`: shown
    on a terminal only, removed when done); ``None`` (default): no bar, no per-step cost.
    ``replicas``: the batch is that many copies of ``batch_size / replicas`` episodes with the same
    drawn drivers, HDV noise and V2V draws (:class:`~safeplatoon.simulator.PlatoonSimulator`);
    the scenario's own draws are not repeated. ``observer``: called with the true state after
    every step (e.g. to score predictions against the accelerations applied)."""
    pc = cfg.platoon
    T = pc.steps if steps is None else steps
    seed = cfg.seed if seed is None else seed
    sim = PlatoonSimulator(pc, batch_size, seed=seed, drivers=cfg.drivers, replicas=replicas)
    scen = scenario or make_scenario(cfg.scenario, pc, batch_size, generator=sim.generator, dtype=sim.dtype)
    layout = Layout.from_config(pc)
    sim.reset(v0=scen.initial_head_velocity())
    filt = make_observation_filter(cfg.v2v, batch_size, pc.n, seed=seed, dtype=sim.dtype, replicas=replicas)
    seen = None if filt is None else filt.reset(sim.state)
    controller.reset(batch_size)
    acc = MetricsAccumulator(pc, cfg.reward, batch_size, sim.dtype)
    rec_s, rec_v, rec_a = [], [], []
    bar = progress_bar(T, progress, unit="step", leave=False) if progress is not None else None
    if bar is not None and bar.disable:
        bar = None
    rec_o: list[tuple[Tensor, Tensor, Tensor]] = []
    with torch.no_grad():
        for k in range(T):
            st = sim.state
            acc.observe_action_state(st)
            if seen is None:
                u = controller.act(make_view(layout, st, pc.dt))
            else:
                u = controller.act(make_view(layout, seen, pc.dt))
                if record:
                    rec_o.append((seen.s, seen.v, seen.a))
            if record:
                rec_s.append(st.s)
                rec_v.append(st.v)
            new = sim.step(u, scen)
            if observer is not None:
                observer(new)
            if record:
                rec_a.append(new.a)
            acc.observe_reward(reward(new, pc, cfg.reward)[0])
            if bar is not None:
                bar.update()
            if filt is not None and k + 1 < T:
                seen = filt.observe(new)
        acc.observe_safety(sim.state)
    if bar is not None:
        bar.close()
    traj = None
    if record:
        traj = Trajectory(
            torch.stack(rec_s),
            torch.stack(rec_v),
            torch.stack(rec_a),
            sim.state.s.clone(),
            sim.state.v.clone(),
            pc.dt,
        )
        if rec_o:
            traj.obs_s, traj.obs_v, traj.obs_a = (torch.stack(x) for x in zip(*rec_o, strict=True))
    metrics = acc.summary(pc.dt)
    if filt is not None:
        metrics |= filt.counts()
    return RunResult(metrics, controller.stats(), traj)
