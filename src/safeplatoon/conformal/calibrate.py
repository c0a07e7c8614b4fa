"""Collect -> train -> calibrate -> check coverage: the conformal pipeline (paper Sec. III-C).

- :func:`fit_predictor`: one call from a config and a CAV controller to a calibrated
  :class:`~safeplatoon.conformal.predictor.ConformalPredictor` and its held-out coverage report.
- :func:`recalibrate_for_controller`: the same with fresh data from a *changed* CAV controller
  (e.g. the MAPPO nominal policy after training), warm-starting from the previous predictor.
- :func:`recalibrate_threshold`: only ``C`` recalibrated on fresh data from a changed controller,
  the nets kept.
- :func:`fit_predictor_layouts`: one type-shared predictor (``share: type``) for any layout, fitted
  and calibrated on the pooled rollouts of several layouts, its coverage reported per layout.
- :func:`coverage_report`: empirical coverage on held-out rollouts (SPEC 8).
- :func:`bound_trace`: ``C`` over time in a closed-loop run (static vs adaptive conformal).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from .. import __version__
from ..backends.dispatch import run_backend
from ..config import Config, ConfigError, PlatoonConfig, ScenarioConfig
from ..loop.controllers import Controller
from ..loop.view import CAVView, Layout
from ..platoon.population import derive_seed
from ..plotting import draw_conformal
from ..runtime.seeding import torch_generator
from ..runtime.threads import limited
from .config import ConformalConfig
from .data import CAV_INPUTS, HDV_INPUTS, RolloutData, VehicleSet, collect_rollouts, split_envs
from .nets import EnsembleMLP, TrainData, train_ensemble
from .predictor import LAYOUT_AGNOSTIC_SHARE, ConformalPredictor
from .threshold import conformal_index, nonconformity_scores, window_gather


@dataclass
class CalibrationResult:
    predictor: ConformalPredictor
    coverage: dict[str, Any]
    data: RolloutData
    splits: dict[str, Tensor]
    seconds: dict[str, float]


def _seed(cfg: Config, ccfg: ConformalConfig) -> int:
    return ccfg.seed if ccfg.seed is not None else cfg.seed


def _xy(
    data: RolloutData, layout: Layout, vs: VehicleSet, envs: Tensor, cols: Tensor, d: int, share: str
) -> tuple[Tensor, Tensor]:
    """Inputs ``(N, K, d)`` and targets ``(N, K)`` of the vehicles ``cols`` over ``envs``
    (per-type sharing stacks the vehicles into rows of one net, ``K = 1``)."""
    valid = data.flat_valid(envs)
    x = vs.features(data.flat_view(layout, envs))[valid][:, cols, :d].to(torch.float32)
    y = data.flat_target(envs)[valid][:, vs.vehicles[cols]].to(torch.float32)
    if share == "type":
        x, y = x.reshape(-1, 1, d), y.reshape(-1, 1)
    return x, y


def calibration_scores(pred: ConformalPredictor, data: RolloutData, envs: Tensor) -> Tensor:
    """Nonconformity scores ``R`` of every valid ``(step, env, CAV)`` of ``envs``, flattened: the
    pooled ``D_cal = U_i D_i,cal`` of paper Sec. III-C.2."""
    lay = pred.layout
    a_hat = pred.predict_static(data.flat_view(lay, envs)).a_hat
    R = nonconformity_scores(window_gather(lay, data.flat_target(envs)), a_hat, lay)
    return R[data.flat_valid(envs)].reshape(-1)


def fit_predictor(
    cfg: Config,
    controller: Controller,
    ccfg: ConformalConfig | None = None,
    *,
    data: RolloutData | None = None,
    init: ConformalPredictor | None = None,
) -> CalibrationResult:
    """Collect rollouts with ``controller`` (unless ``data`` is given), train one net per vehicle
    (or per type), calibrate ``C`` on the calibration rollouts, measure coverage on the test ones.

    ``init``: warm start from this predictor's nets (same layout and sharing)."""
    ccfg = ccfg or cfg.conformal
    with limited(ccfg.threads):
        return _fit(cfg, controller, ccfg, data, init)


