"""Disturbance scenarios (SPEC.md section 2), batched: every parameter may differ per environment.

A scenario tells the simulator, at step ``k``, how the head vehicle moves (:meth:`Scenario.head`)
and which followers ignore their model (:meth:`Scenario.override`).

==========  ================================================================================
training    ``v_0(t) = v* + w_t``, ``w_t ~ N(0, head_noise_std^2)`` i.i.d. per step (paper IV-A)
brake       vehicle ``vehicle`` (default 0, the head) brakes at ``-magnitude`` for ``duration``
            s from ``start``, then accelerates at ``+magnitude`` for ``duration`` s, capped at
            ``v*`` (paper IV-B scenario 1)
hdv-accel   follower ``vehicle`` (default HDV 5) ignores its model and accelerates at
            ``+magnitude`` from ``start`` for ``duration`` s (paper IV-B scenario 2)
sine        head acceleration ``a_0(t) = A sin(2 pi (t - start) / T)`` (paper IV-C); with
            ``sine_phase="cos"`` the zero-mean reading ``A cos(2 pi (t - start) / T)``, under
            which ``v_0`` oscillates around ``v*`` (SPEC section 2 note)
replay      head velocity replayed from a recorded trace (CSV), linearly interpolated
cruise-up   from ``start`` the head ramps at ``magnitude`` to the new cruise speed ``v* + speed``
cruise-down the same down to ``v* - speed``
stop-and-go from ``start`` the head slows at ``magnitude`` to ``speed``, holds it ``duration`` s,
            then ramps back at ``magnitude`` to ``v*``
urban       the ECE-15 urban cycle (:data:`ECE15`), normalised (:data:`URBAN_CYCLE`)
highway     the EUDC extra-urban cycle (:data:`EUDC`), normalised (:data:`HIGHWAY_CYCLE`)
==========  ================================================================================

The head is either *acceleration-driven* (brake, sine; clipped to the physical bounds like every
vehicle) or *velocity-driven* (training, replay; the given velocity is followed exactly, floored
at 0, so the disturbance is the one the paper describes).

The last five are *head-velocity profiles* (:data:`~safeplatoon.config.PROFILES`): a
piecewise-linear velocity table ``v_ref(t)`` per environment (:func:`profile_table`) that the
head *tracks* at a bounded acceleration, ``a_0(k) = clip((v_ref(t_{k+1}) - v_0(k)) / dt,
-magnitude, magnitude)`` (then clipped to ``[a_min, a_max]`` like every vehicle), the law of the
robust training mix's cruise component. Where a table's slope is within ``magnitude`` (always, for
the defaults: the ramps are at ``magnitude``, the cycles' slopes below it; a smaller bound is
refused) the head follows the
table exactly and meets its breakpoints; an acceleration command rather than a velocity keeps the
head's motion a physical one, within the actuator bounds, whatever the table.

Normalised drive cycles: a cycle's speed ``v_c`` from its start time ``t_c0`` (where it cruises at
``v_c(t_c0)``) maps affinely onto ``[speed, v*]``: ``v_ref(start + t) = speed + (v* - speed)
v_c(t_c0 + t) / v_c(t_c0)``, so the platoon starts at its equilibrium ``v*`` and a standstill of
the cycle becomes ``speed`` (default 5 m/s); the cycle's times are kept (slopes scale by
``(v* - speed) / v_c(t_c0)``).
"""

from __future__ import annotations

import copy
import csv
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ..config import PROFILES, SCENARIOS, ConfigError, PlatoonConfig, ScenarioConfig, scenario_value


@dataclass
class HeadCommand:
    """``mode`` is ``"accel"`` (``value`` = a_0) or ``"velocity"`` (``value`` = v_0 at k+1)."""

    mode: str
    value: Tensor


def _as_batch(x: float | Tensor | np.ndarray, batch: int, dtype: torch.dtype) -> Tensor:
    t = torch.as_tensor(x, dtype=dtype)
    if t.ndim == 0:
        t = t.expand(batch)
    if t.shape != (batch,):
        raise ValueError(f"scenario parameter has shape {tuple(t.shape)}, expected ({batch},)")
    return t.clone()


