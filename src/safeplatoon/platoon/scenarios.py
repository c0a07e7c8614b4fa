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
==========  ================================================================================

The head is either *acceleration-driven* (brake, sine; clipped to the physical bounds like every
vehicle) or *velocity-driven* (training, replay; the given velocity is followed exactly, floored
at 0, so the disturbance is the one the paper describes).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ..config import SCENARIOS, ConfigError, PlatoonConfig, ScenarioConfig, scenario_value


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
        if name == "replay":
            if trace is None:
                raise ConfigError("field 'scenario.trace': the replay scenario needs --trace CSV")
            t_tr, v_tr = trace
            grid = np.arange(platoon.steps + 1) * platoon.dt + float(self.start[0])
            check_trace_span(t_tr, grid, platoon, trace_file)
            self._trace_v = torch.as_tensor(np.interp(grid, t_tr, v_tr), dtype=dtype)

    # ------------------------------------------------------------------ head vehicle
    def initial_head_velocity(self) -> Tensor:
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
    """Build a scenario from its config; ``per_env`` may override magnitude/duration/start."""
    trace = read_velocity_trace(cfg.trace) if cfg.name == "replay" and cfg.trace else None

    def val(field: str, default: float) -> float:
        v = scenario_value(cfg, field)
        return default if v is None else float(v)

    kwargs: dict[str, float | Tensor] = {
        "magnitude": val("magnitude", 0.0),
        "duration": val("duration", 0.0),
        "start": val("start", 0.0),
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
