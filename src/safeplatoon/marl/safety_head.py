"""The safety layer a method puts between the actor's mean and the action distribution.

SPEC.md section 7 / paper Sec. III-D.3: the Gaussian policy is centred on the *safe* action
``u = u_RL + u_safe(u_RL, theta_CBF)``; :class:`SafetyHead` computes it for every method:

====  =====================  ==================================================================
M2    no layer               ``u = u_RL``
M3    ``mode="noncoop"``     point predictions, no conformal margin
M4    ``mode="coop"``        point predictions, ``E_con = 0``
M5    ``mode="coop-cp"``     point predictions and the conformal bound ``C`` (Eq. E_con)
====  =====================  ==================================================================

The layer's CAV barrier is the method's (registry ``cav_barrier``: ``m4-braking`` / ``m5-braking``
use the braking-aware barrier, the others the paper's), whatever ``cfg.safety.cav_barrier`` says;
the commands pick the method from the ``--cav-barrier`` flag (:func:`safeplatoon.methods.resolve_method`).

Predictions come from the shipped conformal predictor (:func:`safeplatoon.conformal.
load_default_predictor`) when it exists; M3/M4 use its point predictions with the bound zeroed,
M5 its bound as well. Without the shipped predictor M2-M4 fall back to
:class:`~safeplatoon.loop.prediction.LastAccelerationPredictor`; M5 refuses (it needs the bound).
What was used is recorded in :attr:`SafetyHead.predictor_info` and in every checkpoint.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from ..config import Config, ConfigError
from ..conformal import default_predictor_path, load_default_predictor, load_predictor
from ..loop.prediction import AccelerationPredictor, LastAccelerationPredictor, Prediction
from ..loop.view import CAVView
from ..methods import Method, require_method
from ..safety import CBFLayer


@dataclass
class SafeAction:
    """``u (B, m)`` safe mean, ``u_safe (B, m)`` correction, ``relaxed (B, m)`` bool."""

    u: Tensor
    u_safe: Tensor
    relaxed: Tensor


def _file_info(path: str | Path | None) -> dict[str, Any]:
    if path is None:
        return {"file": None, "sha256": None}
    p = Path(path)
    digest = hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else None
    return {"file": p.name, "sha256": digest}


def _zero_bound(pred: Prediction) -> Prediction:
    return Prediction(pred.a_hat, torch.zeros_like(pred.bound))


class SafetyHead(nn.Module):
    """Wraps the method's CBF layer (trainable gains inside) and its predictor."""

    def __init__(self, method: Method, cfg: Config) -> None:
        super().__init__()
        self.method = require_method(method, "SafetyHead")
        self.mode = method.layer  # None: no layer
        self.cav_barrier = method.cav_barrier  # the method's CAV barrier (registry)
        self.layer: nn.Module | None = None
        predictor, info = self._predictor(cfg)
        self.predictor: AccelerationPredictor = predictor
        self.predictor_info: dict[str, Any] = info
        if self.mode is not None:
            self.layer = CBFLayer(cfg.platoon, cfg.safety.model_copy(
                update={"mode": self.mode, "cav_barrier": self.cav_barrier}))

    # ------------------------------------------------------------------ predictor
    def _predictor(self, cfg: Config) -> tuple[AccelerationPredictor, dict[str, Any]]:
        if self.mode is None:
            return LastAccelerationPredictor(), {"kind": "none", **_file_info(None)}
        pfile = cfg.mappo.predictor_file
        if pfile is not None:  # an explicit file must load: no silent fallback
            return load_predictor(pfile, cfg.platoon), {"kind": "conformal", **_file_info(pfile)}
        try:
            return load_default_predictor(cfg.platoon), {
                "kind": "conformal", **_file_info(default_predictor_path())}
        except ConfigError as exc:
            if self.mode == "coop-cp":
                raise ConfigError(
                    f"field 'method': {self.method.id} needs the shipped predictor: {exc}"
                ) from None
        return LastAccelerationPredictor(), {"kind": "last-acceleration", **_file_info(None)}

    def predict(self, view: CAVView) -> Prediction:
        """Predictions for the layer: M5 keeps the conformal bound, M3/M4 get bound 0."""
        pred = self.predictor.predict(view)
        return pred if self.mode == "coop-cp" else _zero_bound(pred)

    # ------------------------------------------------------------------ safe mean
    def forward(self, u_rl: Tensor, view: CAVView, pred: Prediction) -> SafeAction:
        """``u = u_RL + u_safe(u_RL, theta_CBF)`` (paper Eqs. partial_RL, partial_CBF), in the
        dtype of ``u_rl``; differentiable w.r.t. ``u_rl`` and the layer's gains."""
        if self.layer is None:
            z = torch.zeros_like(u_rl)
            return SafeAction(u_rl, z, torch.zeros_like(u_rl, dtype=torch.bool))
        out = self.layer(u_rl.to(view.s.dtype), view, pred)
        return SafeAction(out.u.to(u_rl.dtype), out.u_safe.to(u_rl.dtype), out.relaxed.bool())

    def gains(self) -> dict[str, float]:
        """Current positive CBF gains (means over their entries), for logging."""
        if self.layer is None:
            return {}
        out = {}
        for name in ("gamma_cav", "gamma_hdv"):
            g = getattr(self.layer, name, None)
            if isinstance(g, Tensor) and g.numel():
                out[name] = float(g.detach().double().mean())
        return out
