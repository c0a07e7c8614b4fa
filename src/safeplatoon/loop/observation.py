"""V2V and sensing imperfections: a batched filter between the simulator's truth and the CAVs' view.

:func:`make_observation_filter` returns ``None`` when ``cfg.v2v`` is all off (the default), and
then the callers build the view from the true state exactly as before. Otherwise the filter
turns each true :class:`~safeplatoon.platoon.simulator.PlatoonState` into the *observed* one, from which
:func:`~safeplatoon.loop.view.make_view` builds what the CAVs see: the policy input and the safety
layer's state (and the predictors' input). The simulator, the metrics and the reward keep the
truth; the centralised critic's state (training only, CTDE) stays the truth too.

Model (decisions)
-----------------
- One shared picture of the platoon: the packet of vehicle ``i`` at step ``k`` carries
  ``(s_i, v_i, a_i)`` (``a_i`` = the acceleration applied from ``k-1`` to ``k``, the view's
  ``a_last``); the head vehicle 0 sends ``(v_0, a_0)``. Every CAV receives the same packet or
  none (loss per environment, observed vehicle and step), so all windows agree on a vehicle,
  as the predictors' :class:`~safeplatoon.conformal.data.VehicleSet` assumes. A CAV's own slot
  is part of that picture: its own state is delayed / lost / noised like any other.
- Order: delay -> sensor noise -> loss. ``delay_steps = d``: the packet sent at step ``k`` holds
  the true state of step ``k - d``; before ``d`` steps of the episode have passed it holds the
  episode's initial state (the ring buffer starts full of it). Sensor noise ``N(0, std^2)`` is
  added to ``s`` and ``v`` of every packet (``a`` is not noised). A lost packet (probability
  ``p``) leaves the receiver with the last received values, noise included, exactly.
- Physically impossible readings: no vehicle moves backwards (the simulator floors every velocity
  at 0), so a noisy velocity reading below 0 is read as 0, the nearest possible value, before
  the loss step; every consumer of the view (policy input, predictors, safety layer) gets
  velocities ``>= 0``, which the braking barrier's worst-case continuation needs. This is the
  one place observations are made plausible: the barriers keep refusing a negative velocity (the
  simulator's truth never has one). A noisy spacing below 0 is left as it is: a spacing at or
  below 0 is a collision, which does happen. Delay and loss only repeat true values, so without
  velocity noise nothing is clamped and the readings are exactly the truth's.
- At a reset (episode start) the observed state is the true initial state, noise-free and
  received: the picture is correct when an episode starts.
- Random numbers come from the filter's own generator (seed ``derive_seed(seed, "v2v")``); the
  simulator's generator is never touched, so the truth does not depend on the filter.

What the filter also knows, for a layer that copes with it (:class:`Readings`,
``safety.v2v_aware``): the *age* of every vehicle's values (steps since the truth they hold:
``min(k, d)`` for a packet received at episode step ``k``, one more per step while that vehicle's
packets are lost), each vehicle's *own* readings of its own spacing and velocity (its own
sensors, current: no V2V delay, never lost), and the receiver's estimate of every vehicle's
velocity at its sample time with that estimate's std:

- own spacing: the truth plus the sensor noise ``noise_std_s``, drawn from a generator of its own
  (seed ``derive_seed(seed, "v2v-own")``), so the packets' draws, and with them every observed
  value, are the same whether or not anything reads them;
- own velocity: exact. A vehicle's speed is its own odometry, not a V2V reading; in this model a
  CAV knows its initial speed (the reset is noise-free) and every acceleration it applied, so it
  knows its speed exactly;
- the velocity estimate ``v_hat`` (std ``v_sd``), needs ``dt``: a packet also carries the
  vehicle's applied acceleration ``a`` without noise, and ``v(t) = v(t-1) + dt a(t)`` exactly (the
  simulator's ``a`` is ``(v(t) - v(t-1)) / dt``), so consecutive samples of a vehicle are fused by
  the Kalman update of a known-increment state (no process noise): prior ``v_hat + dt a`` with
  the same variance, posterior variance ``var std_v^2 / (var + std_v^2)`` (a repeated sample:
  no increment). Across ``g - 1`` lost packets the lost increments are taken with the
  accelerations interpolated between the held and the new packet's, and the variance grows by
  ``(dt GAP_ACCEL_STD)^2`` per lost increment (not a bound: an HDV whose acceleration jumps
  within a gap is estimated worse than that std says). The noise-free reset starts it exact
  (std 0). Without velocity noise, or without ``dt``, ``v_hat`` is the reading (std ``std_v``,
  0 without noise). A reading clamped at 0 is fused as it is.
  In this model the packets' accelerations carry no noise, so between losses the estimate is
  exact; a real accelerometer's noise and bias would enter as process noise.

Counters (per environment, over every observation the filter produced since it was built):
``v2v_delayed_steps`` observations delayed (``d > 0``), ``v2v_dropped`` lost packets,
``v2v_noisy`` received packets carrying sensor noise, ``v2v_clamped`` received velocity readings
that the noise took below 0 (read as 0).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from ..config.drivers import V2VConfig
from ..platoon.population import derive_seed
from ..platoon.simulator import PlatoonState


@dataclass(frozen=True)
class Readings:
    """What is known of the observed values besides the values (module docstring), full platoon
    columns: ``age (B, n+1)`` steps since the truth each vehicle's observed values hold,
    ``own_s (B, n)`` / ``own_v (B, n+1)`` each vehicle's own current readings of its spacing (with
    the sensor noise) and velocity (exact), ``v_hat`` / ``v_sd (B, n+1)`` the estimate of each
    vehicle's velocity at its sample time and its std, and the configured noise stds ``std_s``
    (m) and ``std_v`` (m/s) of every reading."""

    age: Tensor
    own_s: Tensor
    own_v: Tensor
    v_hat: Tensor
    v_sd: Tensor
    std_s: float
    std_v: float


# [ours] std (m/s^2) of the error of an acceleration a lost packet carried, interpolated between
# the held and the next received one, in the velocity estimate's prior (module docstring). 1.0:
# twice the largest step-to-step change of the paper drivers' acceleration behind a head braking
# at 5 m/s^2 (0.45 m/s^2 per step, config SafetyConfig.lead_jerk); not tuned (one value tried:
# 300 mixed episodes, all three imperfections, M5-jerk v2v_aware: relaxed steps 576 -> 29).
GAP_ACCEL_STD = 1.0


class ObservationFilter:
    """Delay ring buffer, sensor noise and packet loss for ``B`` platoons (module docstring)."""

    def __init__(
        self, cfg: V2VConfig, batch: int, n: int, *, seed: int = 0, dtype: torch.dtype = torch.float64,
        replicas: int = 1, dt: float | None = None,
    ) -> None:
        if replicas < 1 or batch % replicas:
            raise ValueError(f"replicas {replicas} must be >= 1 and divide the batch {batch}")
        self.cfg = cfg
        self.B, self.n, self.dtype = batch, n, dtype
        # ``replicas`` copies of ``B / replicas`` episodes: noise and losses are drawn for one copy
        # and repeated (as the simulator's drivers and HDV noise, PlatoonSimulator ``replicas``)
        self.replicas = replicas
        self.d = int(cfg.delay_steps)
        self.generator = torch.Generator().manual_seed(derive_seed(seed, "v2v"))
        self.own_generator = torch.Generator().manual_seed(derive_seed(seed, "v2v-own"))
        L = self.d + 1
        self._s = torch.zeros(L, batch, n, dtype=dtype)
        self._v = torch.zeros(L, batch, n + 1, dtype=dtype)
        self._a = torch.zeros(L, batch, n + 1, dtype=dtype)
        self._ptr = 0
        self.observed: PlatoonState | None = None
        self.t = torch.zeros(batch, dtype=torch.long)  # steps since each environment's reset
        self.age = torch.zeros(batch, n + 1, dtype=torch.long)
        self.own_s = torch.zeros(batch, n, dtype=dtype)
        self.own_v = torch.zeros(batch, n + 1, dtype=dtype)
        self.dt = dt  # the step (s) the velocity estimate propagates with; None: no fusion
        self.v_hat = torch.zeros(batch, n + 1, dtype=dtype)
        self.v_var = torch.zeros(batch, n + 1, dtype=dtype)
        self._ts = torch.zeros(batch, n + 1, dtype=torch.long)  # sample time of the held values
        self.delayed_steps = torch.zeros(batch, dtype=torch.long)
        self.dropped = torch.zeros(batch, dtype=torch.long)
        self.noisy = torch.zeros(batch, dtype=torch.long)
        self.clamped = torch.zeros(batch, dtype=torch.long)

    def reset(self, state: PlatoonState, mask: Tensor | None = None) -> PlatoonState:
        """Start new episodes (all, or where ``mask (B,)`` is True) from ``state``: the buffer is
        filled with it and the observed state of those environments is ``state`` itself."""
        if mask is None or self.observed is None:
            self._s[:] = state.s
            self._v[:] = state.v
            self._a[:] = state.a
            self.observed = state.clone()
            self.t = torch.zeros_like(self.t)
            self.age = torch.zeros_like(self.age)
            self.own_s, self.own_v = state.s.clone(), state.v.clone()
            self.v_hat, self.v_var = state.v.clone(), torch.zeros_like(state.v)
            self._ts = torch.zeros_like(self._ts)
            return self.observed
        m1 = mask[:, None]
        self._s = torch.where(m1, state.s, self._s)
        self._v = torch.where(m1, state.v, self._v)
        self._a = torch.where(m1, state.a, self._a)
        ob = self.observed
        self.observed = PlatoonState(
            torch.where(m1, state.s, ob.s),
            torch.where(m1, state.v, ob.v),
            torch.where(m1, state.a, ob.a),
            state.k,
        )
        self.t = torch.where(mask, 0, self.t)
        self.age = torch.where(m1, 0, self.age)
        self.own_s = torch.where(m1, state.s, self.own_s)
        self.own_v = torch.where(m1, state.v, self.own_v)
        self.v_hat = torch.where(m1, state.v, self.v_hat)
        self.v_var = torch.where(m1, 0.0, self.v_var)
        self._ts = torch.where(m1, 0, self._ts)
        return self.observed

    def observe(self, state: PlatoonState) -> PlatoonState:
        """Push the true state of a new step; return what the CAVs observe at it."""
        if self.observed is None:
            raise RuntimeError("ObservationFilter.observe before reset")
        cfg, L = self.cfg, self.d + 1
        self._ptr = (self._ptr + 1) % L
        self._s[self._ptr] = state.s
        self._v[self._ptr] = state.v
        self._a[self._ptr] = state.a
        old = (self._ptr + 1) % L  # the slot written d steps ago (= _ptr when d = 0)
        s, v, a = self._s[old].clone(), self._v[old].clone(), self._a[old].clone()
        if self.d > 0:
            self.delayed_steps += 1
        self.t = self.t + 1
        fresh_age = self.t.clamp_max(self.d)[:, None].expand_as(self.age)  # min(k, d)
        noised = cfg.noise_std_s > 0 or cfg.noise_std_v > 0
        if cfg.noise_std_s > 0:
            s = s + cfg.noise_std_s * self._draw(torch.randn, s.shape[1])
        below = None
        if cfg.noise_std_v > 0:
            v = v + cfg.noise_std_v * self._draw(torch.randn, v.shape[1])
            below = v < 0  # impossible: no vehicle moves backwards (module docstring)
            v = torch.where(below, torch.zeros_like(v), v)
        ob = self.observed
        if cfg.loss_prob > 0:
            u = self._draw(torch.rand, self.n + 1)
            got = u >= cfg.loss_prob
            self.dropped += (~got).sum(dim=1)
            self.age = torch.where(got, fresh_age, self.age + 1)
            s = torch.where(got[:, 1:], s, ob.s)
            v = torch.where(got, v, ob.v)
            a = torch.where(got, a, ob.a)
            if noised:
                self.noisy += got.sum(dim=1)
            if below is not None:
                below = below & got
            self._fuse(v, a, ob.a, got)
        elif noised:
            self.noisy += self.n + 1
        if cfg.loss_prob == 0:
            self.age = fresh_age.clone()
            self._fuse(v, a, ob.a, None)
        if below is not None:
            self.clamped += below.sum(dim=1)
        self.observed = PlatoonState(s, v, a, state.k)
        self._own(state)
        return self.observed

    def _own(self, state: PlatoonState) -> None:
        """Each vehicle's own current readings (module docstring): its spacing with sensor noise
        from :attr:`own_generator`, its velocity exact."""
        s = state.s.clone()
        if self.cfg.noise_std_s > 0:
            s = s + self.cfg.noise_std_s * self._draw(torch.randn, s.shape[1], self.own_generator)
        self.own_s, self.own_v = s, state.v.clone()

    def _fuse(self, v: Tensor, a: Tensor, a_held: Tensor, got: Tensor | None) -> None:
        """The velocity estimate (module docstring) after this step's packets: ``v``, ``a`` the
        readings of the received ones (``got``; ``None``: all received), ``a_held`` the
        accelerations held before them."""
        sd = float(self.cfg.noise_std_v)
        ts = (self.t - self.d).clamp_min(0)[:, None].expand_as(self._ts)  # sample time sent now
        rec = torch.ones_like(self._ts, dtype=torch.bool) if got is None else got
        if sd == 0 or self.dt is None:
            self.v_hat = torch.where(rec, v, self.v_hat)
            self.v_var = torch.where(rec, sd * sd, self.v_var)
        else:
            # g = steps from the held sample to the new one: g - 1 increments were lost (their
            # accelerations interpolated between the held one and the new one, each with an error
            # of std GAP_ACCEL_STD), the last is the new packet's own a
            g = (ts - self._ts).clamp_min(0).to(self.dtype)
            miss = (g - 1).clamp_min(0)
            prior = self.v_hat + self.dt * (g.clamp_max(1) * a + miss * 0.5 * (a_held + a))
            var = self.v_var + miss * (self.dt * GAP_ACCEL_STD) ** 2
            R = sd * sd
            gain = var / (var + R)
            # no vehicle moves backwards: an estimate below 0 (a prior through a floor) reads as 0
            self.v_hat = torch.where(rec, (prior + gain * (v - prior)).clamp_min(0.0), self.v_hat)
            self.v_var = torch.where(rec, var * R / (var + R), self.v_var)
        self._ts = torch.where(rec, ts, self._ts)

    def readings(self) -> Readings:
        """What is known of the current observed values (:class:`Readings`)."""
        return Readings(self.age.clone(), self.own_s, self.own_v, self.v_hat, self.v_var.sqrt(),
                        float(self.cfg.noise_std_s), float(self.cfg.noise_std_v))

    def _draw(self, fn: Callable[..., Tensor], cols: int, generator: torch.Generator | None = None) -> Tensor:
        """``(B, cols)`` draws of ``fn`` (``torch.randn`` / ``torch.rand``) from ``generator`` (the
        packets' by default), one copy repeated."""
        gen = self.generator if generator is None else generator
        x = fn((self.B // self.replicas, cols), generator=gen, dtype=self.dtype)
        return x if self.replicas == 1 else x.repeat(self.replicas, 1)

    def counts(self) -> dict[str, Tensor]:
        """Per-environment counters (module docstring)."""
        return {
            "v2v_delayed_steps": self.delayed_steps.clone(),
            "v2v_dropped": self.dropped.clone(),
            "v2v_noisy": self.noisy.clone(),
            "v2v_clamped": self.clamped.clone(),
        }

    def state_dict(self) -> dict[str, object]:
        """Everything needed to resume the filter exactly (plain tensors)."""
        ob = self.observed
        return {
            "s": self._s.clone(), "v": self._v.clone(), "a": self._a.clone(), "ptr": self._ptr,
            "observed": None if ob is None else (ob.s.clone(), ob.v.clone(), ob.a.clone(), ob.k),
            "generator": self.generator.get_state(),
            "counts": self.counts(),
            "readings": {"t": self.t.clone(), "age": self.age.clone(), "own_s": self.own_s.clone(),
                         "own_v": self.own_v.clone(), "generator": self.own_generator.get_state(),
                         "v_hat": self.v_hat.clone(), "v_var": self.v_var.clone(), "ts": self._ts.clone()},
        }

    def load_state_dict(self, sd: dict[str, object]) -> None:
        self._s, self._v, self._a = sd["s"], sd["v"], sd["a"]  # type: ignore[assignment]
        self._ptr = int(sd["ptr"])  # type: ignore[arg-type]
        ob = sd["observed"]
        self.observed = None if ob is None else PlatoonState(*ob)  # type: ignore[misc]
        self.generator.set_state(sd["generator"])  # type: ignore[arg-type]
        c = sd["counts"]
        self.delayed_steps = c["v2v_delayed_steps"]  # type: ignore[index]
        self.dropped = c["v2v_dropped"]  # type: ignore[index]
        self.noisy = c["v2v_noisy"]  # type: ignore[index]
        # (a state saved before the counter existed: none counted yet)
        self.clamped = c.get("v2v_clamped", torch.zeros_like(self.noisy))  # type: ignore[attr-defined]
        r = sd.get("readings")
        if r is not None:  # (a state saved before the readings existed: they start afresh)
            self.t, self.age = r["t"], r["age"]  # type: ignore[index]
            self.own_s, self.own_v = r["own_s"], r["own_v"]  # type: ignore[index]
            self.own_generator.set_state(r["generator"])  # type: ignore[index]
            self.v_hat, self.v_var, self._ts = r["v_hat"], r["v_var"], r["ts"]  # type: ignore[index]


def make_observation_filter(
    cfg: V2VConfig, batch: int, n: int, *, seed: int = 0, dtype: torch.dtype = torch.float64,
    replicas: int = 1, dt: float | None = None,
) -> ObservationFilter | None:
    """The filter for ``cfg`` (``cfg = Config.v2v``), or ``None`` when every imperfection is off."""
    if not cfg.active:
        return None
    return ObservationFilter(cfg, batch, n, seed=seed, dtype=dtype, replicas=replicas, dt=dt)
