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

Any layout [ours] (``m3-any``, ``m4-any``, ``m5-any``): :class:`AnyLayoutSafetyHead` holds one
``gamma_cav`` shared by every CAV and one ``gamma_hdv`` shared by every HDV (the paper's per-vehicle
gains are keyed by absolute index, like the predictor's nets), one layer per platoon layout built
on those two gains, and the type-shared predictor (``conformal.share: type``, ``mappo.predictor_file``)
served on each layout (:meth:`~safeplatoon.conformal.ConformalPredictor.for_layout`); its ``k`` is
scaled where several CAVs are ahead of an HDV (:data:`ANY_LAYOUT_K_RULE`). Rows of a
batch carry their layout group: each group's rows are cropped to their own window and CAVs (the
padded agents of :class:`~safeplatoon.rl.layouts.LayoutMixEnv` never enter a QP) and go through
their group's layer; the one Python loop is over the groups present.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from ..config import Config, ConfigError, PlatoonConfig
from ..conformal import default_predictor_path, load_default_predictor, load_predictor
from ..loop.prediction import AccelerationPredictor, LastAccelerationPredictor, Prediction
from ..loop.view import CAVView, Layout
from ..methods import Method, require_method
from ..safety import CBFLayer
from ..safety.layer import _inv_softplus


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

    def predict(self, view: CAVView, group: Tensor | None = None) -> Prediction:
        """Predictions for the layer: M5 keeps the conformal bound, M3/M4 get bound 0 (``group``:
        unused, one layout)."""
        pred = self.predictor.predict(view)
        return pred if self.mode == "coop-cp" else _zero_bound(pred)

    # ------------------------------------------------------------------ safe mean
    def forward(
        self, u_rl: Tensor, view: CAVView, pred: Prediction, group: Tensor | None = None
    ) -> SafeAction:
        """``u = u_RL + u_safe(u_RL, theta_CBF)`` (paper Eqs. partial_RL, partial_CBF), in the
        dtype of ``u_rl``; differentiable w.r.t. ``u_rl`` and the layer's gains (``group``: unused)."""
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


# [SPEC 6] the k rule of an any-layout layer, whatever the config says: with three or more CAVs ahead
# of an HDV (any layout of 3+ CAVs) the paper's k = 0.4 gives k |S_i| >= 1, which "refuse" refuses;
# "scale" uses k_i = min(k, k_cap / |S_i|), the paper's k wherever |S_i| <= 2 (k_cap = 0.8)
ANY_LAYOUT_K_RULE = "scale"


class _SharedGainLayer(CBFLayer):
    """:class:`~safeplatoon.safety.CBFLayer` of one layout whose gains are the any-layout head's two
    shared raw gains, expanded to the layout's CAVs and HDVs (the layer's own per-vehicle parameters
    are removed; the shared ones are held in a tuple, so they are not parameters of this module)."""

    def __init__(self, platoon: PlatoonConfig, safety: Any, gains: tuple[Tensor, Tensor]) -> None:
        super().__init__(platoon, safety)
        del self.gamma_cav_raw
        del self.gamma_hdv_raw
        self._gains = gains

    @property
    def gamma_cav_raw(self) -> Tensor:  # type: ignore[override]
        return self._gains[0].expand(self.layout.m)

    @property
    def gamma_hdv_raw(self) -> Tensor:  # type: ignore[override]
        return self._gains[1].expand(len(self.hdv_vehicles))


def _same_layout(a: Layout, b: Layout) -> bool:
    return a is b or (a.n, a.cavs, a.ahead, a.behind) == (b.n, b.cavs, b.ahead, b.behind)


