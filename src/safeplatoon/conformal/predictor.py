"""The calibrated conformal acceleration predictor (paper Sec. III-C) and its checkpoint.

:class:`ConformalPredictor` implements :class:`safeplatoon.loop.prediction.AccelerationPredictor`:
``predict(view)`` returns ``a_hat (B, m, W)``, the predicted acceleration ``a_hat^{t|t-1} =
xi_i(y_i^{t-1})`` of every window slot (the ego's own slot included, padded slots 0), and
``bound (B, m)``, the conformal threshold ``C`` of paper Eq. (prediction error regions) per CAV.

- Predictions are clipped to ``[a_min, a_max]`` like every acceleration of the simulator, so no
  error exceeds ``a_max - a_min``; a bound of ``+inf`` (too few calibration scores for ``eps``)
  is therefore reported as that cap, which covers every outcome just the same.
- ``adaptive=True`` adds online adaptive conformal inference (Gibbs & Candes 2021, "Adaptive
  conformal inference under distribution shift"): each environment and CAV keeps its own level
  ``alpha_t`` (explicit state, :meth:`ConformalPredictor.reset`), updated after each observed
  outcome by ``alpha_{t+1} = alpha_t + gamma (eps - err_t)``, ``err_t = 1{R_t > C_t}``, with
  ``C_t`` the calibration quantile at level ``1 - alpha_t``. The outcome of the prediction made at
  step ``k`` is read at step ``k+1`` from the view's ``a_last`` (shared velocities), so nothing
  outside the CAV's view is used. Call :meth:`predict` once per simulated step.

Any layout [ours]: an HDV's acceleration (FVD, paper Sec. II-B) is a function of its own
``(s, v, v_prev)`` only, and a CAV's of its own observation, so a net shared by every HDV and one
by every CAV (``conformal.share: type``) does not depend on where the vehicle sits nor on how many
vehicles there are. :meth:`ConformalPredictor.for_layout` serves such a predictor on any layout
(the vehicle map rebuilt, the nets and the threshold ``C`` kept); a ``share: vehicle`` predictor
(one net per absolute vehicle index, the shipped ``default.pt``) serves its own layout only and is
refused. Type sharing was chosen over a net per relative role (an HDV right behind a CAV, or
behind an HDV) by measurement (README "Any layout"): the role-keyed nets were no more accurate on
held-out layouts, and a role key fixes a partition that a new layout (a CAV platoon of 100) may
populate differently. The threshold of such a predictor is calibrated on the pooled scores of
several layouts (:func:`safeplatoon.conformal.calibrate.fit_predictor_layouts`).

Checkpoints are one ``torch.save`` file of plain tensors / dicts (``weights_only=True``), with
deterministic bytes (serialised in memory under a fixed archive name,
:func:`safeplatoon.runtime.io.save_torch_file`); a file holding a non-finite tensor is refused on load and
never written.
"""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from ..config import ConfigError, PlatoonConfig
from ..loop.prediction import Prediction
from ..loop.view import CAVView, Layout
from ..runtime.io import find_nonfinite, load_torch_file, save_torch_file
from .data import CAV_INPUTS, HDV_INPUTS, VehicleSet
from .nets import EnsembleMLP
from .threshold import conformal_threshold, nonconformity_scores, threshold_at_levels

FORMAT = "safeplatoon.conformal_predictor"
VERSION = 1
DEFAULT_PREDICTOR = "data/predictors/default.pt"  # inside the safeplatoon package
# the sharing under which one predictor serves every layout (module docstring, "Any layout")
LAYOUT_AGNOSTIC_SHARE = "type"


def layout_signature(cfg: PlatoonConfig) -> dict[str, Any]:
    """What a predictor depends on structurally: the window geometry and the step length."""
    lay = Layout.from_config(cfg)
    return {"n": lay.n, "cavs": list(lay.cavs), "ahead": lay.ahead, "behind": lay.behind, "dt": cfg.dt}


