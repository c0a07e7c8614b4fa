"""The robust training mix (config section ``train_mix``, :mod:`safeplatoon.config.train_mix`): per-episode,
per-environment draws of a disturbance component and of a driver population.

:func:`build_training_mix` is the one hook: :class:`~safeplatoon.rl.env.PlatoonVecEnv` calls it and
gets ``None`` for ``train_mix.name = paper`` (the environment is then exactly what it was), else a
:class:`TrainingMix` whose :class:`PopulationMix` feeds the simulator's HDV parameters and whose
:class:`MixtureScenario` drives the head vehicle and the HDV events.

Draws
-----
- Disturbance draw number ``j`` (``j = 0`` at the environment's first reset, ``+1`` at every
  later reset event) reseeds a dedicated generator with ``derive_seed(seed, "train_mix", j)``
  and takes ONE ``torch.rand((B, N_COLS))``; population draw ``j`` (the simulator's draw
  counter: 0 at construction, +1 at every reset) uses ``derive_seed(seed, "train_mix.population",
  j)``. So environment ``b``'s episode depends on ``(seed, j, b)`` only, not on the batch size,
  and the simulator's own generator (HDV noise, the paper component's per-step ``w_t``) is
  shared with nothing else of the mix.
- A masked reset redraws the whole batch and keeps the rows of the environments that reset
  (as :mod:`safeplatoon.platoon.population` does).
- Time inside an episode is counted from each environment's own reset (``k - k0_b``), because
  the RL environment's simulator keeps one step counter for all environments.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from ..config import SCENARIO_DEFAULTS, Config, ConfigError, PlatoonConfig
from ..config.drivers import DriversConfig
from ..config.train_mix import COMPONENTS, TrainMixConfig
from ..platoon.models import CarFollowingParams, build_params
from ..platoon.population import build_hdv_params, check_drivers, derive_seed
from ..platoon.scenarios import HeadCommand, Scenario, track_velocity
from ..platoon.simulator import PlatoonState

PAPER, BRAKE, SINE, HDV_ACCEL, CRUISE = range(len(COMPONENTS))
# columns of the one uniform draw per episode
_COLS = ("component", "onset", "brake_d", "brake_a", "sine_T", "sine_A", "sine_phase",
         "hdv_vehicle", "hdv_d", "hdv_a", "cruise_dv", "cruise_rate")
N_COLS = len(_COLS)
_EPS = 1e-9  # t = k dt lands on the intended side of a window edge (as Scenario._window)


def held_out() -> dict[str, tuple[float, float]]:
    """The evaluation tuples kept out of the mix, from the scenario defaults:
    brake ``(a, d)``, hdv_accel ``(a, d)``, sine ``(A, T)``."""
    b, h, s = SCENARIO_DEFAULTS["brake"], SCENARIO_DEFAULTS["hdv-accel"], SCENARIO_DEFAULTS["sine"]
    return {
        "brake": (b["magnitude"], b["duration"]),
        "hdv_accel": (h["magnitude"], h["duration"]),
        "sine": (s["magnitude"], s["period"]),
    }


def _uniform(r: tuple[float, float], u: Tensor) -> Tensor:
    return r[0] + (r[1] - r[0]) * u


def _excluding(r: tuple[float, float], centre: float, radius: float, u: Tensor, active: Tensor) -> Tensor:
    """``U(r)`` where ``active`` is False; where True, uniform on ``r`` minus the open interval
    ``(centre - radius, centre + radius)`` (inverse CDF of the remaining length)."""
    lo, hi = r
    a, b = max(lo, centre - radius), min(hi, centre + radius)
    gap = max(b - a, 0.0)
    x = lo + (hi - lo - gap) * u
    # shift the part at or above a past the interval; if the interval reaches the top of the range
    # there is nothing above it, and x <= a (a is on the open interval's edge, not inside)
    x_out = torch.where(x < a, x, x + gap) if gap > 0 and b < hi else x
    return torch.where(active, x_out, _uniform(r, u))


def _pair(
    ra: tuple[float, float], rd: tuple[float, float],
    centre: tuple[float, float], radius: tuple[float, float], ua: Tensor, ud: Tensor,
) -> tuple[Tensor, Tensor]:
    """``(a, d)`` uniform on ``ra x rd`` minus the open box around ``centre``: ``d`` first; where
    it falls in the box's band, ``a`` avoids the box's interval."""
    d = _uniform(rd, ud)
    band = (d - centre[1]).abs() < radius[1]
    return _excluding(ra, centre[0], radius[0], ua, band), d


def check_train_mix(cfg: Config) -> None:
    """Cross-section checks of a robust mix; one-line :class:`ConfigError`. A no-op for ``paper``."""
    tm, pc = cfg.train_mix, cfg.platoon
    if tm.name == "paper":
        return
    if cfg.scenario.name != "training":
        raise ConfigError(
            f"field 'scenario.name': train_mix robust replaces the training disturbance; got "
            f"{cfg.scenario.name!r}, allowed: training"
        )
    if cfg.drivers.population != "paper":
        raise ConfigError(
            f"field 'drivers.population': train_mix robust draws the population per episode from "
            f"train_mix.population_weights; got {cfg.drivers.population!r}, allowed: paper"
        )
    T = pc.steps * pc.dt
    if tm.onset[1] >= T:
        raise ConfigError(
            f"field 'train_mix.onset': upper bound {tm.onset[1]} must be below the episode length {T:g} s"
        )
    if pc.v_star + tm.cruise_delta[0] <= 0:
        raise ConfigError(
            f"field 'train_mix.cruise_delta': lower bound {tm.cruise_delta[0]} must exceed -v* = {-pc.v_star}"
        )
    if tm.start_prob > 0 and tm.start_spacing >= pc.s_star:
        raise ConfigError(
            f"field 'train_mix.start_spacing': {tm.start_spacing} must be below s* = {pc.s_star} "
            "(an initial spacing would be <= 0)"
        )
    if tm.start_prob > 0 and tm.start_velocity >= pc.v_star:
        raise ConfigError(
            f"field 'train_mix.start_velocity': {tm.start_velocity} must be below v* = {pc.v_star} "
            "(an initial speed would be <= 0)"
        )
    if tm.w_hdv_accel > 0 and not pc.hdvs:
        raise ConfigError("field 'train_mix.w_hdv_accel': the platoon has no HDV; set it to 0")
    ho = held_out()
    for f, key, rad in (("brake_magnitude", "brake", tm.holdout_magnitude_radius),
                        ("hdv_magnitude", "hdv_accel", tm.holdout_magnitude_radius),
                        ("sine_amplitude", "sine", tm.holdout_amplitude_radius)):
        lo, hi = getattr(tm, f)
        c = ho[key][0]
        if c - rad <= lo and hi <= c + rad:
            raise ConfigError(
                f"field 'train_mix.{f}': [{lo}, {hi}] lies inside the held-out neighbourhood {c} +- {rad}"
            )
    for p, w in tm.population_weights.items():
        if w > 0 and p != "paper":
            check_drivers(cfg.drivers.model_copy(update={"population": p}), pc)


class PopulationMix:
    """HDV parameters ``(B, n)`` for simulator draw ``j``: each environment's population is drawn
    from ``train_mix.population_weights`` (one ``torch.rand(B)``), its parameters as
    :func:`~safeplatoon.platoon.population.build_hdv_params` gives them for that population."""

    def __init__(self, tm: TrainMixConfig, drivers: DriversConfig, pc: PlatoonConfig, batch: int,
                 seed: int, dtype: torch.dtype) -> None:
        self.names = [p for p, w in tm.population_weights.items() if w > 0]
        w = torch.tensor([tm.population_weights[p] for p in self.names], dtype=torch.float64)
        self.cum = torch.cumsum(w / w.sum(), 0)
        self.drivers, self.pc, self.B, self.seed, self.dtype = drivers, pc, batch, seed, dtype
        self.noisy = "noisy" in self.names or pc.hdv_noise_std > 0
        self.last_pick: Tensor | None = None  # (B,) index into ``names`` of the last draw

    def _params(self, name: str, draw: int) -> CarFollowingParams:
        if name == "paper":
            p = build_params(self.pc, self.dtype)
        else:
            d = self.drivers.model_copy(update={"population": name})
            p = build_hdv_params(d, self.pc, self.B, seed=self.seed, draw=draw, dtype=self.dtype)
        shape = (self.B, self.pc.n)
        return CarFollowingParams(
            p.kind.expand(shape).clone(),
            {k: t.expand(shape).clone() for k, t in p.values.items()},
            p.noise_std.expand(shape).clone(),
        )

    def __call__(self, draw: int) -> CarFollowingParams:
        g = torch.Generator().manual_seed(derive_seed(self.seed, "train_mix.population", draw))
        u = torch.rand(self.B, generator=g, dtype=torch.float64)
        pick = torch.searchsorted(self.cum, u.contiguous(), right=True).clamp_max(len(self.names) - 1)
        self.last_pick = pick
        out = self._params(self.names[0], draw)
        for i, name in enumerate(self.names[1:], start=1):
            p, m = self._params(name, draw), (pick == i)[:, None]
            out = CarFollowingParams(torch.where(m, p.kind, out.kind),
                                     {k: torch.where(m, p.values[k], out.values[k]) for k in out.values},
                                     torch.where(m, p.noise_std, out.noise_std))
        return out


class MixtureScenario(Scenario):
    """The robust mix's head / HDV disturbances, one component per environment and episode.

    The head is always velocity-driven from the simulator's point of view: the acceleration
    components return ``v_0 + dt clip(a_0, a_min, a_max)`` (exactly the simulator's own update for
    an acceleration-driven head), the paper component ``v* + head_noise_std w_t``.
    """

    def __init__(self, tm: TrainMixConfig, platoon: PlatoonConfig, batch_size: int, *, seed: int,
                 head_noise_std: float, generator: torch.Generator | None = None,
                 dtype: torch.dtype = torch.float64) -> None:
        super().__init__("training", platoon, batch_size, head_noise_std=head_noise_std,
                         generator=generator, dtype=dtype)
        self.name = "robust-mix"
        self.tm, self.seed = tm, int(seed)
        w = torch.tensor(tm.weights, dtype=torch.float64)
        self._cum = torch.cumsum(w / w.sum(), 0)
        self._hdvs = torch.tensor(platoon.hdvs or [1], dtype=torch.long)
        self._draws = -1
        self.k0 = torch.zeros(batch_size, dtype=torch.long)
        self.params = self.draw(0)

    # ------------------------------------------------------------------ draws
    def draw(self, j: int) -> dict[str, Tensor]:
        """Draw number ``j`` for the whole batch (module docstring)."""
        tm, B, dt = self.tm, self.B, self.dtype
        g = torch.Generator().manual_seed(derive_seed(self.seed, "train_mix", j))
        U = torch.rand((B, N_COLS), generator=g, dtype=torch.float64)
        c = dict(zip(_COLS, U.unbind(1), strict=True))
        ho = held_out()
        ra, rd = tm.holdout_magnitude_radius, tm.holdout_duration_radius
        b_a, b_d = _pair(tm.brake_magnitude, tm.brake_duration, ho["brake"], (ra, rd),
                         c["brake_a"], c["brake_d"])
        h_a, h_d = _pair(tm.hdv_magnitude, tm.hdv_duration, ho["hdv_accel"], (ra, rd),
                         c["hdv_a"], c["hdv_d"])
        s_A, s_T = _pair(tm.sine_amplitude, tm.sine_period, ho["sine"],
                         (tm.holdout_amplitude_radius, tm.holdout_period_radius), c["sine_A"], c["sine_T"])
        nh = len(self._hdvs)
        veh = self._hdvs[(c["hdv_vehicle"] * nh).floor().long().clamp_max(nh - 1)]
        out = {
            "component": torch.searchsorted(self._cum, c["component"].contiguous(), right=True).clamp_max(
                len(COMPONENTS) - 1
            ),
            "onset": _uniform(tm.onset, c["onset"]),
            "brake_a": b_a, "brake_d": b_d,
            "sine_A": s_A, "sine_T": s_T, "sine_cos": c["sine_phase"] < tm.sine_cos_prob,
            "hdv_vehicle": veh, "hdv_a": h_a, "hdv_d": h_d,
            "cruise_v": self.p.v_star + _uniform(tm.cruise_delta, c["cruise_dv"]),
            "cruise_rate": _uniform(tm.cruise_rate, c["cruise_rate"]),
        }
        return {k: (v.to(dt) if v.is_floating_point() else v) for k, v in out.items()}

    def start_offsets(self, j: int) -> tuple[Tensor, Tensor]:
        """Draw number ``j``'s off-equilibrium start (``train_mix.start_*``): the followers' spacing
        and speed offsets ``(B, n)`` each, zero in the environments that start at the equilibrium
        (all of them when ``start_prob = 0``; then nothing is drawn). Its own generator
        (``derive_seed(seed, "train_mix.start", j)``), so the other draws do not change."""
        tm, B, n = self.tm, self.B, self.p.n
        zero = torch.zeros((B, n), dtype=self.dtype)
        if tm.start_prob <= 0:
            return zero, zero.clone()
        g = torch.Generator().manual_seed(derive_seed(self.seed, "train_mix.start", j))
        U = torch.rand((B, 1 + 2 * n), generator=g, dtype=torch.float64)
        on = (U[:, :1] < tm.start_prob).to(self.dtype)
        ds = on * (2 * U[:, 1 : 1 + n].to(self.dtype) - 1) * tm.start_spacing
        dv = on * (2 * U[:, 1 + n :].to(self.dtype) - 1) * tm.start_velocity
        return ds, dv

    def start_episodes(self, st: PlatoonState, mask: Tensor | None) -> None:
        """Move the equilibrium state ``st`` of the environments that just reset (``mask``; all if
        None) to the off-equilibrium start of their episode (:meth:`start_offsets` of the draw
        :meth:`begin_episodes` just made), in place. A no-op when ``start_prob = 0``."""
        if self.tm.start_prob <= 0:
            return
        ds, dv = self.start_offsets(self._draws)
        m = torch.ones(self.B, dtype=torch.bool) if mask is None else mask
        st.s = torch.where(m[:, None], st.s + ds, st.s)
        st.v = torch.where(m[:, None], torch.cat([st.v[:, :1], st.v[:, 1:] + dv], dim=1), st.v)

    def begin_episodes(self, mask: Tensor | None, k: int) -> None:
        """New episodes start at simulator step ``k`` in the environments where ``mask`` is True
        (all if None): redraw their components and parameters, restart their clocks."""
        self._draws += 1
        new = self.draw(self._draws)
        if mask is None:
            self.params = new
            self.k0 = torch.full_like(self.k0, k)
            return
        self.params = {key: torch.where(mask, new[key], old) for key, old in self.params.items()}
        self.k0 = torch.where(mask, torch.full_like(self.k0, k), self.k0)

    def state_dict(self) -> dict[str, object]:
        params = {k: v.clone() for k, v in self.params.items()}
        return {"draws": self._draws, "k0": self.k0.clone(), "params": params}

    def load_state_dict(self, sd: dict[str, object]) -> None:
        self._draws = int(sd["draws"])  # type: ignore[call-overload]
        self.k0 = sd["k0"].clone()  # type: ignore[attr-defined]
        self.params = {k: v.clone() for k, v in sd["params"].items()}  # type: ignore[attr-defined]

    # ------------------------------------------------------------------ dynamics
    def local_time(self, k: int) -> Tensor:
        """``(B,)`` seconds since each environment's episode started."""
        return (k - self.k0).to(self.dtype) * self.p.dt

    def head_acceleration(self, k: int, v0: Tensor) -> Tensor:
        """``a_0`` of the acceleration-driven components (0 for the paper component), ``(B,)``."""
        P, pc = self.params, self.p
        t = self.local_time(k)
        on = t + _EPS >= P["onset"]
        tr = t - P["onset"]
        zero = torch.zeros_like(t)
        # brake (scenario 1's profile, from the onset)
        a, d = P["brake_a"], P["brake_d"]
        dec = on & (tr + _EPS < d)
        acc = (tr + _EPS >= d) & (tr + _EPS < 2 * d)
        room = ((pc.v_star - v0) / pc.dt).clamp_min(0.0)
        a_brake = torch.where(dec, -a, torch.where(acc, torch.minimum(a, room), zero))
        # sine (either reading)
        ph = 2 * math.pi * tr / P["sine_T"]
        a_sine = torch.where(on, P["sine_A"] * torch.where(P["sine_cos"], torch.cos(ph), torch.sin(ph)), zero)
        # cruise-speed change: ramp at the drawn rate to the new cruise speed, then hold it
        a_cruise = torch.where(on, track_velocity(P["cruise_v"], v0, pc.dt, P["cruise_rate"]), zero)
        comp = P["component"]
        return torch.where(comp == BRAKE, a_brake, torch.where(comp == SINE, a_sine,
                           torch.where(comp == CRUISE, a_cruise, zero)))

    def head(self, k: int, v0: Tensor) -> HeadCommand:
        w = torch.randn(self.B, generator=self.generator, dtype=self.dtype)
        paper = self.p.v_star + self.head_noise_std * w
        a0 = self.head_acceleration(k, v0).clamp(self.p.a_min, self.p.a_max)
        is_paper = self.params["component"] == PAPER
        return HeadCommand("velocity", torch.where(is_paper, paper, v0 + self.p.dt * a0))

    def override(self, k: int, v: Tensor) -> tuple[Tensor, Tensor, Tensor] | None:  # type: ignore[override]
        """``(vehicle (B,), active (B,), accel (B,))``: the drawn HDV's event (hdv_accel only)."""
        P = self.params
        tr = self.local_time(k) - P["onset"]
        on = (P["component"] == HDV_ACCEL) & (tr + _EPS >= 0) & (tr + _EPS < P["hdv_d"])
        return P["hdv_vehicle"], on, P["hdv_a"]


@dataclass
class TrainingMix:
    """What :class:`~safeplatoon.rl.env.PlatoonVecEnv` needs for a robust mix."""

    cfg: Config
    batch: int
    seed: int
    population: PopulationMix

    def scenario(self, generator: torch.Generator, dtype: torch.dtype) -> MixtureScenario:
        return MixtureScenario(
            self.cfg.train_mix, self.cfg.platoon, self.batch, seed=self.seed,
            head_noise_std=self.cfg.scenario.head_noise_std, generator=generator, dtype=dtype,
        )


def build_training_mix(cfg: Config, batch: int, seed: int, dtype: torch.dtype) -> TrainingMix | None:
    """``None`` for ``train_mix.name = paper``; else the checked mix (raises one-line ConfigError)."""
    if cfg.train_mix.name == "paper":
        return None
    check_train_mix(cfg)
    pop = PopulationMix(cfg.train_mix, cfg.drivers, cfg.platoon, batch, seed, dtype)
    return TrainingMix(cfg, batch, seed, pop)
