"""The interface through which a CAV predicts its neighbours' accelerations (paper Sec. III-C).

The CBF safety layer needs, for every vehicle in a CAV's window, the acceleration it will apply
from step ``k`` to ``k+1`` (``F_hat_i`` for an HDV, ``u_hat_j`` for another CAV), and, for M5, the
conformal bound ``C`` on the prediction error. A predictor sees only the CAV's view.

- :class:`LastAccelerationPredictor` (default until a calibrated predictor is loaded): each
  neighbour keeps its last observed acceleration ``(v(k) - v(k-1)) / dt``; bound 0.
- :class:`OraclePredictor`: reads the simulator's HDV models. **For tests only**, never a default:
  CAVs do not know how HDVs drive (paper Sec. II-A).
- The learned conformal predictor lives in :mod:`safeplatoon.conformal` and implements the same
  protocol.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import torch
from torch import Tensor

from .view import CAVView


@dataclass
class Prediction:
    """``a_hat (B, m, W)``: predicted acceleration of each window slot (padded slots 0; the ego's
    own slot is ignored by the layer); ``bound (B, m)``: conformal bound ``C`` per CAV (0 = none)."""

    a_hat: Tensor
    bound: Tensor


@runtime_checkable
class AccelerationPredictor(Protocol):
    def predict(self, view: CAVView) -> Prediction: ...


class LastAccelerationPredictor:
    """Zero-order hold of the last acceleration observed through the shared velocities."""

    def predict(self, view: CAVView) -> Prediction:
        B, m, _ = view.a_last.shape
        return Prediction(view.a_last.clone(), torch.zeros(B, m, dtype=view.a_last.dtype))


class OraclePredictor:
    """Exact HDV accelerations from the simulator, scenario overrides and clipping included
    (noise excluded). **Tests only.** CAV slots hold ``cav_accel`` when the caller sets it (e.g. to
    the other CAVs' nominal actions), else the last observed acceleration."""

    def __init__(self, simulator: object, scenario: object) -> None:
        self.sim = simulator
        self.scenario = scenario
        self.cav_accel: Tensor | None = None  # (B, n+1) accelerations by vehicle index, optional

    def predict(self, view: CAVView) -> Prediction:
        sim = self.sim
        F = sim.follower_acceleration(self.scenario)  # type: ignore[attr-defined]  (B, n)
        lay = view.layout
        B = F.shape[0]
        full = torch.cat([torch.zeros(B, 1, dtype=F.dtype), F], dim=1)  # column = vehicle index
        if self.cav_accel is not None:
            is_cav = torch.zeros(lay.n + 1, dtype=torch.bool)
            is_cav[list(lay.cavs)] = True
            full = torch.where(is_cav, self.cav_accel.to(F.dtype), full)
        else:
            full[:, list(lay.cavs)] = sim.state.a[:, list(lay.cavs)]  # type: ignore[attr-defined]
        a_hat = full[:, lay.idx.reshape(-1)].reshape(B, lay.m, lay.W) * lay.mask.to(F.dtype)
        return Prediction(a_hat, torch.zeros(B, lay.m, dtype=F.dtype))
