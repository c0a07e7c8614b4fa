"""The optimised CBFLayer returns what the pre-optimisation implementation returned.

The reference is ``legacy_forward`` of ``tests/reference_layer.py``: a frozen copy of the layer's
``forward`` before the overhead work (commit fa02e84) with its own copy of the CBF maths, run on
the same layer (structure, gains).
Both of the layer's paths are held to it -- the fused one (numba kernels; float64 CPU, gradients
w.r.t. ``u_nom`` and the gains only: rollouts and PPO updates) and the tensor one (everything
else) -- to the last bit (``TOL = 0``: values compare equal, gradients included; training and
evaluation then reproduce earlier runs exactly).
"""

from __future__ import annotations

import contextlib
import importlib.util
import math
import sys
from pathlib import Path

import pytest
import torch

from reference_layer import legacy_forward, random_inputs
from safeplatoon.config import PlatoonConfig
from safeplatoon.loop.prediction import Prediction
from safeplatoon.loop.view import CAVView
from safeplatoon.safety import CBFLayer, SafetyConfig, SafetyOutput

LAYOUTS = [
    {},  # paper: n = 7, CAVs {2, 4}, whole-platoon range
    {"n": 9, "cavs": [2, 4, 5, 8], "comm_ahead": 2, "comm_behind": 3},
    {"n": 5, "cavs": [3]},
    {"n": 8, "cavs": [1, 5], "comm_ahead": 1, "comm_behind": 2},
]
TOL = 0.0  # |new - old| <= TOL (1 + max |old|); the brief allowed 1e-12



def _run(path: str, layer: CBFLayer, *args: object, **kw: object) -> object:
    """``layer(*args)``, without gradients for the fused path's kernel-only branch."""
    with torch.no_grad() if path == "fused" else contextlib.nullcontext():
        return layer(*args, **kw)


def new_forward(layer: CBFLayer, u_nom: torch.Tensor, view: CAVView, pred: Prediction,
                e_con: torch.Tensor | None = None) -> SafetyOutput:
    return layer(u_nom, view, pred, e_con)


def _close(a: torch.Tensor, b: torch.Tensor) -> bool:
    a, b = a.detach().double(), b.detach().double()
    if a.shape != b.shape:
        return False
    if a.numel() == 0:
        return True
    return float((a - b).abs().max()) <= TOL * (1.0 + float(b.abs().max()))


def _compare(layer: CBFLayer, u_nom: torch.Tensor, view: CAVView,
             pred: Prediction, e_con: torch.Tensor | None = None) -> None:
    """Every output field and the gradients of a random linear loss, old vs new."""
    weights = torch.randn(u_nom.shape, generator=torch.Generator().manual_seed(3), dtype=u_nom.dtype)
    res = []
    for fwd in (legacy_forward, new_forward):
        u = u_nom.detach().clone().requires_grad_(True)
        out = fwd(layer, u, view, pred, e_con)
        params = (u, layer.gamma_cav_raw, layer.gamma_hdv_raw)
        grads = torch.autograd.grad((out.u * weights).sum(), params, allow_unused=True)
        res.append((out, grads))
    (old, g_old), (new, g_new) = res
    for name in ("u", "u_safe", "delta", "slack", "w"):
        assert _close(getattr(new, name), getattr(old, name)), name
        assert getattr(new, name).dtype == getattr(old, name).dtype, name
    assert torch.equal(new.relaxed, old.relaxed)
    assert torch.equal(new.qp_status, old.qp_status)
    for i, (a, b) in enumerate(zip(g_new, g_old, strict=True)):
        assert (a is None) == (b is None), f"gradient {i}"  # a zero gradient stays a tensor
        assert a is None or _close(a, b), f"gradient {i}"
    with torch.no_grad():  # the rollout path (no graph) gives the same numbers as well
        ng = new_forward(layer, u_nom, view, pred, e_con)
    for name in ("u", "u_safe", "delta", "slack", "w"):
        assert _close(getattr(ng, name), getattr(old, name)), name


@pytest.mark.parametrize("pckw", LAYOUTS)
@pytest.mark.parametrize("mode", ["noncoop", "coop", "coop-cp"])
@pytest.mark.parametrize("relaxation", ["exact", "penalty"])
def test_same_results_as_the_frozen_implementation(
    path: str, pckw: dict, mode: str, relaxation: str
) -> None:
    sc = SafetyConfig(mode=mode, relaxation=relaxation, k_rule="scale")
    layer = CBFLayer(PlatoonConfig(**pckw), sc)
    for B, seed in ((1, 0), (7, 1), (300, 2)):  # B = 300: the einsums take the BLAS path
        u_nom, view, pred = random_inputs(layer, B, seed)
        _compare(layer, u_nom, view, pred)


