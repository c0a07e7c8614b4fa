"""Controller interface and the car-following controller M1 (paper Sec. IV, benchmark M1).

A controller maps what the CAVs may see (:class:`~safeplatoon.view.CAVView`) to their commanded
accelerations ``(B, m)``. It never reads the simulator or the HDV models. Controllers that
intervene (safety layers) count what they did in :meth:`Controller.stats`.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch
from torch import Tensor

from .config import PlatoonConfig
from .models import build_params, hdv_acceleration
from .simulator import DTYPES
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
