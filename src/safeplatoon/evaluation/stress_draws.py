"""The randomized safety-critical episodes of ``safeplatoon stress``: their draws and their scenario.

Every episode ``i = 0..N-1`` draws its disturbance from the ``stress`` config section
(:class:`~safeplatoon.config.StressConfig`): which scenario (paper scenario 1, a vehicle brakes;
or scenario 2, an HDV behind the first CAV accelerates irrationally), which vehicle, magnitude,
duration and onset, from one generator seeded by ``(seed, "stress")`` (:func:`draw_episodes`).
:class:`StressScenario` runs each environment's own draw; :func:`stress_episodes` is the
:class:`~.experiment.EpisodeSet` of the draws (every controller on the same episodes, the
simulator's drivers, HDV noise and V2V draws repeated for every controller: ``replicas``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..config import Config, ConfigError, StressConfig
from ..platoon.population import derive_seed
from ..platoon.scenarios import HeadCommand, Scenario
from .experiment import EpisodeSet

KIND_BRAKE, KIND_ACCEL = 0, 1
KIND_NAMES = {KIND_BRAKE: "brake", KIND_ACCEL: "hdv-accel"}


@dataclass(frozen=True)
class StressDraws:
    """The drawn disturbances of ``N`` episodes, each ``(N,)``: ``kind`` (0 brake, 1 hdv-accel),
    ``vehicle`` (0 = the head), ``magnitude`` (m/s^2), ``duration`` and ``onset`` (s)."""

    kind: Tensor
    vehicle: Tensor
    magnitude: Tensor
    duration: Tensor
    onset: Tensor

    @property
    def N(self) -> int:
        return int(self.kind.numel())

    def repeat(self, times: int) -> StressDraws:
        return StressDraws(*(t.repeat(times) for t in (self.kind, self.vehicle, self.magnitude,
                                                        self.duration, self.onset)))


def accel_vehicles(sc: StressConfig, cfg: Config) -> list[int]:
    """The HDVs that may turn irrational: ``stress.accel_vehicles``, else every HDV behind the
    first CAV."""
    pc = cfg.platoon
    if sc.accel_vehicles is not None:
        return list(sc.accel_vehicles)
    return [i for i in pc.hdvs if i > pc.first_cav]


def check_stress(cfg: Config) -> None:
    """Checks of the ``stress`` section against the platoon: one :class:`ConfigError` line."""
    sc, pc = cfg.stress, cfg.platoon
    if not pc.cavs:
        raise ConfigError("field 'platoon.cavs': stress needs at least one CAV")
    bad = [i for i in sc.brake_vehicles if not 0 <= i <= pc.n]
    if bad:
        raise ConfigError(f"field 'stress.brake_vehicles': {bad} outside 0..{pc.n}")
    acc = accel_vehicles(sc, cfg)
    if sc.scenario != "brake":
        if not acc:
            raise ConfigError(
                "field 'stress.accel_vehicles': the platoon has no HDV behind the first CAV; name some"
            )
        badh = [i for i in acc if i not in pc.hdvs]
        if badh:
            raise ConfigError(f"field 'stress.accel_vehicles': {badh} are not HDVs; allowed: {pc.hdvs}")


def draw_episodes(cfg: Config, N: int, seed: int) -> StressDraws:
    """``N`` episodes from one ``torch.rand((N, 5))`` of a generator seeded by
    ``derive_seed(seed, "stress")``: episode ``i`` depends on ``(seed, i)`` only (columns: kind,
    magnitude, duration, onset, vehicle)."""
    sc = cfg.stress
    g = torch.Generator().manual_seed(derive_seed(seed, "stress"))
    U = torch.rand((N, 5), generator=g, dtype=torch.float64)
    if sc.scenario == "brake":
        kind = torch.full((N,), KIND_BRAKE, dtype=torch.long)
    elif sc.scenario == "hdv-accel":
        kind = torch.full((N,), KIND_ACCEL, dtype=torch.long)
    else:
        kind = (U[:, 0] >= 0.5).long()
    is_b = kind == KIND_BRAKE

    def lerp(r: tuple[float, float], u: Tensor) -> Tensor:
        return r[0] + (r[1] - r[0]) * u

    def pick(options: list[int], u: Tensor) -> Tensor:
        opts = torch.tensor(options or [0], dtype=torch.long)
        return opts[(u * len(opts)).floor().long().clamp_max(len(opts) - 1)]

    mag = torch.where(is_b, lerp(sc.brake_magnitude, U[:, 1]), lerp(sc.accel_magnitude, U[:, 1]))
    dur = torch.where(is_b, lerp(sc.brake_duration, U[:, 2]), lerp(sc.accel_duration, U[:, 2]))
    onset = lerp(sc.onset, U[:, 3])
    acc = accel_vehicles(sc, cfg) if sc.scenario != "brake" else []
    veh = torch.where(is_b, pick(sc.brake_vehicles, U[:, 4]), pick(acc, U[:, 4]))
    return StressDraws(kind, veh, mag, dur, onset)


class StressScenario(Scenario):
    """Per-environment scenario 1 or 2 (:class:`~safeplatoon.platoon.scenarios.Scenario` with the kind
    and the disturbed vehicle per environment).

    ``kind == brake``: vehicle 0 brakes through :meth:`head`, a follower through
    :meth:`override`, both with :meth:`Scenario.brake_profile` (``-a`` for ``d`` s, then ``+a``
    for ``d`` s back to at most ``v*``). ``kind == hdv-accel``: the follower accelerates at
    ``+a`` for ``d`` s from the onset, ignoring its model (paper scenario 2).

    ``per_env_fields``: the ``(B,)`` attributes beyond magnitude, duration and start that one
    environment's row of the scenario keeps (:func:`safeplatoon.backends.sumo.scenario_row`)."""

    per_env_fields = ("kind", "veh", "_head_brakes", "_follower", "_is_brake")

    def __init__(self, cfg: Config, episodes: StressDraws, dtype: torch.dtype = torch.float64) -> None:
        super().__init__(
            "brake", cfg.platoon, episodes.N,
            magnitude=episodes.magnitude, duration=episodes.duration, start=episodes.onset, dtype=dtype,
        )
        self.kind = episodes.kind.clone()
        self.veh = episodes.vehicle.clone()
        self._head_brakes = (self.kind == KIND_BRAKE) & (self.veh == 0)
        self._follower = self.veh.clamp_min(1)  # the column an override writes (unused where off)
        self._is_brake = self.kind == KIND_BRAKE

    def head(self, k: int, v0: Tensor) -> HeadCommand:
        t = k * self.p.dt
        a = self.brake_profile(t, v0)
        return HeadCommand("accel", torch.where(self._head_brakes, a, torch.zeros_like(a)))

    def override(self, k: int, v: Tensor) -> tuple[Tensor, Tensor, Tensor]:  # type: ignore[override]
        t = k * self.p.dt
        s0, d = self.start, self.duration
        vb = v.gather(1, self._follower[:, None])[:, 0]
        brake_on = self._is_brake & (self.veh > 0) & self._window(t, s0, s0 + 2 * d)
        accel_on = ~self._is_brake & self._window(t, s0, s0 + d)
        acc = torch.where(self._is_brake, self.brake_profile(t, vb), self.magnitude)
        return self._follower, brake_on | accel_on, acc


def stress_episodes(cfg: Config, draws: StressDraws, seed: int, *, progress: bool = True) -> EpisodeSet:
    """The :class:`~.experiment.EpisodeSet` of ``draws``: :class:`StressScenario` rows repeated for
    every controller, the simulator (seeded ``seed``) drawing drivers, HDV noise and V2V
    imperfections once for all of them (``replicas``), ``stress.steps`` steps."""
    sc = cfg.stress

    def build(run_cfg: Config, blocks: int) -> Scenario:
        return StressScenario(run_cfg, draws.repeat(blocks))

    label = f"stress {sc.scenario} ({{episodes}} episodes x {{names}}, {cfg.backend})" if progress else None
    return EpisodeSet(cfg.scenario, draws.N, build=build, seed=seed, steps=sc.steps, replicas=True,
                      label=label)