class ConformalPredictor:
    """Learned acceleration predictors with a calibrated error bound (see module docstring)."""

    def __init__(
        self,
        platoon: PlatoonConfig,
        hdv_net: EnsembleMLP | None,
        cav_net: EnsembleMLP | None,
        share: str,
        cal_scores: Tensor,
        eps: float,
        *,
        adaptive: bool = False,
        aci_gamma: float = 0.005,
        aci_max_bound: float | None = None,
        provenance: dict[str, Any] | None = None,
        threshold_floor: float | None = None,
    ) -> None:
        self.layout = Layout.from_config(platoon)
        self.signature = layout_signature(platoon)
        self.vs = VehicleSet.from_layout(self.layout)
        self.a_min, self.a_max = float(platoon.a_min), float(platoon.a_max)
        self.cap = self.a_max - self.a_min
        self.hdv_net, self.cav_net, self.share = hdv_net, cav_net, share
        self._hdv_cols, self._cav_cols = self.vs.hdv_cols, self.vs.cav_cols
        for net, cols, name in ((hdv_net, self._hdv_cols, "HDV"), (cav_net, self._cav_cols, "CAV")):
            need = 0 if cols.numel() == 0 else (cols.numel() if share == "vehicle" else 1)
            have = 0 if net is None else net.K
            # a type-shared net may serve a layout without vehicles of its type (an all-CAV window)
            if have != need and not (share == LAYOUT_AGNOSTIC_SHARE and need == 0 and have == 1):
                raise ConfigError(f"field 'predictor': {have} {name} nets, the layout needs {need}")
        self._hdv_of = self._net_of(self._hdv_cols)
        self._cav_of = self._net_of(self._cav_cols)
        self.cal_scores = torch.sort(cal_scores.reshape(-1).to(torch.float64)).values
        self.eps = float(eps)
        # a floor under the calibrated quantile (closed-loop calibration's ratchet,
        # safeplatoon.evaluation.cocalibration): C = min(max(quantile, floor), a_max - a_min)
        if threshold_floor is not None and not (math.isfinite(threshold_floor) and threshold_floor >= 0):
            raise ConfigError(
                f"field 'threshold_floor': got {threshold_floor!r}; allowed: a finite number >= 0")
        self.threshold_floor = None if threshold_floor is None else float(threshold_floor)
        q = conformal_threshold(self.cal_scores, self.eps)
        self.threshold = min(q if self.threshold_floor is None else max(q, self.threshold_floor), self.cap)
        self.adaptive = bool(adaptive)
        self.aci_gamma = float(aci_gamma)
        # Largest adaptive bound; None = the trivial bound a_max - a_min (Gibbs & Candes' whole space).
        self.aci_max_bound = None if aci_max_bound is None else min(float(aci_max_bound), self.cap)
        self.provenance = dict(provenance or {})
        self.reset()

    def _net_of(self, cols: Tensor) -> Tensor | None:
        """The net of each vehicle column: ``None`` (column ``k`` uses net ``k``, no gather of the
        weights per call) for ``share="vehicle"``, net 0 for all with ``share="type"``."""
        return None if self.share == "vehicle" else torch.zeros(cols.numel(), dtype=torch.long)

    # ------------------------------------------------------------------ prediction
    @torch.no_grad()
    def predict_vehicles(self, feats: Tensor) -> Tensor:
        """Features ``(B, V, 4)`` of the vehicles in range -> accelerations ``(B, V)``, clipped."""
        out = torch.zeros(feats.shape[:2], dtype=feats.dtype)
        for net, cols, of, d in (
            (self.hdv_net, self._hdv_cols, self._hdv_of, HDV_INPUTS),
            (self.cav_net, self._cav_cols, self._cav_of, CAV_INPUTS),
        ):
            if net is not None and cols.numel():
                x = feats[:, cols, :d].transpose(0, 1).to(torch.float32)  # (V_type, B, d)
                out[:, cols] = net(x, of).transpose(0, 1).to(feats.dtype)
        return out.clamp(self.a_min, self.a_max)

    def predict_static(self, view: CAVView) -> Prediction:
        """Split-conformal prediction: the calibrated ``C`` for every environment and CAV."""
        self._check_view(view)
        a_hat = self.vs.to_windows(self.predict_vehicles(self.vs.features(view)), self.layout)
        B = a_hat.shape[0]
        return Prediction(a_hat, torch.full((B, self.layout.m), self.threshold, dtype=a_hat.dtype))

    def predict(self, view: CAVView) -> Prediction:
        """``AccelerationPredictor.predict``; with ``adaptive`` the bound follows ACI."""
        pred = self.predict_static(view)
        if not self.adaptive:
            return pred
        B = pred.a_hat.shape[0]
        if self.alpha is None or self.alpha.shape[0] != B:
            self.reset(B)
        assert self.alpha is not None and self._has_prev is not None
        if self._last_k is not None and view.k == self._last_k + 1:
            R = nonconformity_scores(view.a_last, self._prev_a_hat, self.layout)  # outcome of step k-1
            err = (R > self._prev_C).to(torch.float64)
            step = self.aci_gamma * (self.eps - err)
            self.alpha = torch.where(self._has_prev[:, None], self.alpha + step, self.alpha)
        cap = self.cap if self.aci_max_bound is None else self.aci_max_bound
        C = threshold_at_levels(self.cal_scores, self.alpha, cap).to(pred.a_hat.dtype)
        self._prev_a_hat, self._prev_C = pred.a_hat, C
        self._has_prev = torch.ones(B, dtype=torch.bool)
        self._last_k = view.k
        return Prediction(pred.a_hat, C)

    def reset(self, batch_size: int | None = None, mask: Tensor | None = None) -> None:
        """Reset the adaptive state: of every environment (new batch of ``batch_size``), or only
        where ``mask (B,)`` is True (environments that were reset)."""
        if mask is not None and self.alpha is not None and self._has_prev is not None:
            self.alpha = torch.where(mask[:, None], torch.full_like(self.alpha, self.eps), self.alpha)
            self._has_prev = self._has_prev & ~mask
            return
        B = batch_size
        self.alpha: Tensor | None = (
            None if B is None else torch.full((B, self.layout.m), self.eps, dtype=torch.float64)
        )
        self._has_prev: Tensor | None = None if B is None else torch.zeros(B, dtype=torch.bool)
        self._prev_a_hat = torch.zeros(0)
        self._prev_C = torch.zeros(0)
        self._last_k: int | None = None

    def _rebuild(self, **changes: Any) -> ConformalPredictor:
        """The same nets and calibration scores with ``changes`` to the other constructor
        arguments (``platoon``, ``eps``, ``adaptive``, ``provenance``, ``threshold_floor``, ...)."""
        args: dict[str, Any] = {
            "platoon": self._platoon_stub(), "eps": self.eps, "adaptive": self.adaptive,
            "aci_gamma": self.aci_gamma, "aci_max_bound": self.aci_max_bound,
            "provenance": self.provenance, "threshold_floor": self.threshold_floor,
        }
        args.update(changes)
        return ConformalPredictor(hdv_net=self.hdv_net, cav_net=self.cav_net, share=self.share,
                                  cal_scores=self.cal_scores, **args)

    def with_eps(self, eps: float, adaptive: bool | None = None) -> ConformalPredictor:
        """The same nets recalibrated for another ``eps`` from the stored calibration scores."""
        return self._rebuild(eps=eps, adaptive=self.adaptive if adaptive is None else adaptive)

    def with_threshold_floor(self, floor: float) -> ConformalPredictor:
        """The same nets and calibration scores with ``C`` at least ``floor`` (m/s^2)."""
        return self._rebuild(threshold_floor=floor)

    @property
    def layout_agnostic(self) -> bool:
        """Its nets are keyed by vehicle type, not by vehicle index: :meth:`for_layout` serves it on
        any layout."""
        return self.share == LAYOUT_AGNOSTIC_SHARE

    def for_layout(self, platoon: PlatoonConfig) -> ConformalPredictor:
        """The same nets and calibration scores (hence the same ``C``) serving ``platoon``'s layout
        (any ``n``, CAV set and communication range; the step ``dt`` and the acceleration bounds
        must be the calibration's). Refused, one :class:`ConfigError` line, for a ``share: vehicle``
        predictor (its nets are keyed by absolute vehicle index)."""
        if not self.layout_agnostic:
            raise ConfigError(
                f"field 'conformal.share': this predictor has share {self.share!r} (one net per vehicle "
                f"index of {_describe(self.signature)}) and serves that layout only; allowed for any "
                f"layout: share {LAYOUT_AGNOSTIC_SHARE!r} (safeplatoon calibrate with "
                f"conformal.share: {LAYOUT_AGNOSTIC_SHARE})")
        have = (self.signature["dt"], self.a_min, self.a_max)
        want = (float(platoon.dt), float(platoon.a_min), float(platoon.a_max))
        if have != want:
            raise ConfigError(
                f"field 'predictor': calibrated at dt={have[0]:g}, a=[{have[1]:g}, {have[2]:g}]; this "
                f"platoon has dt={want[0]:g}, a=[{want[1]:g}, {want[2]:g}]: recalibrate for it")
        prov = {**self.provenance,
                "calibrated_layout": self.provenance.get("calibrated_layout", self.signature)}
        return self._rebuild(platoon=platoon, provenance=prov)

    def _platoon_stub(self) -> PlatoonConfig:
        s = self.signature
        return PlatoonConfig(
            n=s["n"],
            cavs=s["cavs"],
            comm_ahead=s["ahead"],
            comm_behind=s["behind"],
            dt=s["dt"],
            a_min=self.a_min,
            a_max=self.a_max,
        )

    def _check_view(self, view: CAVView) -> None:
        lay = view.layout
        if (lay.n, lay.cavs, lay.ahead, lay.behind) != (
            self.layout.n,
            self.layout.cavs,
            self.layout.ahead,
            self.layout.behind,
        ):
            hint = (" (serve another layout with for_layout)" if self.layout_agnostic else
                    f" (share {self.share!r} serves its own layout only; share "
                    f"{LAYOUT_AGNOSTIC_SHARE!r} serves any)")
            raise ConfigError(
                f"field 'predictor': made for {_describe(self.signature)}, got a view of "
                f"n={lay.n}, cavs={list(lay.cavs)}, range ahead={lay.ahead} behind={lay.behind}{hint}"
            )

    # ------------------------------------------------------------------ checkpoint
    def to_checkpoint(self) -> dict[str, Any]:
        floor = {} if self.threshold_floor is None else {"threshold_floor": self.threshold_floor}
        return {
            "format": FORMAT,
            "version": VERSION,
            "layout": dict(self.signature),
            "a_bounds": [self.a_min, self.a_max],
            "share": self.share,
            "nets": {
                "hdv": None if self.hdv_net is None else self.hdv_net.to_dict(),
                "cav": None if self.cav_net is None else self.cav_net.to_dict(),
            },
            "vehicles": self.vs.vehicles.clone(),
            "eps": self.eps,
            "threshold": self.threshold,
            "cal_scores": self.cal_scores.clone(),  # float64: the threshold is exact after loading
            "n_cal": int(self.cal_scores.numel()),
            "adaptive": {"enabled": self.adaptive, "gamma": self.aci_gamma, "max_bound": self.aci_max_bound},
            "provenance": self.provenance,
            **floor,  # only where set: every other predictor's bytes stay as they were
        }

    def save(self, path: str | Path) -> None:
        """Write the checkpoint atomically with deterministic bytes
        (:func:`safeplatoon.runtime.io.save_torch_file`; refuses non-finite tensors)."""
        save_torch_file(path, self.to_checkpoint())

    @classmethod
    def from_checkpoint(
        cls,
        ck: Any,
        platoon: PlatoonConfig | None = None,
        *,
        source: str = "checkpoint",
        adaptive: bool | None = None,
        aci_gamma: float | None = None,
        aci_max_bound: float | None = None,
        any_layout: bool = False,
    ) -> ConformalPredictor:
        """Rebuild a predictor; refuse another format, a malformed file or another layout.

        ``adaptive`` / ``aci_gamma`` / ``aci_max_bound``: override the stored ACI settings (None
        keeps what the checkpoint says). ``any_layout``: serve ``platoon``'s layout through
        :meth:`for_layout` instead of refusing another one (a ``share: vehicle`` file is refused)."""
        where = f"field 'predictor': {source}"
        if not isinstance(ck, dict) or ck.get("format") != FORMAT:
            got = ck.get("format") if isinstance(ck, dict) else type(ck).__name__
            raise ConfigError(
                f"{where} is not a conformal predictor checkpoint (format {got!r}, expected {FORMAT!r})"
            )
        if ck.get("version") != VERSION:
            raise ConfigError(
                f"{where} has format version {ck.get('version')!r}; this safeplatoon reads {VERSION}"
            )
        bad = find_nonfinite(ck)
        if bad is not None:
            raise ConfigError(f"{where} holds a non-finite tensor (NaN or inf) at {bad!r}")
        try:
            sig = dict(ck["layout"])
            a_min, a_max = (float(x) for x in ck["a_bounds"])
            stub = PlatoonConfig(
                n=sig["n"],
                cavs=sig["cavs"],
                comm_ahead=sig["ahead"],
                comm_behind=sig["behind"],
                dt=sig["dt"],
                a_min=a_min,
                a_max=a_max,
            )
            nets = ck["nets"]
            hdv = None if nets["hdv"] is None else EnsembleMLP.from_dict(nets["hdv"])
            cav = None if nets["cav"] is None else EnsembleMLP.from_dict(nets["cav"])
            ad = ck["adaptive"]
            pred = cls(
                stub,
                hdv,
                cav,
                str(ck["share"]),
                ck["cal_scores"],
                float(ck["eps"]),
                adaptive=bool(ad["enabled"]) if adaptive is None else adaptive,
                aci_gamma=float(ad["gamma"]) if aci_gamma is None else aci_gamma,
                aci_max_bound=ad.get("max_bound") if aci_max_bound is None else aci_max_bound,
                provenance=dict(ck["provenance"]),
                threshold_floor=None if ck.get("threshold_floor") is None else float(ck["threshold_floor"]),
            )
        except ConfigError:
            raise
        except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as exc:
            raise ConfigError(
                f"{where} is malformed ({type(exc).__name__}: {str(exc).splitlines()[0][:120]})"
            ) from None
        if not torch.equal(pred.vs.vehicles, torch.as_tensor(ck["vehicles"])) or not math.isclose(
            pred.threshold, min(float(ck["threshold"]), pred.cap), rel_tol=1e-6, abs_tol=1e-9
        ):
            raise ConfigError(f"{where} is inconsistent (vehicles or threshold do not match its data)")
        if platoon is not None and any_layout:
            try:
                return pred.for_layout(platoon)
            except ConfigError as exc:
                raise ConfigError(f"{where}: {str(exc).removeprefix('field ')}") from None
        if platoon is not None:
            want = layout_signature(platoon)
            if want != sig or [platoon.a_min, platoon.a_max] != [a_min, a_max]:
                raise ConfigError(
                    f"{where} was made for {_describe(sig)}, a=[{a_min:g}, {a_max:g}]; this platoon has "
                    f"{_describe(want)}, a=[{platoon.a_min:g}, {platoon.a_max:g}]: recalibrate with "
                    "'safeplatoon calibrate' for this layout"
                )
        return pred