# Largest |value| a trace may hold [ours]: 150 m/s (540 km/h) is above any road vehicle's speed,
# so a larger velocity is a unit or parsing error, not a recording; the same cap bounds |t| in
# units of 1e6 s (about 11.6 days), far beyond any replayed horizon.
TRACE_V_MAX = 150.0
TRACE_T_MAX = 1e6


def _trace_number(p: Path, raw: str | None, row: int, line: int, col: str) -> float:
    where = f"field 'scenario.trace': {str(p)!r} row {row} (line {line}), column {col!r}"
    if raw is None or raw.strip() == "":
        raise ConfigError(f"{where}: missing value")
    try:
        x = float(raw)
    except ValueError:
        raise ConfigError(f"{where}: {raw.strip()[:40]!r} is not a number") from None
    if not np.isfinite(x):
        raise ConfigError(f"{where}: {raw.strip()!r} is not finite")
    return x


def read_velocity_trace(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read ``(t, v)`` of a head-vehicle trace.

    Accepted CSV layouts: columns ``t`` and ``v`` (or ``velocity``); or a platoon recording with
    columns ``t, vehicle, velocity`` (rows of vehicle 0 are used), like the DeeP-LCC data.

    Refused with one :class:`~safeplatoon.config.ConfigError` line naming the file, and the row
    (1-based data row, with its line in the file) and column where it applies: a missing column;
    a missing, non-numeric, NaN or infinite value; a velocity outside ``[0, TRACE_V_MAX]`` m/s or
    a time outside ``[-TRACE_T_MAX, TRACE_T_MAX]`` s; ``t`` not strictly increasing; fewer than two
    rows (of vehicle 0).
    """
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"field 'scenario.trace': cannot read file {str(p)!r}")
    try:
        with p.open(newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            cols = reader.fieldnames or []
            vcol = "v" if "v" in cols else ("velocity" if "velocity" in cols else None)
            if "t" not in cols or vcol is None:
                raise ConfigError(
                    f"field 'scenario.trace': {str(p)!r} needs columns 't' and 'v' (or 'velocity')"
                )
            ts: list[float] = []
            vs: list[float] = []
            for i, row in enumerate(reader, start=1):
                line = reader.line_num
                if "vehicle" in cols:
                    veh = _trace_number(p, row["vehicle"], i, line, "vehicle")
                    if veh != 0:
                        continue
                t = _trace_number(p, row["t"], i, line, "t")
                v = _trace_number(p, row[vcol], i, line, vcol)
                where = f"field 'scenario.trace': {str(p)!r} row {i} (line {line})"
                if abs(t) > TRACE_T_MAX:
                    raise ConfigError(f"{where}, column 't': {t:g} s; allowed: |t| <= {TRACE_T_MAX:g} s")
                if not 0.0 <= v <= TRACE_V_MAX:
                    raise ConfigError(
                        f"{where}, column {vcol!r}: {v:g} m/s; allowed: 0..{TRACE_V_MAX:g} m/s"
                    )
                if ts and t <= ts[-1]:
                    raise ConfigError(
                        f"{where}, column 't': {t:g} s after {ts[-1]:g} s; allowed: strictly increasing t"
                    )
                ts.append(t)
                vs.append(v)
    except (UnicodeDecodeError, csv.Error) as exc:
        raise ConfigError(f"field 'scenario.trace': malformed CSV {str(p)!r}: {exc}") from None
    if len(ts) < 2:
        raise ConfigError(
            f"field 'scenario.trace': {str(p)!r} has {len(ts)} row(s) (of vehicle 0); allowed: at least 2"
        )
    return np.asarray(ts), np.asarray(vs)


# Slack [ours] when comparing the run's time grid with a trace's first and last time: k * dt in
# floating point (e.g. 3 * 0.1 = 0.30000000000000004) must not refuse a trace that ends at 0.3 s.
TRACE_SPAN_TOL = 1e-9


def check_trace_span(
    t_tr: np.ndarray, grid: np.ndarray, platoon: PlatoonConfig, trace_file: str | None
) -> None:
    """Refuse (one :class:`~safeplatoon.config.ConfigError` line) a replay trace whose times
    ``t_tr`` do not cover the run's time grid ``grid`` (``start + k dt``, ``k = 0..steps``): outside
    its span the replayed velocity would be held at the trace's first or last value, so the
    recorded disturbance would silently be missing."""
    lo, hi = float(grid[0]), float(grid[-1])
    t0, t1 = float(t_tr[0]), float(t_tr[-1])
    if lo >= t0 - TRACE_SPAN_TOL * max(1.0, abs(t0)) and hi <= t1 + TRACE_SPAN_TOL * max(1.0, abs(t1)):
        return
    name = f"{trace_file!r} " if trace_file else "the trace "
    raise ConfigError(
        f"field 'scenario.trace': {name}spans t = {t0:g}..{t1:g} s; the run needs t = {lo:g}..{hi:g} s "
        f"(start {lo:g} s + {platoon.steps} steps x {platoon.dt:g} s); allowed: a trace that covers the "
        "run's time span (or fewer --steps, another --start)"
    )


KMH = 1.0 / 3.6  # m/s per km/h

# ECE-15 elementary urban cycle, (t s, v km/h) at the end of each of its 25 operations [UNECE
# Regulation No. 83, Annex 4a, Appendix 1, Table 1: Part One of the NEDC, EU Directive 70/220/EEC
# as amended by 98/69/EC]; a gear change holds the speed (also the one before the final
# deceleration from 35 km/h, 176-178 s). 195 s, 60 s of it idling, 50 km/h at most,
# accelerations 0.52..1.04 m/s^2, decelerations 0.52..0.99 m/s^2; 1018 m (the regulation's
# theoretical distance: 1013 m, its last deceleration being 0.86 m/s^2, not our 0.99).
ECE15: tuple[tuple[float, float], ...] = (
    (0, 0), (11, 0), (15, 15), (23, 15), (25, 10), (28, 0), (49, 0), (54, 15), (56, 15), (61, 32),
    (85, 32), (93, 10), (96, 0), (117, 0), (122, 15), (124, 15), (133, 35), (135, 35), (143, 50),
    (155, 50), (163, 35), (176, 35), (178, 35), (185, 10), (188, 0), (195, 0),
)
# EUDC extra-urban cycle, (t s, v km/h) at the end of each of its 21 operations [UNECE Regulation
# No. 83, Annex 4a, Appendix 1, Table 3: Part Two of the NEDC]. 400 s, 120 km/h at most,
# accelerations 0.24..0.83 m/s^2, decelerations 0.69..1.39 m/s^2; 6955 m, as the regulation's.
# DeeP-LCC's NEDC head trajectory (Wang et al., IEEE T-RO 2023; soc-ucsd/DeeP-LCC
# data_generation/nedc_trajectory.m) is this table from its first 70 km/h cruise on (t = 61 s),
# its final deceleration ending at 70 km/h instead of a standstill.
EUDC: tuple[tuple[float, float], ...] = (
    (0, 0), (20, 0), (25, 15), (27, 15), (36, 35), (38, 35), (46, 50), (48, 50), (61, 70), (111, 70),
    (119, 50), (188, 50), (201, 70), (251, 70), (286, 100), (316, 100), (336, 120), (346, 120),
    (362, 80), (370, 50), (380, 0), (400, 0),
)


@dataclass(frozen=True)
class DriveCycle:
    """A drive cycle's table (``(t s, v km/h)``) as a profile plays it: from ``t_c0`` (a cruise
    at ``v_c(t_c0)``, which maps to ``v*``) to the end of the table, then (``wrap``) from its
    beginning up to ``t_c0`` again: ``duration`` s in all."""

    label: str
    table: tuple[tuple[float, float], ...]
    t_c0: float
    wrap: bool

    def played(self) -> tuple[np.ndarray, np.ndarray]:
        """``(t, v)``: the breakpoints in the order played, ``t`` from 0 s, ``v`` in m/s."""
        t = np.array([p[0] for p in self.table], dtype=np.float64)
        v = np.array([p[1] for p in self.table], dtype=np.float64) * KMH
        v0 = float(np.interp(self.t_c0, t, v))
        after = t > self.t_c0
        tt, vv = [0.0, *(t[after] - self.t_c0)], [v0, *v[after]]
        if self.wrap:  # the table's first point equals its last (a standstill): skip it
            before = (t > 0) & (t <= self.t_c0)
            tt += list(t[before] + (t[-1] - self.t_c0))
            vv += list(v[before])
        return np.asarray(tt), np.asarray(vv)

    @property
    def duration(self) -> float:
        return float(self.played()[0][-1])

    @property
    def v_ref(self) -> float:
        """``v_c(t_c0)`` (m/s), the cycle speed mapped to ``v*``."""
        return float(self.played()[1][0])

    def steepest(self) -> float:
        """The table's largest ``|dv/dt|`` (m/s^2)."""
        t, v = self.played()
        return float(np.max(np.abs(np.diff(v) / np.diff(t))))