def test_same_results_printed_sign_float32_inputs_and_e_con(path: str) -> None:
    layer = CBFLayer(PlatoonConfig(), SafetyConfig(mode="coop", printed_sign=True))
    u_nom, view, pred = random_inputs(layer, 40, 5)
    _compare(layer, u_nom, view, pred)
    u32, v32, p32 = random_inputs(layer, 40, 6, dtype=torch.float32)
    _compare(layer, u32, v32, p32)
    lay_cp = CBFLayer(PlatoonConfig(), SafetyConfig(mode="coop-cp"))
    u_nom, view, pred = random_inputs(lay_cp, 40, 7)
    e = 0.3 * torch.rand(40, lay_cp.layout.m, lay_cp.structure.NH, generator=torch.Generator().manual_seed(0),
                         dtype=torch.float64)
    _compare(lay_cp, u_nom, view, pred, e_con=e)


def test_same_results_on_an_empty_batch(path: str) -> None:
    layer = CBFLayer(PlatoonConfig(), SafetyConfig(mode="coop-cp"))
    u_nom, view, pred = random_inputs(layer, 3, 0)
    empty = CAVView(view.layout, view.s[:0], view.v[:0], view.v_prev[:0], view.a_last[:0], 0, 0.1)
    out = _run(path, layer, u_nom[:0], empty, Prediction(pred.a_hat[:0], pred.bound[:0]))
    old = legacy_forward(layer, u_nom[:0], empty, Prediction(pred.a_hat[:0], pred.bound[:0]))
    assert out.u.shape == old.u.shape == (0, 2) and out.w.shape == old.w.shape


@pytest.mark.parametrize(
    "where", ["u_nom", "view.s", "view.v", "view.v_prev", "pred.a_hat", "pred.bound"]
)
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_every_non_finite_input_is_refused(path: str, where: str, value: float) -> None:
    """The fused check misses nothing: any NaN / inf anywhere in any input (padded slots too)."""
    layer = CBFLayer(PlatoonConfig(comm_ahead=1, comm_behind=2), SafetyConfig(mode="coop-cp"))
    u_nom, view, pred = random_inputs(layer, 4, 0)
    t = {"u_nom": u_nom, "view.s": view.s, "view.v": view.v, "view.v_prev": view.v_prev,
         "pred.a_hat": pred.a_hat, "pred.bound": pred.bound}
    for flat in (0, t[where].numel() - 1):  # first and last element (a padded slot for views)
        bad = {k: x.clone() for k, x in t.items()}
        bad[where].view(-1)[flat] = value
        v = CAVView(view.layout, bad["view.s"], bad["view.v"], bad["view.v_prev"], view.a_last, 0, 0.1)
        p = Prediction(bad["pred.a_hat"], bad["pred.bound"])
        with pytest.raises(ValueError, match=rf"{where.replace('.', '[.]')} contains NaN or inf"):
            _run(path, layer, bad["u_nom"], v, p)


def test_negative_bound_bad_e_con_and_overflow(path: str) -> None:
    layer = CBFLayer(PlatoonConfig(), SafetyConfig(mode="coop-cp"))
    u_nom, view, pred = random_inputs(layer, 4, 0)
    b = pred.bound.clone()
    b[2, 1] = -1e-300
    with pytest.raises(ValueError, match=r"pred\.bound must be >= 0"):
        _run(path, layer, u_nom, view, Prediction(pred.a_hat, b))
    NH = layer.structure.NH
    e = torch.zeros(4, 2, NH, dtype=torch.float64)
    e[3, 1, 0] = math.nan
    with pytest.raises(ValueError, match="e_con must be finite"):
        _run(path, layer, u_nom, view, pred, e_con=e)
    with pytest.raises(ValueError, match="e_con must be finite"):
        _run(path, layer, u_nom, view, pred, e_con=torch.zeros(4, 2, NH + 1, dtype=torch.float64))
    # huge but finite inputs whose sum overflows are not refused (the fused check re-checks)
    big = view.s.clone()
    big[:, :, :] = 1e308
    v = CAVView(view.layout, big, view.v, view.v_prev, view.a_last, 0, 0.1)
    out = _run(path, layer, u_nom, v, pred)
    old = legacy_forward(layer, u_nom, v, pred)
    assert torch.equal(out.u, old.u)
    with pytest.raises(ValueError, match=r"shape of view\.s"):
        _run(path, layer, u_nom, CAVView(view.layout, view.s, view.v[:, :, :-1], view.v_prev, view.a_last, 0,
                                         0.1), pred)


