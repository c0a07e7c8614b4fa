"""Controller interface, the car-following controller M1 (paper Sec. IV, benchmark M1) and the
classical CTH-ACC baseline :class:`LinearController` (config section ``linear``,
:mod:`safeplatoon.config.linear`).

A controller maps what the CAVs may see (:class:`~safeplatoon.loop.view.CAVView`) to their commanded
accelerations ``(B, m)``. It never reads the simulator or the HDV models. Controllers that
intervene (safety layers) count what they did in :meth:`Controller.stats`.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch
from torch import Tensor

from ..config import ConfigError, PlatoonConfig
from ..config.linear import LinearConfig
from ..platoon.models import build_params, hdv_acceleration
from ..platoon.simulator import DTYPES
from .view import CAVView


@runtime_checkable
class Controller(Protocol):
    name: str

    def reset(self, batch_size: int) -> None: ...

    def act(self, view: CAVView) -> Tensor: ...

    def stats(self) -> dict[str, Tensor]:
        """Per-environment counters accumulated since :meth:`reset` (e.g. ``relaxed_steps``)."""
        ...


class CarFollowingController:
    """M1: every CAV drives the car-following model ``platoon.m1_model`` with its default
    parameters on its own ``(s, v, v_prev)`` (the CAV's own model, not the HDVs' parameters)."""

    name = "m1"

    def __init__(self, cfg: PlatoonConfig) -> None:
        p = build_params(cfg, DTYPES[cfg.dtype], model=cfg.m1_model)
        cav = torch.tensor(cfg.cavs) - 1
        # keep only the CAV columns so shapes match (B, m)
        self.params = type(p)(
            kind=p.kind[cav], values={k: t[cav] for k, t in p.values.items()}, noise_std=p.noise_std[cav]
        )
        self._B = 0

    def reset(self, batch_size: int) -> None:
        self._B = batch_size

    def act(self, view: CAVView) -> Tensor:
        s, v, vp = view.ego
        return hdv_acceleration(s, v, vp, self.params)

    def stats(self) -> dict[str, Tensor]:
        return {}


class LinearController:
    """Classical baseline: constant-time-headway ACC feedback on each CAV's own ``(s, v, v_prev)``
    (Milanés & Shladover 2014; gains, time headway and spacing rule in :mod:`safeplatoon.config.linear`)::

        u = clip( k_s (s - s_0 - T_h v) + k_v (v_prev - v), a_min, a_max ),

    with ``s_0 = linear.standstill``, or ``s* - T_h v*`` when that is None (the CTH line through
    the paper's equilibrium, a fixed point of the controller). Batched over ``(B, m)``; it reads
    no HDV model and works behind any safety layer (:func:`safeplatoon.safety.controller.with_safety`).
    """

    name = "linear"

    def __init__(self, platoon: PlatoonConfig, linear: LinearConfig | None = None) -> None:
        lc = linear if linear is not None else LinearConfig()
        self.k_s, self.k_v, self.T_h = lc.k_s, lc.k_v, lc.time_headway
        s_0 = platoon.s_star - lc.time_headway * platoon.v_star if lc.standstill is None else lc.standstill
        if s_0 < 0:
            raise ConfigError(
                f"field 'linear.time_headway': got {lc.time_headway}; with linear.standstill unset it must "
                f"be at most s*/v* = {platoon.s_star / platoon.v_star:.4g} s (s_0 = s* - T_h v* >= 0)"
            )
        self.s_0 = s_0
        self.a_min, self.a_max = platoon.a_min, platoon.a_max

    def desired_spacing(self, v: Tensor) -> Tensor:
        """``s_des(v) = s_0 + T_h v``."""
        return self.s_0 + self.T_h * v

    def reset(self, batch_size: int) -> None:
        return None

    def feedback(self, view: CAVView) -> Tensor:
        """The law before the clip, ``k_s (s - s_des(v)) + k_v (v_prev - v)`` ``(B, m)``: the
        nominal a residual policy adds its correction to (:mod:`safeplatoon.marl.residual`)."""
        s, v, vp = view.ego
        return self.k_s * (s - self.desired_spacing(v)) + self.k_v * (vp - v)

    def act(self, view: CAVView) -> Tensor:
        return self.feedback(view).clamp(self.a_min, self.a_max)

    def stats(self) -> dict[str, Tensor]:
        return {}