# [ours] Where each cycle starts: the urban cycle at the start of its 50 km/h cruise (t = 143 s),
# wrapping to its beginning (the NEDC repeats the ECE-15), 195 s in all: every slow-down and stop
# of the cycle; the highway cycle at the end of its second 70 km/h cruise (t = 251 s; DeeP-LCC's
# trajectory starts at 70 km/h) to its end, 149 s: the climbs to 100 and 120 km/h and the final
# deceleration to a standstill.
URBAN_CYCLE = DriveCycle("ECE-15", ECE15, 143.0, wrap=True)
HIGHWAY_CYCLE = DriveCycle("EUDC", EUDC, 251.0, wrap=False)
CYCLES: dict[str, DriveCycle] = {"urban": URBAN_CYCLE, "highway": HIGHWAY_CYCLE}


def profile_length(name: str, platoon: PlatoonConfig, params: ScenarioConfig | None = None) -> float:
    """Seconds until profile ``name`` (with the parameters of ``params``, else its defaults) has
    played its table: its last breakpoint."""
    cfg = params if params is not None else ScenarioConfig(name=name)  # type: ignore[arg-type]
    t, _ = profile_table(name, platoon, *(_as_batch(_value(cfg, f), 1, torch.float64)
                                          for f in ("magnitude", "duration", "start", "speed")))
    return float(t[0, -1])