class AnyLayoutSafetyHead(nn.Module):
    """The layer of an any-layout method (module docstring) on the layouts ``platoons`` (group ``g``
    is ``platoons[g]``; default: the config's platoon). Same interface as :class:`SafetyHead`, with
    ``group (B,)`` long naming each row's layout group (None: every row in group 0)."""

    def __init__(self, method: Method, cfg: Config, platoons: Sequence[PlatoonConfig] | None = None) -> None:
        super().__init__()
        self.method = require_method(method, "AnyLayoutSafetyHead")
        if method.layer is None or not method.any_layout:
            raise ValueError(f"AnyLayoutSafetyHead: {method.id} is not a layered any-layout method")
        self.mode = method.layer
        self.cav_barrier = method.cav_barrier
        pcs = list(platoons) if platoons else [cfg.platoon]
        safety = cfg.safety.model_copy(update={"mode": self.mode, "cav_barrier": self.cav_barrier,
                                               "k_rule": ANY_LAYOUT_K_RULE})
        f64 = torch.float64
        self.gamma_cav_raw = nn.Parameter(torch.full((1,), _inv_softplus(safety.gamma_cav_init), dtype=f64))
        self.gamma_hdv_raw = nn.Parameter(torch.full((1,), _inv_softplus(safety.gamma_hdv_init), dtype=f64))
        gains = (self.gamma_cav_raw, self.gamma_hdv_raw)
        self.layouts = [Layout.from_config(pc) for pc in pcs]
        self._layers = [_SharedGainLayer(pc, safety, gains) for pc in pcs]  # not submodules: no state
        pfile = cfg.mappo.predictor_file
        if pfile is None:
            raise ConfigError(
                f"field 'mappo.predictor_file': {method.id} needs a predictor for any layout "
                "(conformal.share: type; the shipped default.pt has one net per vehicle index); make one "
                "with 'safeplatoon calibrate' under conformal.share: type and conformal.layouts")
        base = load_predictor(pfile, pcs[0], any_layout=True)
        self._predictors = [base] + [base.for_layout(pc) for pc in pcs[1:]]
        self.predictor: AccelerationPredictor = base  # group 0's (the one layout of an evaluation)
        self.layer: nn.Module | None = self._layers[0]
        self.predictor_info: dict[str, Any] = {"kind": "conformal", "share": base.share, **_file_info(pfile)}

    def _groups(self, view: CAVView, group: Tensor | None) -> list[tuple[int, Tensor | None]]:
        """``(g, rows)`` of every group present (``rows`` None: the whole batch)."""
        if group is None:
            if len(self.layouts) != 1 and not _same_layout(view.layout, self.layouts[0]):
                raise ValueError("AnyLayoutSafetyHead: rows of several layout groups need their group ids")
            return [(0, None)]
        return [(int(g), torch.nonzero(group == g).reshape(-1)) for g in torch.unique(group).tolist()]

    def _crop(self, g: int, view: CAVView, rows: Tensor | None) -> tuple[CAVView, int]:
        """Group ``g``'s rows of ``view``, cropped to its window and CAVs; the window's first column."""
        lay = self.layouts[g]
        if rows is None and _same_layout(view.layout, lay):
            return view, 0
        left = view.layout.ahead - lay.ahead

        def cut(x: Tensor) -> Tensor:
            x = x if rows is None else x[rows]
            return x[:, : lay.m, left : left + lay.W]

        cropped = CAVView(lay, cut(view.s), cut(view.v), cut(view.v_prev), cut(view.a_last), view.k, view.dt)
        return cropped, left

    def predict(self, view: CAVView, group: Tensor | None = None) -> Prediction:
        """Each group's predictions on its own layout, padded back to ``view``'s shape (zero on
        padded slots and agents); M5 keeps the conformal bound, M3/M4 get bound 0."""
        parts = self._groups(view, group)
        if parts == [(0, None)] and _same_layout(view.layout, self.layouts[0]):
            pred = self._predictors[0].predict(view)
            return pred if self.mode == "coop-cp" else _zero_bound(pred)
        a_hat = torch.zeros_like(view.s)
        bound = torch.zeros(view.s.shape[:2], dtype=view.s.dtype)
        for g, rows in parts:
            v, left = self._crop(g, view, rows)
            p = self._predictors[g].predict(v)
            lay = self.layouts[g]
            r = slice(None) if rows is None else rows
            a_hat[r, : lay.m, left : left + lay.W] = p.a_hat.to(a_hat.dtype)
            if self.mode == "coop-cp":
                bound[r, : lay.m] = p.bound.to(bound.dtype)
        return Prediction(a_hat, bound)

    def forward(
        self, u_rl: Tensor, view: CAVView, pred: Prediction, group: Tensor | None = None
    ) -> SafeAction:
        """``u = u_RL + u_safe`` of every real CAV, each group through its own layer (``u_safe`` 0
        and not relaxed on padded agents); differentiable w.r.t. ``u_rl`` and the two gains."""
        B, m = u_rl.shape
        u_safe = torch.zeros(B, m, dtype=u_rl.dtype)
        relaxed = torch.zeros(B, m, dtype=torch.bool)
        for g, rows in self._groups(view, group):
            v, left = self._crop(g, view, rows)
            lay = self.layouts[g]
            r = slice(None) if rows is None else rows
            a_hat = pred.a_hat[r][:, : lay.m, left : left + lay.W]
            p = Prediction(a_hat, pred.bound[r][:, : lay.m])
            out = self._layers[g](u_rl[r][:, : lay.m].to(v.s.dtype), v, p)
            us = out.u_safe.to(u_rl.dtype)
            if lay.m < m:
                us = torch.cat([us, us.new_zeros(us.shape[0], m - lay.m)], dim=1)
                pad = torch.zeros(us.shape[0], m - lay.m, dtype=torch.bool)
                rel = torch.cat([out.relaxed.bool(), pad], dim=1)
            else:
                rel = out.relaxed.bool()
            if rows is None:
                u_safe, relaxed = us, rel
            else:
                u_safe = u_safe.index_put((rows,), us)
                relaxed[rows] = rel
        return SafeAction(u_rl + u_safe, u_safe, relaxed)

    def gains(self) -> dict[str, float]:
        """The two shared positive CBF gains, for logging."""
        sp = nn.functional.softplus
        return {"gamma_cav": float(sp(self.gamma_cav_raw.detach()).mean()),
                "gamma_hdv": float(sp(self.gamma_hdv_raw.detach()).mean())}


def make_safety_head(
    method: Method, cfg: Config, platoons: Sequence[PlatoonConfig] | None = None
) -> SafetyHead | AnyLayoutSafetyHead:
    """The head of ``method``: :class:`AnyLayoutSafetyHead` for a layered any-layout method (on
    ``platoons``, default the config's), else :class:`SafetyHead`."""
    m = require_method(method, "make_safety_head")
    if m.any_layout and m.layer is not None:
        return AnyLayoutSafetyHead(m, cfg, platoons)
    return SafetyHead(m, cfg)