def _fit(
    cfg: Config,
    controller: Controller,
    ccfg: ConformalConfig,
    data: RolloutData | None,
    init: ConformalPredictor | None,
) -> CalibrationResult:
    seed = _seed(cfg, ccfg)
    gen = torch_generator(seed)
    t0 = time.perf_counter()
    if data is None:
        data = collect_rollouts(cfg, controller, ccfg, seed=seed)
    t1 = time.perf_counter()
    splits = split_envs(data.E, ccfg, gen)
    layout = Layout.from_config(cfg.platoon)
    vs = VehicleSet.from_layout(layout)
    nets: dict[str, EnsembleMLP | None] = {"hdv": None, "cav": None}
    reports: dict[str, Any] = {}
    for kind, cols, d in (("hdv", vs.hdv_cols, HDV_INPUTS), ("cav", vs.cav_cols, CAV_INPUTS)):
        if cols.numel() == 0:
            continue
        xt, yt = _xy(data, layout, vs, splits["train"], cols, d, ccfg.share)
        xv, yv = _xy(data, layout, vs, splits["val"], cols, d, ccfg.share)
        prev = None if init is None else getattr(init, f"{kind}_net")
        if prev is not None and (prev.K, prev.hidden, prev.activation) == (
            xt.shape[1],
            ccfg.hidden,
            ccfg.activation,
        ):
            net = EnsembleMLP.from_dict(prev.to_dict())
        else:
            net = EnsembleMLP(xt.shape[1], d, ccfg.hidden, ccfg.activation, generator=gen)
        rep = train_ensemble(
            net,
            TrainData(xt, yt, xv, yv),
            lr=ccfg.lr,
            batch_size=ccfg.batch_size,
            max_epochs=ccfg.max_epochs,
            patience=ccfg.patience,
            generator=gen,
            progress=f"calibrate: fit {kind} nets",
        )
        nets[kind] = net
        reports[kind] = {
            "epochs": rep.epochs,
            "val_mse_normalised": rep.best_val_mse.tolist(),
            "train_rows": int(xt.shape[0]),
        }
    t2 = time.perf_counter()
    draft = ConformalPredictor(cfg.platoon, nets["hdv"], nets["cav"], ccfg.share, torch.zeros(0), ccfg.eps)
    scores = calibration_scores(draft, data, splits["cal"])
    n_rows = {k: int(data.flat_valid(v).sum()) for k, v in splits.items()}
    eff = cfg.model_dump(mode="json")
    eff["conformal"] = ccfg.model_dump(mode="json")
    prov = {
        "config": eff,
        "seed": seed,
        "controller": data.provenance["controller"],
        "data": dict(data.provenance),
        "rollouts": {k: int(v.numel()) for k, v in splits.items()},
        "samples": n_rows,
        "n_cal_scores": int(scores.numel()),
        "training": reports,
        "safeplatoon_version": __version__,
        "torch_version": str(torch.__version__),
    }
    pred = ConformalPredictor(
        cfg.platoon,
        nets["hdv"],
        nets["cav"],
        ccfg.share,
        scores,
        ccfg.eps,
        adaptive=ccfg.adaptive,
        aci_gamma=ccfg.aci_gamma,
        aci_max_bound=ccfg.aci_max_bound,
        provenance=prov,
    )
    t3 = time.perf_counter()
    cov = coverage_report(pred, data, splits["test"])
    cov["by_eps"] = {
        str(e): coverage_report(pred.with_eps(e), data, splits["test"])["test"]
        for e in sorted({ccfg.eps, 0.01, 0.05, 0.1})
    }
    secs = {"collect": t1 - t0, "train": t2 - t1, "calibrate": t3 - t2, "test": time.perf_counter() - t3}
    return CalibrationResult(pred, cov, data, splits, secs)