def _value(cfg: ScenarioConfig, field: str) -> float:
    v = scenario_value(cfg, field)
    return 0.0 if v is None else float(v)


def profile_table(
    name: str, platoon: PlatoonConfig, magnitude: Tensor, duration: Tensor, start: Tensor, speed: Tensor
) -> tuple[Tensor, Tensor]:
    """The ``(B, K)`` breakpoints ``(t, v_ref)`` of head-velocity profile ``name`` (module
    docstring), one row per environment from the ``(B,)`` parameters; ``t`` non-decreasing from
    0, ``v_ref(0) = v*``, held after the last breakpoint."""
    vs = torch.full_like(speed, platoon.v_star)
    zero = torch.zeros_like(speed)
    if name in ("cruise-up", "cruise-down"):
        end = vs + speed if name == "cruise-up" else vs - speed
        t = torch.stack([zero, start, start + speed / magnitude], dim=1)
        return t, torch.stack([vs, vs, end], dim=1)
    if name == "stop-and-go":
        ramp = (vs - speed) / magnitude
        t1 = start + ramp
        t = torch.stack([zero, start, t1, t1 + duration, t1 + duration + ramp], dim=1)
        return t, torch.stack([vs, vs, speed, speed, vs], dim=1)
    cyc = CYCLES[name]
    tc, vc = (torch.as_tensor(x, dtype=speed.dtype) for x in cyc.played())
    t = torch.cat([zero[:, None], start[:, None] + tc[None, :]], dim=1)
    v = speed[:, None] + (vs - speed)[:, None] * (vc[None, :] / cyc.v_ref)
    return t, torch.cat([vs[:, None], v], dim=1)


