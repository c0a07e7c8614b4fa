"""Forward+backward time of ``CBFLayer`` against today's code and the frozen first layer, same run.

Three implementations run on the same inputs, round-robin so that the noise of a shared machine
hits them alike (the fastest call of each is reported):

* ``new`` -- the working tree's :class:`CBFLayer` (the CBF maths written once, safety/cbf.py);
* ``today`` -- the package at git revision ``--baseline`` (default: the last commit before that
  change), imported beside it as ``safeplatoon_base`` (:mod:`baseline`) with the same gains;
  ``today / new >= 1`` means no slowdown (the thing this benchmark checks);
* ``legacy`` -- ``legacy_forward`` of ``tests/reference_layer.py``, the frozen layer of commit
  fa02e84 that the exactness tests hold both paths to.

Inputs (``--states``): ``random`` -- uniform random states, gains and nominal actions (most QPs
have an active constraint); ``mappo`` -- ``(u_RL, view, prediction)`` sampled from a rollout of
the M5 trainer after one update (its own layer and gains), i.e. what training hands the layer
(most QPs are inactive there).

For every batch size ``B`` (environments; the layer solves ``B x m`` QPs) two cases are timed:

* ``fwd+bwd``: ``out = layer(u_nom, view, pred); out.u @ weights`` backward to ``u_nom`` and the
  gains (what a PPO minibatch does);
* ``no_grad``: forward only under ``torch.no_grad()`` (what a rollout step does).

The largest relative difference of ``new`` against ``legacy`` and ``today`` over every output and
gradient is printed as well (0 = bitwise equal).

    .venv/bin/python benchmarks/safety_layer.py [--batches 16,512,10000] [--states random,mappo]
        [--baseline REV] [--threads 1]
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import os
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import numba
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from baseline import DEFAULT_REF, baseline_module, load_baseline
from safeplatoon.config import PlatoonConfig
from safeplatoon.loop.prediction import Prediction
from safeplatoon.loop.view import CAVView
from safeplatoon.methods import get_method
from safeplatoon.safety import CBFLayer, SafetyConfig, SafetyOutput

D = torch.float64


def _load_reference() -> ModuleType:
    """``tests/reference_layer.py`` (the frozen first layer), imported by path."""
    path = Path(__file__).resolve().parents[1] / "tests" / "reference_layer.py"
    spec = importlib.util.spec_from_file_location("safeplatoon_reference_layer", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


reference = _load_reference()
random_inputs = reference.random_inputs
legacy_forward = reference.legacy_forward

Forward = Callable[..., SafetyOutput]


def new_forward(layer: Any, u_nom: torch.Tensor, view: CAVView, pred: Prediction,
                e_con: torch.Tensor | None = None) -> SafetyOutput:
    return layer(u_nom, view, pred, e_con)


def _fwd_bwd(fwd: Forward, layer: Any, u_nom: torch.Tensor, view: CAVView, pred: Prediction,
             weights: torch.Tensor) -> tuple[SafetyOutput, tuple[torch.Tensor, ...]]:
    u = u_nom.detach().clone().requires_grad_(True)
    out = fwd(layer, u, view, pred)
    params = (u, layer.gamma_cav_raw, layer.gamma_hdv_raw)
    grads = torch.autograd.grad((out.u * weights).sum(), params, allow_unused=True)
    return out, tuple(torch.zeros_like(p) if g is None else g for p, g in zip(params, grads, strict=True))


def max_difference(a: tuple[Forward, Any], b: tuple[Forward, Any], u_nom: torch.Tensor, view: CAVView,
                   pred: Prediction) -> float:
    """Largest ``|a - b| / (1 + max |a|)`` over every output field and the gradients of
    ``u @ weights`` (inf if a status or flag differs); ``a``, ``b``: ``(forward, layer)``."""
    weights = torch.randn(u_nom.shape, generator=torch.Generator().manual_seed(7), dtype=u_nom.dtype)
    o_a, g_a = _fwd_bwd(a[0], a[1], u_nom, view, pred, weights)
    o_b, g_b = _fwd_bwd(b[0], b[1], u_nom, view, pred, weights)
    diff = 0.0
    for name in ("u", "u_safe", "delta", "slack", "w"):
        diff = max(diff, _rel(getattr(o_a, name).detach().double(), getattr(o_b, name).detach().double()))
    for name in ("relaxed", "qp_status"):
        if not torch.equal(getattr(o_a, name), getattr(o_b, name)):
            diff = float("inf")
    for x, y in zip(g_a, g_b, strict=True):
        diff = max(diff, _rel(x, y))
    return diff


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / (1.0 + a.abs().max())) if a.numel() else 0.0


def _time(fns: dict[str, Callable[[], object]], min_time: float, min_reps: int = 5) -> dict[str, float]:
    """Seconds per call of each function, timed round-robin: the fastest call (on a machine shared
    with other jobs the minimum is the least noisy estimate of the cost; medians there swung by
    up to 6x between runs)."""
    for f in fns.values():  # warm-up
        f()
    times: dict[str, list[float]] = {k: [] for k in fns}
    t_end = time.perf_counter() + min_time
    while time.perf_counter() < t_end or min(len(v) for v in times.values()) < min_reps:
        for k, f in fns.items():
            t = time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t)
    return {k: min(v) for k, v in times.items()}


Sampler = Callable[[int], tuple[torch.Tensor, CAVView, Prediction]]


def mappo_inputs(seed: int = 0) -> tuple[CBFLayer, Sampler, PlatoonConfig]:
    """The M5 trainer's layer and a sampler of ``B`` (u_RL, view, prediction) triples drawn from
    one of its rollouts (after one update), i.e. what a PPO minibatch hands the layer."""
    from safeplatoon.config import build_config
    from safeplatoon.marl.mappo import MAPPOTrainer, reproducible

    cfg = build_config({"mappo": {"tensorboard": False, "threads": torch.get_num_threads()}})
    mc = cfg.mappo
    with reproducible(mc.threads), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = MAPPOTrainer(cfg, mc, get_method("m5"), seed)
        tr.iterate()
        buf, _ = tr.collect()
    d = buf.flat()
    layer = tr.head.layer
    assert isinstance(layer, CBFLayer)

    def sample(B: int) -> tuple[torch.Tensor, CAVView, Prediction]:
        idx = torch.randint(d["obs"].shape[0], (B,), generator=torch.Generator().manual_seed(B))
        with torch.no_grad():
            u_rl = tr.actor(d["obs"][idx].to(tr.actor.log_std.dtype)).to(d["view_s"].dtype)
        view = CAVView(layer.layout, d["view_s"][idx], d["view_v"][idx], d["view_v_prev"][idx],
                       d["view_a_last"][idx], 0, cfg.platoon.dt)
        return u_rl, view, Prediction(d["pred_a_hat"][idx], d["pred_bound"][idx])

    return layer, sample, cfg.platoon


def baseline_layer(base: ModuleType, layer: CBFLayer, platoon: PlatoonConfig) -> Any:
    """Today's ``CBFLayer`` (package ``base``) for the same platoon, safety section and gains."""
    bcfg = baseline_module(base, "config")
    bsafety = baseline_module(base, "safety")
    fields = bsafety.SafetyConfig.model_fields
    sc = bsafety.SafetyConfig(**{k: v for k, v in layer.cfg.model_dump().items() if k in fields})
    old = bsafety.CBFLayer(bcfg.PlatoonConfig(**platoon.model_dump()), sc)
    sync_gains(old, layer)
    return old