def test_gradients_through_w_and_u_safe(path: str) -> None:
    """Every differentiable output (``u``, ``u_safe``, ``w``) back-propagates as before."""
    layer = CBFLayer(PlatoonConfig(), SafetyConfig(mode="coop-cp", relaxation="penalty"))
    u_nom, view, pred = random_inputs(layer, 30, 4)
    gen = torch.Generator().manual_seed(5)
    a = torch.randn(30, 2, generator=gen, dtype=torch.float64)
    c = torch.randn(30, 2, layer.structure.nz, generator=gen, dtype=torch.float64)
    grads = []
    for fwd in (legacy_forward, new_forward):
        u = u_nom.clone().requires_grad_(True)
        out = fwd(layer, u, view, pred)
        loss = (out.u_safe * a).sum() + (out.w * c).sum()
        grads.append(torch.autograd.grad(loss, (u, layer.gamma_cav_raw, layer.gamma_hdv_raw)))
    for g_old, g_new in zip(*grads, strict=True):
        assert _close(g_new, g_old)


def test_no_hard_qp(path: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Far from every constraint all QPs are solved by w = 0: no solver call without gradients;
    with them the gains still get (zero) gradients, not None, as before."""
    layer = CBFLayer(PlatoonConfig(), SafetyConfig(mode="coop-cp"))
    u_nom, view, pred = random_inputs(layer, 5, 0)
    s = torch.full_like(view.s, 40.0) * view.layout.mask
    v = torch.full_like(view.v, 10.0) * view.layout.mask
    view = CAVView(view.layout, s, v, v.clone(), view.a_last, 0, 0.1)
    pred = Prediction(torch.zeros_like(pred.a_hat), torch.zeros_like(pred.bound))
    u_nom = torch.zeros_like(u_nom)
    old = legacy_forward(layer, u_nom, view, pred)
    assert bool((old.w == 0).all())
    import safeplatoon.safety.layer as layer_mod

    calls: list[int] = []
    real = layer_mod.solve_qp

    def spy(Q: torch.Tensor, p: torch.Tensor, G: torch.Tensor, h: torch.Tensor, **kw: object) -> object:
        calls.append(h.shape[0])
        return real(Q, p, G, h, **kw)

    monkeypatch.setattr(layer_mod, "solve_qp", spy)
    with torch.no_grad():
        new = layer(u_nom, view, pred)
    assert calls == []
    for name in ("u", "u_safe", "w", "delta", "slack", "relaxed", "qp_status"):
        assert torch.equal(getattr(new, name), getattr(old, name)), name
    _compare(layer, u_nom, view, pred)


def test_gradients_to_views_predictions_and_e_con() -> None:
    """Inputs that require grad take the tensor path: their gradients are those of before."""
    layer = CBFLayer(PlatoonConfig(), SafetyConfig(mode="coop-cp"))
    u_nom, view, pred = random_inputs(layer, 20, 8)
    e = 0.2 * torch.rand(20, 2, layer.structure.NH, generator=torch.Generator().manual_seed(1),
                         dtype=torch.float64)
    grads = []
    for fwd in (legacy_forward, new_forward):
        s, a_hat, b = (t.clone().requires_grad_(True) for t in (view.s, pred.a_hat, pred.bound))
        v = CAVView(view.layout, s, view.v, view.v_prev, view.a_last, 0, 0.1)
        out = fwd(layer, u_nom, v, Prediction(a_hat, b))
        ee = e.clone().requires_grad_(True)
        out2 = fwd(layer, u_nom, view, pred, ee)
        loss = out.u.sum() + (out2.u ** 2).sum()
        grads.append(torch.autograd.grad(loss, (s, a_hat, b, ee), allow_unused=True))
    for g_old, g_new in zip(*grads, strict=True):
        assert (g_old is None) == (g_new is None)
        if g_old is not None:
            assert _close(g_new, g_old)


def test_benchmark_script_runs(capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    """The benchmark runs (without the git baseline, which would compile a second package)."""
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "safety_layer.py"
    spec = importlib.util.spec_from_file_location("safety_layer_bench", path)
    assert spec is not None and spec.loader is not None
    bench = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, bench)
    spec.loader.exec_module(bench)
    argv = ["--batches", "3", "--states", "random", "--min-time", "0.01", "--baseline", "none"]
    assert bench.main(argv) == 0
    out = capsys.readouterr().out
    assert "fwd+bwd" in out and "torch threads 1" in out
    row = next(line for line in out.splitlines() if line.strip().startswith("3 |"))
    assert row.rstrip().endswith("0.0e+00, -")  # bitwise equal to the frozen layer