def check_profile(
    name: str, platoon: PlatoonConfig, magnitude: Tensor, speed: Tensor
) -> None:
    """Refuse (one :class:`~safeplatoon.config.ConfigError` line naming the field and the allowed
    values) a profile the head cannot drive: ``magnitude`` outside ``(0, min(a_max, -a_min)]`` or,
    for a drive cycle, below the normalised table's steepest slope (the head would lag the
    table); ``speed`` above ``v*`` where it is a speed to slow down to (all but cruise-up)."""
    a_lim = min(platoon.a_max, -platoon.a_min)
    vs = platoon.v_star
    if name != "cruise-up" and bool((speed > vs).any()):
        raise ConfigError(
            f"field 'scenario.speed': got {float(speed.max()):g}; allowed for {name}: 0..{vs:g} m/s (v*)"
        )
    lo = torch.zeros_like(magnitude)
    if name in CYCLES:
        lo = CYCLES[name].steepest() * (vs - speed) / CYCLES[name].v_ref
    bad = (magnitude <= 0) | (magnitude > a_lim) | (magnitude < lo - 1e-12)
    if bool(bad.any()):
        i = int(bad.nonzero()[0, 0])
        floor = (f"{float(lo[i]):.4g} (the normalised {name} table's steepest slope)" if name in CYCLES
                 else "0 (exclusive)")
        raise ConfigError(
            f"field 'scenario.magnitude': got {float(magnitude[i]):g}; allowed for {name}: "
            f"{floor} .. {a_lim:g} m/s^2 (the actuator bound min(a_max, -a_min))"
        )


def track_velocity(v_target: Tensor, v0: Tensor, dt: float, bound: Tensor) -> Tensor:
    """The head's acceleration towards ``v_target`` in one step, at ``|a| <= bound``:
    ``clip((v_target - v0) / dt, -bound, bound)`` (the profiles here and the robust training mix's
    cruise component, :mod:`safeplatoon.rl.mixture`)."""
    return torch.minimum(torch.maximum((v_target - v0) / dt, -bound), bound)


def _interp_rows(t_tab: Tensor, v_tab: Tensor, t: float) -> Tensor:
    """``v_tab`` interpolated at time ``t`` in every row (held outside the table), ``(B,)``."""
    B, K = t_tab.shape
    q = torch.full((B, 1), t, dtype=t_tab.dtype)
    hi = torch.searchsorted(t_tab, q, right=True).clamp(1, K - 1)
    lo = hi - 1
    t0, t1 = t_tab.gather(1, lo), t_tab.gather(1, hi)
    v0, v1 = v_tab.gather(1, lo), v_tab.gather(1, hi)
    w = ((q - t0) / (t1 - t0).clamp_min(1e-12)).clamp(0.0, 1.0)
    return (v0 + w * (v1 - v0))[:, 0]


