"""Batched mixed-autonomy platoon simulator (SPEC.md section 1; paper Eqs. (s), (v)).

State of ``B`` platoons at step ``k`` (vehicle ``i`` in ``0..n``, 0 = head):

- ``s (B, n)``: spacing ``s_i`` of followers ``i = 1..n`` (column ``i-1``), bumper to bumper;
- ``v (B, n+1)``: velocities ``v_0..v_n`` (column ``i``);
- ``a (B, n+1)``: the acceleration applied from step ``k-1`` to ``k`` (zero after reset).

One step of length ``dt`` with the integrator ``platoon.integrator``::

    a_i      = u_i (CAV) | F_i(s_i, v_i, v_{i-1}) + noise (HDV) | scenario override
    a_i      <- clip(a_i, a_min, a_max)
    v_i(k+1) = max(v_i(k) + dt a_i, 0)        # velocities never go below 0
    s_i(k+1) = s_i(k) + dt (v_{i-1}(k) - v_i(k))          # "euler" (forward Euler, SPEC default)
    s_i(k+1) = s_i(k) + dt (v_{i-1}(k+1) - v_i(k+1))      # "semi-implicit"

``semi-implicit`` (symplectic Euler: the positions advance with the *new* velocities,
``x_i(k+1) = x_i(k) + dt v_i(k+1)``) is SUMO's default position update, so that the SUMO backend
(:mod:`safeplatoon.backends.sumo`) and this simulator can be compared step by step; the
velocity update is the same in both. The recorded acceleration is the effective one,
``(v_i(k+1) - v_i(k)) / dt``. A collision is ``s_i <= 0``; the simulator records it and keeps
integrating (vehicles overlap, as in the paper's figures); terminating episodes is the
environment's business. The simulator knows nothing of RL or of safety layers; the CAV
accelerations come from outside.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from ..config import PlatoonConfig
from ..config.drivers import DriversConfig
from ..runtime.seeding import torch_generator
from .models import CarFollowingParams, equilibrium_spacing, hdv_acceleration
from .population import build_hdv_params, select_rows
from .scenarios import Scenario

DTYPES = {"float64": torch.float64, "float32": torch.float32}


@dataclass
class PlatoonState:
    s: Tensor
    v: Tensor
    a: Tensor
    k: int

    def clone(self) -> PlatoonState:
        return PlatoonState(self.s.clone(), self.v.clone(), self.a.clone(), self.k)


class PlatoonSimulator:
    """Steps ``batch_size`` platoons of the same layout at once, on tensors (no Python loops)."""

    def __init__(
        self,
        cfg: PlatoonConfig,
        batch_size: int,
        *,
        seed: int = 0,
        device: str | torch.device = "cpu",
        drivers: DriversConfig | None = None,
        hdv_source: Callable[[int], CarFollowingParams] | None = None,
        replicas: int = 1,
    ) -> None:
        if batch_size < 1:
            raise ValueError("batch_size must be >= 1")
        if replicas < 1 or batch_size % replicas:
            raise ValueError(f"replicas {replicas} must be >= 1 and divide batch_size {batch_size}")
        self.cfg = cfg
        self.B = batch_size
        # ``replicas`` copies of ``B / replicas`` episodes (environment ``b`` is episode
        # ``b % (B / replicas)``): the drawn drivers and the HDV noise are drawn for one copy and
        # repeated, so that every copy (e.g. one per controller, safeplatoon.evaluation.stress)
        # meets exactly the same drivers and noise. replicas = 1: every draw as before.
        self.replicas = replicas
        self.n = cfg.n
        self.dtype = DTYPES[cfg.dtype]
        self.device = torch.device(device)
        self.generator = torch_generator(seed, device=self.device)
        self.seed = seed
        # HDV parameters from the driver population (None / paper: the platoon config as before)
        self.drivers = drivers if drivers is not None and drivers.drawn else None
        self._draws = 0
        # hdv_source(j): the (B, n) parameters of draw j, instead of the driver population (the
        # robust training mix, safeplatoon.rl.mixture.PopulationMix); its `noisy` attribute says
        # whether any draw may carry noise
        self._source = hdv_source
        if hdv_source is not None and replicas != 1:
            raise ValueError("hdv_source and replicas > 1 cannot be combined")
        self.params: CarFollowingParams = (
            self._tile(build_hdv_params(drivers, cfg, batch_size // replicas, seed=seed, dtype=self.dtype))
            if hdv_source is None
            else hdv_source(0)
        )
        self._s_init: Tensor | None = None
        self.cav_idx = torch.tensor(cfg.cavs, dtype=torch.long)  # vehicle indices 1..n
        is_cav = torch.zeros(self.n, dtype=torch.bool)
        is_cav[self.cav_idx - 1] = True
        self.is_cav = is_cav  # over followers (column i-1)
        self.first_cav = cfg.first_cav
        self._noisy = bool((self.params.noise_std[..., ~is_cav] > 0).any())
        if hdv_source is not None:
            self._noisy = bool(getattr(hdv_source, "noisy", True))
        if self.drivers is not None or hdv_source is not None:
            self._s_init = self._drawn_equilibrium_spacing(self.params)
        self.state = self.equilibrium()

    # ----------------------------------------------------------------- states
    def _tile(self, p: CarFollowingParams) -> CarFollowingParams:
        """Repeat per-environment ``(B / replicas, n)`` parameters ``replicas`` times."""
        if self.replicas == 1 or p.kind.ndim < 2:
            return p
        r = self.replicas
        return CarFollowingParams(
            kind=p.kind.repeat(r, 1),
            values={k: t.repeat(r, 1) for k, t in p.values.items()},
            noise_std=p.noise_std.repeat(r, 1),
        )

    def _drawn_equilibrium_spacing(self, p: CarFollowingParams) -> Tensor:
        """``(B, n)``: each HDV at the equilibrium spacing of its drawn parameters at ``v*``,
        CAVs at ``s*`` (see :mod:`safeplatoon.platoon.population`)."""
        s_e = equilibrium_spacing(p, self.cfg.v_star).to(self.dtype)
        return torch.where(self.is_cav, torch.full_like(s_e, self.cfg.s_star), s_e)

    def redraw(self, mask: Tensor | None = None) -> None:
        """New drivers for every environment (or those where ``mask (B,)`` is True); a no-op
        unless the driver population draws parameters."""
        if self.drivers is None and self._source is None:
            return
        self._draws += 1
        if self._source is not None:
            new = self._source(self._draws)
        else:
            assert self.drivers is not None
            new = self._tile(build_hdv_params(
                self.drivers, self.cfg, self.B // self.replicas, seed=self.seed, draw=self._draws,
                dtype=self.dtype,
            ))
        self.params = new if mask is None else select_rows(mask, new, self.params)
        self._s_init = self._drawn_equilibrium_spacing(self.params)

    def drivers_state(self) -> dict[str, object]:
        """The drawn drivers and the draw counter (to resume a run exactly; empty for paper/noisy)."""
        if self.drivers is None and self._source is None:
            return {}
        p = self.params
        return {"draws": self._draws, "kind": p.kind.clone(), "noise_std": p.noise_std.clone(),
                "values": {k: t.clone() for k, t in p.values.items()}}

    def load_drivers_state(self, sd: dict[str, object]) -> None:
        if (self.drivers is None and self._source is None) or not sd:
            return
        self._draws = int(sd["draws"])  # type: ignore[call-overload]
        self.params = CarFollowingParams(sd["kind"], dict(sd["values"]), sd["noise_std"])  # type: ignore[arg-type, call-overload]
        self._s_init = self._drawn_equilibrium_spacing(self.params)

    def equilibrium(self, v0: Tensor | None = None) -> PlatoonState:
        """Every vehicle at ``(s*, v*)`` (drawn populations: each HDV at the equilibrium spacing of
        its parameters at ``v*``); the head at ``v0`` if given (else ``v*``)."""
        if self._s_init is not None:
            s = self._s_init.clone()
        else:
            s = torch.full((self.B, self.n), self.cfg.s_star, dtype=self.dtype)
        v = torch.full((self.B, self.n + 1), self.cfg.v_star, dtype=self.dtype)
        if v0 is not None:
            v[:, 0] = v0
        return PlatoonState(s, v, torch.zeros_like(v), 0)

    def reset(
        self,
        state: PlatoonState | None = None,
        mask: Tensor | None = None,
        v0: Tensor | None = None,
    ) -> PlatoonState:
        """Reset all platoons (or those where ``mask (B,)`` is True) to ``state`` or equilibrium.

        A drawn driver population redraws the drivers of the platoons that reset first."""
        self.redraw(mask)
        new = state.clone() if state is not None else self.equilibrium(v0)
        if mask is None:
            self.state = new
        else:
            m1 = mask[:, None]
            st = self.state
            st.s = torch.where(m1, new.s, st.s)
            st.v = torch.where(m1, new.v, st.v)
            st.a = torch.where(m1, new.a, st.a)
            if bool(mask.all()):
                st.k = new.k
        return self.state

    # ----------------------------------------------------------------- dynamics
    def model_acceleration(self, state: PlatoonState | None = None) -> Tensor:
        """HDV model accelerations ``F_i`` for every follower column ``(B, n)`` (no noise)."""
        st = state or self.state
        return hdv_acceleration(st.s, st.v[:, 1:], st.v[:, :-1], self.params)

    def follower_acceleration(
        self, scenario: Scenario, u_cav: Tensor | None = None, noise: bool = False
    ) -> Tensor:
        """Accelerations ``(B, n)`` the followers apply from the current step: HDV model
        (+ noise if ``noise``), CAV commands ``u_cav`` (zeros if None), scenario overrides, all
        clipped to ``[a_min, a_max]`` (before the velocity floor)."""
        st = self.state
        a = self.model_acceleration(st)
        if noise and self._noisy:
            shape = (a.shape[0] // self.replicas, a.shape[1])
            w = torch.randn(shape, generator=self.generator, dtype=self.dtype)
            a = a + self.params.noise_std * (w if self.replicas == 1 else w.repeat(self.replicas, 1))
        a[:, self.cav_idx - 1] = 0.0 if u_cav is None else u_cav.to(self.dtype)
        ov = scenario.override(st.k, st.v)
        if ov is not None:
            veh, on, acc = ov
            if isinstance(veh, Tensor):  # one disturbed vehicle per environment, (B,) in 1..n
                hit = (torch.arange(1, self.n + 1) == veh[:, None]) & on[:, None]
                a = torch.where(hit, acc[:, None].to(a.dtype), a)
            else:
                a[:, veh - 1] = torch.where(on, acc, a[:, veh - 1])
        return a.clamp(self.cfg.a_min, self.cfg.a_max)

    def step(self, u_cav: Tensor, scenario: Scenario) -> PlatoonState:
        """Advance one step with CAV accelerations ``u_cav (B, m)`` (column order = ``cfg.cavs``)."""
        st = self.state
        cfg = self.cfg
        dt = cfg.dt
        if u_cav.shape != (self.B, len(cfg.cavs)):
            raise ValueError(f"u_cav has shape {tuple(u_cav.shape)}, expected ({self.B}, {len(cfg.cavs)})")
        a = self.follower_acceleration(scenario, u_cav, noise=True)
        head = scenario.head(st.k, st.v[:, 0])
        v0 = st.v[:, 0]
        if head.mode == "accel":
            v0_next = (v0 + dt * head.value.clamp(cfg.a_min, cfg.a_max)).clamp_min(0.0)
        else:
            v0_next = head.value.clamp_min(0.0)
        v_f_next = (st.v[:, 1:] + dt * a).clamp_min(0.0)
        v_next = torch.cat([v0_next[:, None], v_f_next], dim=1)
        if cfg.integrator == "euler":
            s_next = st.s + dt * (st.v[:, :-1] - st.v[:, 1:])
        else:  # semi-implicit: positions move with the new velocities (SUMO's default)
            s_next = st.s + dt * (v_next[:, :-1] - v_next[:, 1:])
        a_eff = (v_next - st.v) / dt
        self.state = PlatoonState(s_next, v_next, a_eff, st.k + 1)
        return self.state