def _describe(sig: dict[str, Any]) -> str:
    rng = f"range ahead={sig['ahead']} behind={sig['behind']}"
    return f"n={sig['n']}, cavs={sig['cavs']}, {rng}, dt={sig['dt']:g}"


def load_predictor(
    path: str | Path,
    platoon: PlatoonConfig | None = None,
    *,
    adaptive: bool | None = None,
    aci_gamma: float | None = None,
    aci_max_bound: float | None = None,
    any_layout: bool = False,
) -> ConformalPredictor:
    """Load a checkpoint written by :meth:`ConformalPredictor.save` (``weights_only=True``); a
    missing, unreadable or non-finite file is refused (:func:`safeplatoon.runtime.io.load_torch_file`).
    ``any_layout``: see :meth:`ConformalPredictor.from_checkpoint`."""
    p = Path(path)
    ck = load_torch_file(p, field="predictor")
    return ConformalPredictor.from_checkpoint(
        ck, platoon, source=repr(str(p)), adaptive=adaptive, aci_gamma=aci_gamma, aci_max_bound=aci_max_bound,
        any_layout=any_layout,
    )


def default_predictor_path() -> Path:
    return Path(str(resources.files("safeplatoon").joinpath(DEFAULT_PREDICTOR)))


def load_default_predictor(
    platoon_cfg: PlatoonConfig,
    *,
    adaptive: bool = False,
    aci_gamma: float | None = None,
    aci_max_bound: float | None = None,
) -> ConformalPredictor:
    """The shipped predictor used by M3/M4/M5 (``safeplatoon/data/predictors/default.pt``, made for
    the paper's platoon: n=7, CAVs 2 and 4, whole-platoon range, dt 0.1). A platoon of another
    layout is refused with a one-line ConfigError. ``adaptive=True`` switches on online adaptive
    conformal inference (off in the shipped file)."""
    return load_predictor(
        default_predictor_path(),
        platoon_cfg,
        adaptive=adaptive,
        aci_gamma=aci_gamma,
        aci_max_bound=aci_max_bound,
    )