def sync_gains(old: Any, layer: CBFLayer) -> None:
    with torch.no_grad():
        old.gamma_cav_raw.copy_(layer.gamma_cav_raw)
        old.gamma_hdv_raw.copy_(layer.gamma_hdv_raw)


IMPLS = ("legacy", "today", "new")


def measure(layer: CBFLayer, old: Any | None, inputs: tuple[torch.Tensor, CAVView, Prediction],
            min_time: float) -> dict[str, float]:
    u_nom, view, pred = inputs
    weights = torch.randn(u_nom.shape, generator=torch.Generator().manual_seed(1), dtype=u_nom.dtype)
    impls: dict[str, tuple[Forward, Any]] = {"legacy": (legacy_forward, layer), "new": (new_forward, layer)}
    if old is not None:
        impls["today"] = (new_forward, old)

    def grad(f: Forward, lay: Any) -> Callable[[], object]:
        return lambda: _fwd_bwd(f, lay, u_nom, view, pred, weights)

    def nograd(f: Forward, lay: Any) -> Callable[[], object]:
        def run() -> object:
            with torch.no_grad():
                return f(lay, u_nom, view, pred)
        return run

    fns: dict[str, Callable[[], object]] = {}
    for name, (f, lay) in impls.items():
        fns[f"{name} fwd+bwd"] = grad(f, lay)
        fns[f"{name} no_grad"] = nograd(f, lay)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        res = _time(fns, min_time)
        res["diff legacy"] = max_difference(impls["legacy"], impls["new"], u_nom, view, pred)
        if old is not None:
            res["diff today"] = max_difference(impls["today"], impls["new"], u_nom, view, pred)
        with torch.no_grad():
            out = legacy_forward(layer, u_nom, view, pred)
    res["hard"] = float((out.w.detach() != 0).any(dim=2).double().mean()) if u_nom.numel() else 0.0
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", default="16,512,10000", help="comma-separated environment counts B")
    ap.add_argument("--states", default="random,mappo",
                    help="random: uniform random states (most QPs active); mappo: inputs taken from an "
                         "M5 training rollout (most QPs inactive)")
    ap.add_argument("--mode", default="coop-cp", choices=["noncoop", "coop", "coop-cp"],
                    help="layer mode for --states random (mappo: M5's coop-cp)")
    ap.add_argument("--min-time", type=float, default=2.0, help="seconds of timing per batch size")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    ap.add_argument("--baseline", default=DEFAULT_REF,
                    help="git revision whose layer is 'today' ('none': time new and legacy only)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    base = None if args.baseline == "none" else load_baseline(args.baseline)
    print(f"torch threads {torch.get_num_threads()}, numba threads {numba.get_num_threads()}, "
          f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}; today = git {args.baseline}; fastest of "
          "the round-robin calls; t/n = today / new, l/n = legacy / new (> 1: new faster); hard = share "
          "of QPs with w != 0; diff = max relative |new - x| over outputs and gradients")
    for states in args.states.split(","):
        if states == "random":
            pc = PlatoonConfig()
            layer = CBFLayer(pc, SafetyConfig(mode=args.mode))
            sample = lambda B, layer=layer: random_inputs(layer, B, seed=B)  # noqa: E731
        elif states == "mappo":
            layer, sample, pc = mappo_inputs()
        else:
            raise SystemExit(f"--states: unknown {states!r}")
        old = None if base is None else baseline_layer(base, layer, pc)
        st = layer.structure
        print(f"\n{states} states, mode {layer.mode}: m = {st.m} QPs per env, nz = {st.nz}, nc = {st.nc}")
        print("      |            fwd+bwd (ms)            |            no_grad (ms)            |")
        print("    B |  legacy   today     new   t/n   l/n |  legacy   today     new   t/n   l/n "
              "| hard | diff legacy, today")
        for B in (int(b) for b in args.batches.split(",")):
            inputs = sample(B)  # (random: sets the gains of ``layer``)
            if old is not None:
                sync_gains(old, layer)
            r = measure(layer, old, inputs, args.min_time)
            cols = []
            for case in ("fwd+bwd", "no_grad"):
                t = {k: r.get(f"{k} {case}", math.nan) for k in IMPLS}
                cols.append(f"{t['legacy'] * 1e3:7.2f} {t['today'] * 1e3:7.2f} {t['new'] * 1e3:7.2f} "
                            f"{t['today'] / t['new']:5.2f} {t['legacy'] / t['new']:5.2f}")
            d_today = f"{r['diff today']:.1e}" if "diff today" in r else "-"
            print(f"{B:5d} | {cols[0]} | {cols[1]} | {r['hard']:4.2f} | {r['diff legacy']:.1e}, {d_today}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