class Scenario:
    """A batched disturbance. Parameters are scalars or ``(B,)`` tensors (one per environment)."""

    def __init__(
        self,
        name: str,
        platoon: PlatoonConfig,
        batch_size: int,
        *,
        magnitude: float | Tensor = 0.0,
        duration: float | Tensor = 0.0,
        start: float | Tensor = 0.0,
        vehicle: int = 0,
        period: float = 10.0,
        speed: float | Tensor = 0.0,
        sine_phase: str = "sin",
        head_noise_std: float = 0.2,
        trace: tuple[np.ndarray, np.ndarray] | None = None,
        generator: torch.Generator | None = None,
        dtype: torch.dtype = torch.float64,
        trace_file: str | None = None,
    ) -> None:
        if name not in SCENARIOS:
            raise ConfigError(f"field 'scenario': got {name!r}; allowed: {', '.join(SCENARIOS)}")
        self.name = name
        self.p = platoon
        self.B = batch_size
        self.dtype = dtype
        self.magnitude = _as_batch(magnitude, batch_size, dtype)
        self.duration = _as_batch(duration, batch_size, dtype)
        self.start = _as_batch(start, batch_size, dtype)
        self.speed = _as_batch(speed, batch_size, dtype)
        self.vehicle = int(vehicle)
        self.period = float(period)
        if sine_phase not in ("sin", "cos"):
            raise ConfigError(f"field 'scenario.sine_phase': got {sine_phase!r}; allowed: sin, cos")
        self.sine_phase = sine_phase
        self.head_noise_std = float(head_noise_std)
        self.generator = generator
        if name == "hdv-accel" and not 1 <= self.vehicle <= platoon.n:
            raise ConfigError(f"field 'scenario.vehicle': got {self.vehicle}; allowed: 1..{platoon.n}")
        if name == "brake" and not 0 <= self.vehicle <= platoon.n:
            raise ConfigError(f"field 'scenario.vehicle': got {self.vehicle}; allowed: 0..{platoon.n}")
        self._trace_v: Tensor | None = None
        self._table_t: Tensor | None = None  # (B, K) breakpoints of a head-velocity profile
        self._table_v: Tensor | None = None
        if name in PROFILES:
            check_profile(name, platoon, self.magnitude, self.speed)
            self._table_t, self._table_v = profile_table(
                name, platoon, self.magnitude, self.duration, self.start, self.speed
            )
        if name == "replay":
            if trace is None:
                raise ConfigError("field 'scenario.trace': the replay scenario needs --trace CSV")
            t_tr, v_tr = trace
            grid = np.arange(platoon.steps + 1) * platoon.dt + float(self.start[0])
            check_trace_span(t_tr, grid, platoon, trace_file)
            self._trace_v = torch.as_tensor(np.interp(grid, t_tr, v_tr), dtype=dtype)

    @property
    def per_env_fields(self) -> tuple[str, ...]:
        """The ``(B,)`` / ``(B, K)`` attributes beyond magnitude, duration and start that one
        environment's row keeps (:func:`safeplatoon.backends.sumo.scenario_row`)."""
        return ("speed", "_table_t", "_table_v") if self._table_t is not None else ("speed",)

    def profile_velocity(self, t: float) -> Tensor:
        """``v_ref(t) (B,)`` of a head-velocity profile (module docstring)."""
        assert self._table_t is not None and self._table_v is not None, f"{self.name} is not a profile"
        return _interp_rows(self._table_t, self._table_v, t)

    # ------------------------------------------------------------------ head vehicle
    def initial_head_velocity(self) -> Tensor:
        if self._table_v is not None:
            return self._table_v[:, 0].clone()
        if self._trace_v is not None:
            return self._trace_v[0].expand(self.B).clone()
        return torch.full((self.B,), self.p.v_star, dtype=self.dtype)

    def _window(self, t: float, lo: Tensor, hi: Tensor) -> Tensor:
        # half-open [lo, hi) with a tolerance so t = k dt lands on the intended side
        eps = 1e-9
        return (t + eps >= lo) & (t + eps < hi)

    def head(self, k: int, v0: Tensor) -> HeadCommand:
        """Head motion from step ``k`` to ``k + 1`` given its current velocity ``v0 (B,)``."""
        t = k * self.p.dt
        zero = torch.zeros(self.B, dtype=self.dtype)
        if self._table_t is not None:  # a head-velocity profile: track v_ref at |a| <= magnitude
            target = self.profile_velocity((k + 1) * self.p.dt)
            return HeadCommand("accel", track_velocity(target, v0, self.p.dt, self.magnitude))
        if self.name == "training":
            w = torch.randn(self.B, generator=self.generator, dtype=self.dtype)
            return HeadCommand("velocity", self.p.v_star + self.head_noise_std * w)
        if self.name == "replay":
            assert self._trace_v is not None
            return HeadCommand("velocity", self._trace_v[min(k + 1, len(self._trace_v) - 1)].expand(self.B))
        if self.name == "sine":
            on = t + 1e-9 >= self.start
            wave = torch.sin if self.sine_phase == "sin" else torch.cos
            a = self.magnitude * wave(2 * torch.pi * (t - self.start) / self.period)
            return HeadCommand("accel", torch.where(on, a, zero))
        if self.name == "brake" and self.vehicle == 0:
            return HeadCommand("accel", self.brake_profile(t, v0))
        return HeadCommand("accel", zero)

    def brake_profile(self, t: float, v: Tensor) -> Tensor:
        """Scenario 1: ``-a`` for ``d`` s, then ``+a`` for ``d`` s without exceeding ``v*``."""
        s0, d, a = self.start, self.duration, self.magnitude
        dec = self._window(t, s0, s0 + d)
        acc = self._window(t, s0 + d, s0 + 2 * d)
        room = ((self.p.v_star - v) / self.p.dt).clamp_min(0.0)
        return torch.where(dec, -a, torch.where(acc, torch.minimum(a, room), torch.zeros_like(a)))

    def begin_episodes(self, mask: Tensor | None, k: int) -> None:
        """New episodes start at simulator step ``k`` where ``mask (B,)`` is True (all if None):
        called by the RL environment at every reset. A no-op here (these scenarios draw nothing
        per episode); :class:`~safeplatoon.rl.mixture.MixtureScenario` redraws."""
        return None

    # ------------------------------------------------------------------ followers
    def override(self, k: int, v: Tensor) -> tuple[int, Tensor, Tensor] | None:
        """``(vehicle, active (B,), accel (B,))`` for a follower that ignores its model, or None.

        ``v`` is the ``(B, n+1)`` velocity array (column = vehicle index).
        """
        t = k * self.p.dt
        if self.name == "hdv-accel":
            on = self._window(t, self.start, self.start + self.duration)
            return self.vehicle, on, self.magnitude
        if self.name == "brake" and self.vehicle > 0:
            s0, d = self.start, self.duration
            on = self._window(t, s0, s0 + 2 * d)
            return self.vehicle, on, self.brake_profile(t, v[:, self.vehicle])
        return None


