"""A nominal controller behind the CBF safety layer (benchmarks M3-M5 with any nominal policy)."""

from __future__ import annotations

import torch
from torch import Tensor

from ..config import Config
from ..loop.controllers import Controller
from ..loop.prediction import AccelerationPredictor, LastAccelerationPredictor, Prediction
from ..loop.view import KIND_CAV, CAVView, Layout
from .config import SafetyConfig
from .layer import CBFLayer, SafetyOutput


def share_nominal_actions(pred: Prediction, u_nom: Tensor, layout: Layout) -> Prediction:
    """Replace the CAV slots of ``pred.a_hat`` by those CAVs' nominal actions ``u_nom (B, m)``
    (what V2V intention sharing would give each CAV); HDV slots and the bound are kept."""
    B = u_nom.shape[0]
    full = torch.zeros(B, layout.n + 1, dtype=pred.a_hat.dtype)
    full[:, list(layout.cavs)] = u_nom.detach().to(pred.a_hat.dtype)
    cav_vals = full[:, layout.idx.reshape(-1)].reshape(B, layout.m, layout.W)
    a_hat = torch.where(layout.kind == KIND_CAV, cav_vals, pred.a_hat)
    return Prediction(a_hat, pred.bound)


class SafeController:
    """``u = u_nom + u_safe``: a nominal :class:`~safeplatoon.loop.controllers.Controller` corrected by
    a :class:`CBFLayer`, with a predictor (default :class:`LastAccelerationPredictor`).

    :meth:`stats` gives per-environment counters since :meth:`reset`: ``relaxed_steps`` (steps where
    some CAV's QP needed the CAV-constraint relaxation), ``interventions`` (steps where some CAV's
    ``|u_safe|`` exceeded ``intervention_tol``), ``qp_failures`` (steps with a non-optimal QP) and
    ``max_slack`` (largest HDV slack seen), merged with the nominal controller's own stats.
    """

    def __init__(
        self,
        nominal: Controller,
        layer: CBFLayer,
        predictor: AccelerationPredictor | None = None,
        *,
        share_nominal: bool | None = None,
    ) -> None:
        self.nominal = nominal
        self.layer = layer
        self.predictor = predictor if predictor is not None else LastAccelerationPredictor()
        cfg = layer.cfg
        self.share_nominal = cfg.share_nominal if share_nominal is None else share_nominal
        self.intervention_tol = cfg.intervention_tol
        self.name = f"{nominal.name}+{layer.mode}"
        self.last: SafetyOutput | None = None
        self.reset(1)

    def reset(self, batch_size: int) -> None:
        self.nominal.reset(batch_size)
        z = torch.zeros(batch_size, dtype=torch.long)
        self._relaxed, self._interv, self._fail = z.clone(), z.clone(), z.clone()
        self._slack = torch.zeros(batch_size, dtype=torch.float64)
        self.last = None

    def act(self, view: CAVView) -> Tensor:
        u_nom = self.nominal.act(view)
        pred = self.predictor.predict(view)
        if self.share_nominal:
            pred = share_nominal_actions(pred, u_nom, view.layout)
        with torch.no_grad():
            out = self.layer(u_nom, view, pred)
        if self._relaxed.shape[0] != u_nom.shape[0]:
            self.reset(u_nom.shape[0])
        self._relaxed += out.relaxed.any(dim=1).long()
        self._interv += (out.u_safe.abs() > self.intervention_tol).any(dim=1).long()
        self._fail += out.qp_failures.any(dim=1).long()
        self._slack = torch.maximum(self._slack, out.slack.amax(dim=1).to(torch.float64))
        self.last = out
        return out.u.detach()

    def stats(self) -> dict[str, Tensor]:
        out = dict(self.nominal.stats())
        out.update(
            relaxed_steps=self._relaxed.clone(), interventions=self._interv.clone(),
            qp_failures=self._fail.clone(), max_slack=self._slack.clone(),
        )
        return out


def with_safety(
    nominal: Controller,
    cfg: Config,
    safety: SafetyConfig | None = None,
    predictor: AccelerationPredictor | None = None,
) -> Controller:
    """``nominal`` behind the layer of ``cfg.safety`` (or ``safety``); unchanged for mode none."""
    sc = safety if safety is not None else cfg.safety
    if not sc.enabled:
        return nominal
    return SafeController(nominal, CBFLayer(cfg.platoon, sc), predictor)
