"""The optimised CBFLayer returns what the pre-optimisation implementation returned.

The reference is ``legacy_forward`` of ``benchmarks/safety_layer.py``: a frozen copy of the layer's
``forward`` before the overhead work (commit fa02e84), run on the same layer (structure, gains).
"""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path
from types import ModuleType

import pytest
import torch

from safeplatoon.config import PlatoonConfig
from safeplatoon.prediction import Prediction
from safeplatoon.safety import CBFLayer, SafetyConfig
from safeplatoon.view import CAVView

LAYOUTS = [
    {},  # paper: n = 7, CAVs {2, 4}, whole-platoon range
    {"n": 9, "cavs": [2, 4, 5, 8], "comm_ahead": 2, "comm_behind": 3},
    {"n": 5, "cavs": [3]},
    {"n": 8, "cavs": [1, 5], "comm_ahead": 1, "comm_behind": 2},
]
TOL = 1e-12


@pytest.fixture(scope="module")
def bench(request: pytest.FixtureRequest) -> ModuleType:
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "safety_layer.py"
    spec = importlib.util.spec_from_file_location("safety_layer_bench", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    request.addfinalizer(lambda: sys.modules.pop(spec.name, None))
    spec.loader.exec_module(mod)
    return mod


def _close(a: torch.Tensor, b: torch.Tensor) -> bool:
    a, b = a.detach().double(), b.detach().double()
    if a.shape != b.shape:
        return False
    if a.numel() == 0:
        return True
    return float((a - b).abs().max()) <= TOL * (1.0 + float(b.abs().max()))


def _compare(bench: ModuleType, layer: CBFLayer, u_nom: torch.Tensor, view: CAVView,
             pred: Prediction, e_con: torch.Tensor | None = None) -> None:
    """Every output field and the gradients of a random linear loss, old vs new."""
    weights = torch.randn(u_nom.shape, generator=torch.Generator().manual_seed(3), dtype=u_nom.dtype)
    res = []
    for fwd in (bench.legacy_forward, bench.new_forward):
        u = u_nom.detach().clone().requires_grad_(True)
        out = fwd(layer, u, view, pred, e_con)
        params = (u, layer.gamma_cav_raw, layer.gamma_hdv_raw)
        grads = torch.autograd.grad((out.u * weights).sum(), params, allow_unused=True)
        grads = tuple(torch.zeros_like(p) if g is None else g for p, g in zip(params, grads, strict=True))
        res.append((out, grads))
    (old, g_old), (new, g_new) = res
    for name in ("u", "u_safe", "delta", "slack", "w"):
        assert _close(getattr(new, name), getattr(old, name)), name
        assert getattr(new, name).dtype == getattr(old, name).dtype, name
    assert torch.equal(new.relaxed, old.relaxed)
    assert torch.equal(new.qp_status, old.qp_status)
    for i, (a, b) in enumerate(zip(g_new, g_old, strict=True)):
        assert _close(a, b), f"gradient {i}"
    with torch.no_grad():  # the rollout path (no graph) gives the same numbers as well
        ng = bench.new_forward(layer, u_nom, view, pred, e_con)
    for name in ("u", "u_safe", "delta", "slack", "w"):
        assert _close(getattr(ng, name), getattr(old, name)), name


@pytest.mark.parametrize("pckw", LAYOUTS)
@pytest.mark.parametrize("mode", ["noncoop", "coop", "coop-cp"])
@pytest.mark.parametrize("relaxation", ["exact", "penalty"])
def test_same_results_as_the_frozen_implementation(
    bench: ModuleType, pckw: dict, mode: str, relaxation: str
) -> None:
    sc = SafetyConfig(mode=mode, relaxation=relaxation, k_rule="scale")
    layer = CBFLayer(PlatoonConfig(**pckw), sc)
    for B, seed in ((1, 0), (7, 1), (300, 2)):  # B = 300: the einsums take the BLAS path
        u_nom, view, pred = bench.random_inputs(layer, B, seed)
        _compare(bench, layer, u_nom, view, pred)


def test_same_results_printed_sign_float32_inputs_and_e_con(bench: ModuleType) -> None:
    layer = CBFLayer(PlatoonConfig(), SafetyConfig(mode="coop", printed_sign=True))
    u_nom, view, pred = bench.random_inputs(layer, 40, 5)
    _compare(bench, layer, u_nom, view, pred)
    u32, v32, p32 = bench.random_inputs(layer, 40, 6, dtype=torch.float32)
    _compare(bench, layer, u32, v32, p32)
    lay_cp = CBFLayer(PlatoonConfig(), SafetyConfig(mode="coop-cp"))
    u_nom, view, pred = bench.random_inputs(lay_cp, 40, 7)
    e = 0.3 * torch.rand(40, lay_cp.layout.m, lay_cp.structure.NH, generator=torch.Generator().manual_seed(0),
                         dtype=torch.float64)
    _compare(bench, lay_cp, u_nom, view, pred, e_con=e)


def test_same_results_on_an_empty_batch(bench: ModuleType) -> None:
    layer = CBFLayer(PlatoonConfig(), SafetyConfig(mode="coop-cp"))
    u_nom, view, pred = bench.random_inputs(layer, 3, 0)
    empty = CAVView(view.layout, view.s[:0], view.v[:0], view.v_prev[:0], view.a_last[:0], 0, 0.1)
    out = layer(u_nom[:0], empty, Prediction(pred.a_hat[:0], pred.bound[:0]))
    old = bench.legacy_forward(layer, u_nom[:0], empty, Prediction(pred.a_hat[:0], pred.bound[:0]))
    assert out.u.shape == old.u.shape == (0, 2) and out.w.shape == old.w.shape


@pytest.mark.parametrize(
    "where", ["u_nom", "view.s", "view.v", "view.v_prev", "pred.a_hat", "pred.bound"]
)
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_every_non_finite_input_is_refused(bench: ModuleType, where: str, value: float) -> None:
    """The fused check misses nothing: any NaN / inf anywhere in any input (padded slots too)."""
    layer = CBFLayer(PlatoonConfig(comm_ahead=1, comm_behind=2), SafetyConfig(mode="coop-cp"))
    u_nom, view, pred = bench.random_inputs(layer, 4, 0)
    t = {"u_nom": u_nom, "view.s": view.s, "view.v": view.v, "view.v_prev": view.v_prev,
         "pred.a_hat": pred.a_hat, "pred.bound": pred.bound}
    for flat in (0, t[where].numel() - 1):  # first and last element (a padded slot for views)
        bad = {k: x.clone() for k, x in t.items()}
        bad[where].view(-1)[flat] = value
        v = CAVView(view.layout, bad["view.s"], bad["view.v"], bad["view.v_prev"], view.a_last, 0, 0.1)
        p = Prediction(bad["pred.a_hat"], bad["pred.bound"])
        with pytest.raises(ValueError, match=rf"{where.replace('.', '[.]')} contains NaN or inf"):
            layer(bad["u_nom"], v, p)


def test_negative_bound_bad_e_con_and_overflow(bench: ModuleType) -> None:
    layer = CBFLayer(PlatoonConfig(), SafetyConfig(mode="coop-cp"))
    u_nom, view, pred = bench.random_inputs(layer, 4, 0)
    b = pred.bound.clone()
    b[2, 1] = -1e-300
    with pytest.raises(ValueError, match=r"pred\.bound must be >= 0"):
        layer(u_nom, view, Prediction(pred.a_hat, b))
    NH = layer.structure.NH
    e = torch.zeros(4, 2, NH, dtype=torch.float64)
    e[3, 1, 0] = math.nan
    with pytest.raises(ValueError, match="e_con must be finite"):
        layer(u_nom, view, pred, e_con=e)
    with pytest.raises(ValueError, match="e_con must be finite"):
        layer(u_nom, view, pred, e_con=torch.zeros(4, 2, NH + 1, dtype=torch.float64))
    # huge but finite inputs whose sum overflows are not refused (the fused check re-checks)
    big = view.s.clone()
    big[:, :, :] = 1e308
    v = CAVView(view.layout, big, view.v, view.v_prev, view.a_last, 0, 0.1)
    out = layer(u_nom, v, pred)
    old = bench.legacy_forward(layer, u_nom, v, pred)
    assert torch.equal(out.u, old.u)
    with pytest.raises(ValueError, match=r"shape of view\.s"):
        layer(u_nom, CAVView(view.layout, view.s, view.v[:, :, :-1], view.v_prev, view.a_last, 0, 0.1), pred)


def test_benchmark_script_runs(bench: ModuleType, capsys: pytest.CaptureFixture[str]) -> None:
    assert bench.main(["--batches", "3", "--min-time", "0.01"]) == 0
    out = capsys.readouterr().out
    assert "new fwd+bwd" in out and "x |" in out