def make_scenario(
    cfg: ScenarioConfig,
    platoon: PlatoonConfig,
    batch_size: int,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float64,
    **per_env: Tensor,
) -> Scenario:
    """Build a scenario from its config; ``per_env`` may override magnitude/duration/start/speed."""
    trace = read_velocity_trace(cfg.trace) if cfg.name == "replay" and cfg.trace else None

    def val(field: str, default: float) -> float:
        v = scenario_value(cfg, field)
        return default if v is None else float(v)

    kwargs: dict[str, float | Tensor] = {
        "magnitude": val("magnitude", 0.0),
        "duration": val("duration", 0.0),
        "start": val("start", 0.0),
        "speed": val("speed", 0.0),
    }
    kwargs.update(per_env)
    return Scenario(
        cfg.name,
        platoon,
        batch_size,
        vehicle=int(val("vehicle", 0)),
        period=val("period", 10.0),
        sine_phase=cfg.sine_phase,
        head_noise_std=cfg.head_noise_std,
        trace=trace,
        generator=generator,
        dtype=dtype,
        trace_file=cfg.trace,
        **kwargs,  # type: ignore[arg-type]
    )


def stack_profiles(parts: Sequence[Scenario], blocks: int = 1) -> Scenario:
    """One scenario of the head-velocity profiles ``parts`` side by side (environment ``j`` of part
    ``i`` at ``offset_i + j``), the whole repeated ``blocks`` times: tables padded to one width by
    holding each last breakpoint (1 s apart, strictly later)."""
    if not parts or any(p._table_t is None for p in parts):
        raise ValueError("stack_profiles takes head-velocity profiles only")
    K = max(int(p._table_t.shape[1]) for p in parts)  # type: ignore[union-attr]
    ts, vs = [], []
    for p in parts:
        t, v = p._table_t, p._table_v
        assert t is not None and v is not None
        pad = K - t.shape[1]
        if pad:
            step = torch.arange(1, pad + 1, dtype=t.dtype)
            t = torch.cat([t, t[:, -1:] + step[None, :]], dim=1)
            v = torch.cat([v, v[:, -1:].expand(-1, pad)], dim=1)
        ts.append(t)
        vs.append(v)
    out = copy.copy(parts[0])
    out.name = "+".join(dict.fromkeys(p.name for p in parts))
    out.B = sum(p.B for p in parts) * blocks
    for attr in ("magnitude", "duration", "start", "speed"):
        setattr(out, attr, torch.cat([getattr(p, attr) for p in parts]).repeat(blocks))
    out._table_t = torch.cat(ts).repeat(blocks, 1)
    out._table_v = torch.cat(vs).repeat(blocks, 1)
    return out