@dataclass
class LayoutsCalibration:
    """:func:`fit_predictor_layouts`' result: the predictor (for the config's platoon; any other
    through :meth:`~.predictor.ConformalPredictor.for_layout`), the coverage (pooled and per
    layout), and per layout its data and splits."""

    predictor: ConformalPredictor
    coverage: dict[str, Any]
    data: list[RolloutData]
    splits: list[dict[str, Tensor]]
    seconds: dict[str, float]


def pooled_coverage(per_layout: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Coverage of the pooled test scores from each layout's ``coverage_report(...)["test"]``:
    ``sum_l n_l cov_l / sum_l n_l`` (each layout's covered count is ``n_l cov_l``), with the
    binomial standard deviation of that many scores at the reports' ``eps``."""
    n = sum(int(r["test"]["n"]) for r in per_layout)
    covered = sum(int(r["test"]["n"]) * r["test"]["coverage"] for r in per_layout if r["test"]["n"])
    eps = float(per_layout[0]["eps"]) if per_layout else math.nan
    return {"n": n, "coverage": covered / n if n else math.nan,
            "binomial_std": math.sqrt(eps * (1 - eps) / max(n, 1)),
            "min_layout_coverage": min((r["test"]["coverage"] for r in per_layout if r["test"]["n"]),
                                       default=math.nan)}


def fit_predictor_layouts(
    cfg: Config,
    controllers: Sequence[tuple[PlatoonConfig, Controller]],
    ccfg: ConformalConfig | None = None,
) -> LayoutsCalibration:
    """One predictor for any layout: ``ccfg.envs`` rollouts on each ``(platoon, controller)`` of
    ``controllers`` (one batched run per layout: the only loop is over the few layouts; layout
    ``l`` seeded ``derive_seed(seed, "calibrate-layout", l)``), each split by rollout, one HDV net
    and one CAV net (``share: type``) trained on the pooled training rows of every layout, ``C``
    calibrated on the pooled calibration scores ``D_cal = U_l D_l,cal`` (paper Sec. III-C.2 pools
    over CAVs; here also over layouts), coverage on each layout's test rollouts (``per_layout``) and
    pooled (``test``). The predictor is built for ``cfg.platoon``."""
    ccfg = ccfg or cfg.conformal
    if ccfg.share != LAYOUT_AGNOSTIC_SHARE:
        raise ConfigError(
            f"field 'conformal.share': a predictor for several layouts shares its nets by type; got "
            f"{ccfg.share!r}; allowed: {LAYOUT_AGNOSTIC_SHARE}")
    if not controllers:
        raise ConfigError("field 'conformal.layouts': no layout to calibrate on")
    with limited(ccfg.threads):
        seed = _seed(cfg, ccfg)
        gen = torch_generator(seed)
        t0 = time.perf_counter()
        datas, splits, lays = [], [], []
        for i, (pc, ctrl) in enumerate(controllers):
            d = collect_rollouts(cfg.model_copy(update={"platoon": pc}), ctrl, ccfg,
                                 seed=derive_seed(seed, "calibrate-layout", i))
            datas.append(d)
            splits.append(split_envs(d.E, ccfg, gen))
            lay = Layout.from_config(pc)
            lays.append((lay, VehicleSet.from_layout(lay)))
        t1 = time.perf_counter()
        nets: dict[str, EnsembleMLP | None] = {"hdv": None, "cav": None}
        reports: dict[str, Any] = {}
        for kind, d_in in (("hdv", HDV_INPUTS), ("cav", CAV_INPUTS)):
            parts: dict[str, list[Tensor]] = {"xt": [], "yt": [], "xv": [], "yv": []}
            for data, sp, (lay, vs) in zip(datas, splits, lays, strict=True):
                cols = vs.hdv_cols if kind == "hdv" else vs.cav_cols
                if cols.numel() == 0:
                    continue
                for tag, part in (("t", "train"), ("v", "val")):
                    x, y = _xy(data, lay, vs, sp[part], cols, d_in, LAYOUT_AGNOSTIC_SHARE)
                    parts["x" + tag].append(x)
                    parts["y" + tag].append(y)
            if not parts["xt"]:
                continue
            xt, yt, xv, yv = (torch.cat(parts[k]) for k in ("xt", "yt", "xv", "yv"))
            net = EnsembleMLP(1, d_in, ccfg.hidden, ccfg.activation, generator=gen)
            rep = train_ensemble(net, TrainData(xt, yt, xv, yv), lr=ccfg.lr, batch_size=ccfg.batch_size,
                                 max_epochs=ccfg.max_epochs, patience=ccfg.patience, generator=gen,
                                 progress=f"calibrate: fit {kind} net")
            nets[kind] = net
            reports[kind] = {"epochs": rep.epochs, "val_mse_normalised": rep.best_val_mse.tolist(),
                             "train_rows": int(xt.shape[0])}
        t2 = time.perf_counter()
        scores = torch.cat([
            calibration_scores(ConformalPredictor(pc, nets["hdv"], nets["cav"], LAYOUT_AGNOSTIC_SHARE,
                                                  torch.zeros(0), ccfg.eps), data, sp["cal"])
            for (pc, _), data, sp in zip(controllers, datas, splits, strict=True)])
        eff = cfg.model_dump(mode="json")
        eff["conformal"] = ccfg.model_dump(mode="json")
        layouts = [{"n": pc.n, "cavs": list(pc.cavs)} for pc, _ in controllers]
        prov = {
            "config": eff, "seed": seed, "controller": datas[0].provenance["controller"],
            "layouts": layouts,
            "data": [dict(d.provenance) for d in datas],
            "n_cal_scores": int(scores.numel()), "training": reports,
            "safeplatoon_version": __version__, "torch_version": str(torch.__version__),
        }
        pred = ConformalPredictor(cfg.platoon, nets["hdv"], nets["cav"], LAYOUT_AGNOSTIC_SHARE, scores,
                                  ccfg.eps, adaptive=ccfg.adaptive, aci_gamma=ccfg.aci_gamma,
                                  aci_max_bound=ccfg.aci_max_bound, provenance=prov)
        t3 = time.perf_counter()
        per = [coverage_report(pred.for_layout(pc), data, sp["test"])
               for (pc, _), data, sp in zip(controllers, datas, splits, strict=True)]
        n_cal = int(scores.numel())
        cov = {
            "eps": pred.eps, "target_coverage": 1 - pred.eps, "threshold": pred.threshold, "n_cal": n_cal,
            "rank_p": conformal_index(n_cal, pred.eps),
            "threshold_infinite": conformal_index(n_cal, pred.eps) > n_cal,
            "test": pooled_coverage(per),
            "per_layout": [{**lay, "test": r["test"], "per_type": r["per_type"]}
                           for lay, r in zip(layouts, per, strict=True)],
        }
        secs = {"collect": t1 - t0, "train": t2 - t1, "calibrate": t3 - t2, "test": time.perf_counter() - t3}
        return LayoutsCalibration(pred, cov, datas, splits, secs)


def recalibrate_for_controller(
    cfg: Config,
    controller: Controller,
    previous: ConformalPredictor | None = None,
    ccfg: ConformalConfig | None = None,
) -> CalibrationResult:
    """Re-collect CAV-behaviour data after the CAV controller changed and refit everything.

    For the MAPPO engineer: call this with the trained policy as a ``Controller`` once training
    has changed it (e.g. every few hundred episodes, or once at the end), then save
    ``result.predictor.save(path)`` (its provenance records ``controller.name``).

    - The target of every CAV net is the acceleration that CAV *applies* (the simulator's
      effective acceleration), and the scores ``R`` compare against it. Collect with the
      controller whose applied inputs the other CAVs must predict: the bare nominal policy gives
      ``u_RL`` (clipped); the policy behind its safety layer (``with_safety(policy, cfg,
      predictor=...)``) gives ``u_RL + u_safe``. With the layer intervening, data from the bare
      policy under-covers (the corrections become prediction errors).
    - All nets are retrained, not only the CAV ones: a new CAV behaviour also moves the HDVs'
      state distribution; ``C`` is recalibrated on fresh calibration rollouts (an old ``C`` is
      not valid for a new behaviour). ``previous`` warm-starts the nets.
    """
    return fit_predictor(cfg, controller, ccfg, init=previous)


def recalibrate_threshold(
    cfg: Config,
    controller: Controller,
    previous: ConformalPredictor,
    ccfg: ConformalConfig | None = None,
) -> CalibrationResult:
    """Keep ``previous``'s nets and recalibrate only ``C`` on fresh rollouts of ``controller``
    (paper Eq. prediction error regions on a new ``D_cal``).

    The nets never saw these rollouts, so every split but the test one is calibration data
    (``train``, ``val`` and ``cal`` of :func:`~.data.split_envs` pooled); coverage is measured on
    the test rollouts as in :func:`fit_predictor`. Cheaper than a refit (no training), but the
    point predictions stay those of the behaviour ``previous`` was fitted on."""
    ccfg = ccfg or cfg.conformal
    with limited(ccfg.threads):
        seed = _seed(cfg, ccfg)
        gen = torch_generator(seed)
        t0 = time.perf_counter()
        data = collect_rollouts(cfg, controller, ccfg, seed=seed)
        t1 = time.perf_counter()
        splits = split_envs(data.E, ccfg, gen)
        cal = torch.cat([splits["train"], splits["val"], splits["cal"]]).sort().values
        scores = calibration_scores(previous, data, cal)
        prov = dict(previous.provenance)
        prov.update({
            "recalibrated": True,
            "seed": seed,
            "controller": data.provenance["controller"],
            "data": dict(data.provenance),
            "rollouts": {"cal": int(cal.numel()), "test": int(splits["test"].numel())},
            "n_cal_scores": int(scores.numel()),
        })
        pred = ConformalPredictor(
            cfg.platoon, previous.hdv_net, previous.cav_net, previous.share, scores, ccfg.eps,
            adaptive=ccfg.adaptive, aci_gamma=ccfg.aci_gamma, aci_max_bound=ccfg.aci_max_bound,
            provenance=prov,
        )
        t2 = time.perf_counter()
        cov = coverage_report(pred, data, splits["test"])
        secs = {"collect": t1 - t0, "train": 0.0, "calibrate": t2 - t1, "test": time.perf_counter() - t2}
        return CalibrationResult(pred, cov, data, {"cal": cal, "test": splits["test"]}, secs)


def coverage_report(pred: ConformalPredictor, data: RolloutData, envs: Tensor) -> dict[str, Any]:
    """Empirical coverage of ``C`` on the rollouts ``envs`` (through ``predict_static(view)``).

    ``test.coverage``: fraction of scores ``R <= C`` (the guaranteed event, one score per valid
    step and CAV); ``per_type`` / ``per_vehicle``: fraction of single errors ``|a_j - a_hat_j| <= C``
    over the neighbours of each type (each vehicle counted once per step).
    """
    lay, vs = pred.layout, pred.vs
    view = data.flat_view(lay, envs)
    valid = data.flat_valid(envs)
    target = data.flat_target(envs)
    R = nonconformity_scores(window_gather(lay, target), pred.predict_static(view).a_hat, lay)[valid]
    C, eps = pred.threshold, pred.eps
    err = (target[:, vs.vehicles] - pred.predict_vehicles(vs.features(view))).abs()[valid]
    N = R.numel()
    sd = math.sqrt(eps * (1 - eps) / max(N, 1))
    cov = float((R <= C).to(torch.float64).mean()) if N else math.nan

    def summary(e: Tensor) -> dict[str, Any]:
        if e.numel() == 0:
            return {"n": 0}
        return {
            "n": int(e.numel()),
            "coverage": float((e <= C).to(torch.float64).mean()),
            "mae": float(e.mean()),
            "rmse": float(e.pow(2).mean().sqrt()),
            "max_abs_error": float(e.max()),
        }

    n_cal = pred.cal_scores.numel()
    return {
        "eps": eps,
        "target_coverage": 1 - eps,
        "threshold": C,
        "n_cal": int(n_cal),
        "rank_p": conformal_index(n_cal, eps),
        "threshold_infinite": conformal_index(n_cal, eps) > n_cal,
        "test": {
            "n": int(N),
            "coverage": cov,
            "binomial_std": sd,
            "lower_3sigma": 1 - eps - 3 * sd,
            "mean_score": float(R.mean()) if N else math.nan,
        },
        "per_type": {
            "hdv": summary(err[:, vs.scored & ~vs.is_cav].reshape(-1)),
            "cav": summary(err[:, vs.scored & vs.is_cav].reshape(-1)),
        },
        "per_vehicle": {
            str(int(v)): {"kind": "cav" if bool(c) else "hdv", **summary(err[:, j])}
            for j, (v, c) in enumerate(zip(vs.vehicles, vs.is_cav, strict=True))
            if bool(vs.scored[j])
        },
    }


class _Probe:
    """Wraps a controller; at every step asks the predictor first and records what it said."""

    def __init__(self, controller: Controller, predictor: ConformalPredictor) -> None:
        self.inner, self.pred = controller, predictor
        self.name = getattr(controller, "name", "controller")
        self.a_hat: list[Tensor] = []
        self.bound: list[Tensor] = []

    def reset(self, batch_size: int) -> None:
        self.inner.reset(batch_size)
        self.pred.reset(batch_size)
        self.a_hat, self.bound = [], []

    def act(self, view: CAVView) -> Tensor:
        p = self.pred.predict(view)
        self.a_hat.append(p.a_hat)
        self.bound.append(p.bound)
        return self.inner.act(view)

    def stats(self) -> dict[str, Tensor]:
        return self.inner.stats()


def bound_trace(
    pred: ConformalPredictor,
    cfg: Config,
    controller: Controller,
    scenario: ScenarioConfig,
    *,
    steps: int | None = None,
    seed: int = 0,
) -> dict[str, Tensor]:
    """Closed-loop run of one platoon under ``scenario``: ``C`` per step and CAV, the scores ``R``
    and whether they were covered, with the predictor as configured (static or adaptive)."""
    probe = _Probe(controller, pred)
    res = run_backend(
        cfg.model_copy(update={"scenario": scenario}),
        probe,
        batch_size=1,
        steps=steps,
        record=True,
        seed=seed,
    )
    tr = res.trajectory
    assert tr is not None
    a_hat = torch.stack(probe.a_hat)[:, 0]  # (T, m, W)
    C = torch.stack(probe.bound)[:, 0]  # (T, m)
    R = nonconformity_scores(window_gather(pred.layout, tr.a[:, 0]), a_hat, pred.layout)
    return {
        "t": torch.arange(C.shape[0]) * cfg.platoon.dt,
        "C": C,
        "R": R,
        "covered": R <= C,
        "collision": res.metrics["collision"][0],
    }


def plot_conformal(
    pred: ConformalPredictor, data: RolloutData, env: int, vehicle: int, seconds: float, path: Path
) -> None:
    """Paper Fig. 2: truth, prediction and ``a_hat +- C`` for one vehicle of one held-out rollout,
    with the absolute error against ``C`` below."""
    vs, lay = pred.vs, pred.layout
    j = int(torch.nonzero(vs.vehicles == vehicle)[0, 0])
    T = min(data.T, max(2, round(seconds / data.dt)))
    envs = torch.tensor([env])
    feats = vs.features(data.flat_view(lay, envs))[:T]
    a_hat = pred.predict_vehicles(feats)[:, j].numpy()
    truth = data.flat_target(envs)[:T, vehicle].numpy()
    t = torch.arange(T).numpy() * data.dt
    kind = "CAV" if bool(vs.is_cav[j]) else "HDV"
    draw_conformal(t, truth, a_hat, pred.threshold, kind=kind, vehicle=vehicle, eps=pred.eps, path=path)
