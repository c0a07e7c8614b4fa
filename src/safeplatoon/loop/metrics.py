"""Safety and efficiency metrics and the reward (SPEC.md sections 3 and 5), batched.

Conventions: follower arrays are ``(B, n)`` (column ``i-1`` = vehicle ``i``); ``first`` is the
index of the foremost CAV ``i_first``. System-level safety (paper Definition 2) concerns the
vehicles at or behind it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TypeVar

import numpy as np
import torch
from torch import Tensor

from ..config import PlatoonConfig, RewardConfig
from ..platoon.simulator import PlatoonState

_X = TypeVar("_X", Tensor, np.ndarray, float)


def cbf_h(s: _X, v: _X, tau: float) -> _X:
    """``h_i = s_i - tau v_i`` (paper Sec. III-B, the candidate of Eq. cbf_CAV; SPEC 6), the one
    definition: metrics, trajectories, case studies and the safety layer (tensor path, and its
    numba kernels, which compile this very function) all call it. Plain arithmetic, so it takes
    tensors, numpy arrays and floats alike."""
    return s - tau * v


def time_headway(s: Tensor, v: Tensor, v_min: float) -> Tensor:
    """``TH_i = s_i / v_i`` with ``v`` floored at ``v_min`` (config ``th_v_min``)."""
    return s / v.clamp_min(v_min)


def time_to_collision(s: Tensor, v: Tensor, v_prev: Tensor) -> Tensor:
    """``TTC_i = -s_i / (v_{i-1} - v_i)``; ``+inf`` unless closing in (``v_{i-1} < v_i``)."""
    closing = v - v_prev
    return torch.where(closing > 0, s / closing.clamp_min(1e-12), torch.full_like(s, math.inf))


# Instantaneous fuel model of Bowyer, Akcelik & Biggs (1985), "Guide to Fuel Consumption Analysis
# for Urban Traffic Management", ARRB Special Report SR 32, with the coefficients of a 1200 kg car
# as DeeP-LCC uses them (Wang et al., "DeeP-LCC: Data-EnabLEd Predictive Leading Cruise Control in
# Connected and Automated Vehicles", IEEE T-RO 2023, Sec. VI; soc-ucsd/DeeP-LCC
# plot_figure/Figure_NEDC_Statistics.m: R = 0.333 + 0.00108 v^2 + 1.2 a, F = 0.444 + 0.09 R v +
# 0.054 max(0, a)^2 v, F = 0.444 where R <= 0).
FUEL_IDLE = 0.444  # mL/s, alpha: the idle rate
FUEL_BETA1 = 0.090  # mL/kJ, beta_1: fuel per unit of energy drawn from the engine
FUEL_BETA2 = 0.054  # mL/(kJ m/s^2), beta_2 M / 1000: the extra fuel of a positive acceleration
FUEL_B1 = 0.333  # kN, rolling resistance
FUEL_B2 = 0.00108  # kN/(m/s)^2, aerodynamic drag
FUEL_MASS = 1.200  # t, M / 1000: inertia force (kN) per m/s^2


def fuel_rate(v: Tensor, a: Tensor) -> Tensor:
    """Instantaneous fuel consumption (mL/s) at speed ``v`` (m/s) and acceleration ``a`` (m/s^2),
    elementwise (any shape): ``f = alpha + beta_1 R_T v + [beta_2 M a^2 v / 1000]_{a > 0}`` where
    the total tractive force ``R_T = b_1 + b_2 v^2 + M a / 1000`` (kN) is positive, else the idle
    rate ``alpha`` (Bowyer, Akcelik & Biggs 1985; the constants above)."""
    r = FUEL_B1 + FUEL_B2 * v**2 + FUEL_MASS * a
    f = FUEL_IDLE + FUEL_BETA1 * r * v + FUEL_BETA2 * a.clamp_min(0.0) ** 2 * v
    return torch.where(r > 0, f, torch.full_like(f, FUEL_IDLE))


def reward(state: PlatoonState, cfg: PlatoonConfig, rc: RewardConfig) -> tuple[Tensor, Tensor, Tensor]:
    """Paper Eq. (global reward): ``R = w_g R_global + w_l sum_i R_i,local`` per environment.

    ``R_global = -(v_f - v_{f-1})^2 - sum_{HDV j behind f} (v_j - v_{f-1})^2`` (paper Sec. III-A)
    and ``R_i,local = w_eff r_eff + w_safe r_safe`` with ``r_eff = -1`` if ``TH_i >= 2.5`` and
    ``r_safe = log(TTC_i / 4)`` if ``0 <= TTC_i <= 4``; TTC is clamped below at ``ttc_floor``.
    Returns ``(R, R_global, sum_i R_i,local)``, each ``(B,)``.
    """
    f = cfg.first_cav
    v = state.v
    ref = v[:, f - 1]
    hdv_behind = [j for j in cfg.hdvs if j > f]
    r_glob = -((v[:, f] - ref) ** 2)
    if hdv_behind:
        r_glob = r_glob - ((v[:, hdv_behind] - ref[:, None]) ** 2).sum(dim=1)
    cav = torch.tensor(cfg.cavs)
    s_c, v_c, vp_c = state.s[:, cav - 1], v[:, cav], v[:, cav - 1]
    th = time_headway(s_c, v_c, cfg.th_v_min)
    r_eff = -(th >= rc.th_threshold).to(v.dtype)
    ttc = time_to_collision(s_c, v_c, vp_c)
    ttc_c = ttc.clamp_min(rc.ttc_floor)
    r_safe = torch.where(ttc <= rc.ttc_threshold, torch.log(ttc_c / rc.ttc_threshold), torch.zeros_like(ttc))
    r_loc = (rc.w_efficiency * r_eff + rc.w_safety * r_safe).sum(dim=1)
    return rc.w_global * r_glob + rc.w_local * r_loc, r_glob, r_loc


@dataclass
class MetricsAccumulator:
    """Running metrics over a batched run (no trajectory storage, so B can be 100,000).

    Means (time headway, AAVE, fuel rate) run over the states where an action is applied, ``k = 0..T-1``,
    and, in a run that collided, only up to the collision: over the states before the first one
    with a spacing ``s <= 0`` at or behind the first CAV (``first_collision_step``; the native
    simulator moves on through a collision, and a negative spacing would make a time headway
    negative). Safety quantities (collision, min spacing, min ``h``) cover every state, the final
    one ``k = T`` included. The return (``observe_reward``) is the sum over every step.

    ``fuel_rate`` (mL/s): :func:`fuel_rate` of each vehicle behind the head (``1..n``, as AAVE),
    averaged over them, for the step ``k -> k+1`` from the state ``k`` where the action is applied
    (its speed ``v_i(k)`` and the effective acceleration ``(v_i(k+1) - v_i(k)) / dt``), averaged
    over the same states as the other means. Times the averaged span it is a vehicle's fuel (mL).
    """

    cfg: PlatoonConfig
    rc: RewardConfig
    B: int
    dtype: torch.dtype = torch.float64
    collision: Tensor = field(init=False)
    collision_any: Tensor = field(init=False)
    first_collision_step: Tensor = field(init=False)
    min_spacing: Tensor = field(init=False)
    min_h: Tensor = field(init=False)
    th_sum: Tensor = field(init=False)
    aave_sum: Tensor = field(init=False)
    fuel_sum: Tensor = field(init=False)
    mean_steps: Tensor = field(init=False)  # per environment: the states the means run over
    ret: Tensor = field(init=False)
    steps: int = field(init=False, default=0)

    def __post_init__(self) -> None:
        B, dt = self.B, self.dtype
        self.f = self.cfg.first_cav
        self.cav = torch.tensor(self.cfg.cavs)
        self.collision = torch.zeros(B, dtype=torch.bool)
        self.collision_any = torch.zeros(B, dtype=torch.bool)
        self.first_collision_step = torch.full((B,), -1, dtype=torch.long)
        self.min_spacing = torch.full((B,), math.inf, dtype=dt)
        self.min_h = torch.full((B,), math.inf, dtype=dt)
        self.th_sum = torch.zeros(B, dtype=dt)
        self.aave_sum = torch.zeros(B, dtype=dt)
        self.fuel_sum = torch.zeros(B, dtype=dt)
        self._v_prev: Tensor | None = None  # followers' speeds at the previous state (fuel)
        self.mean_steps = torch.zeros(B, dtype=torch.long)
        self.ret = torch.zeros(B, dtype=dt)

    def observe_safety(self, st: PlatoonState) -> None:
        """Every state once, ``k = 0..T`` (also the fuel of the step that led to it: its
        acceleration ``st.a`` at the previous state's speed, while that state was live)."""
        if self._v_prev is not None:
            fuel = fuel_rate(self._v_prev, st.a[:, 1:]).mean(dim=1)
            self.fuel_sum += torch.where(~self.collision, fuel, torch.zeros((), dtype=fuel.dtype))
        self._v_prev = st.v[:, 1:]
        sb = st.s[:, self.f - 1 :]
        hb = cbf_h(sb, st.v[:, self.f :], self.cfg.tau)
        col = (sb <= 0).any(dim=1)
        new = col & (self.first_collision_step < 0)
        self.first_collision_step = torch.where(new, st.k, self.first_collision_step)
        self.collision |= col
        self.collision_any |= (st.s <= 0).any(dim=1)
        self.min_spacing = torch.minimum(self.min_spacing, sb.amin(dim=1))
        self.min_h = torch.minimum(self.min_h, hb.amin(dim=1))

    def observe_action_state(self, st: PlatoonState) -> None:
        """State ``k`` at which the action ``k -> k+1`` is applied; it enters the means while no
        collision has happened (this state included)."""
        self.observe_safety(st)
        live = ~self.collision
        th = time_headway(st.s[:, self.cav - 1], st.v[:, self.cav], self.cfg.th_v_min)
        zero = torch.zeros((), dtype=self.th_sum.dtype)
        self.th_sum += torch.where(live, th.mean(dim=1), zero)
        self.aave_sum += torch.where(live, (st.v[:, 1:] - st.v[:, :1]).abs().mean(dim=1), zero)
        self.mean_steps += live
        self.steps += 1

    def observe_reward(self, r: Tensor) -> None:
        self.ret += r

    def summary(self, dt: float) -> dict[str, Tensor]:
        """Per-environment metrics; ``first_collision_time`` is ``-1`` where none happened.
        ``avg_time_headway``, ``aave`` and ``fuel_rate`` are means up to the first collision (class
        docstring; 0 for a run that collided in its initial state, which has no state to average)."""
        T = self.mean_steps.clamp_min(1).to(self.dtype)
        fct = torch.where(
            self.first_collision_step >= 0,
            self.first_collision_step.to(self.dtype) * dt,
            torch.full_like(self.min_h, -1.0),
        )
        return {
            "collision": self.collision,
            "collision_any_vehicle": self.collision_any,
            "first_collision_time": fct,
            "min_spacing": self.min_spacing,
            "min_h": self.min_h,
            "h_nonnegative": self.min_h >= 0,
            "avg_time_headway": self.th_sum / T,
            "aave": self.aave_sum / T,
            "episode_return": self.ret,
            "fuel_rate": self.fuel_sum / T,
        }
