"""A CAV barrier plugs into the layer through :class:`CAVRows` alone (no change to the QP assembly).

Three barriers that are not the paper's object check the plumbing independently:

* the paper's rows with ``L_g h_j`` handed over as a tensor: the per-QP ``G`` path must give the
  paper's numbers to the last bit (``G`` holds ``-L_g h_j = tau`` exactly);
* the paper's rows scaled by ``c_j > 0`` per batch element: the same constraint set, so the same
  ``u``; the closed-form relaxation scales by ``c_j``;
* random negative ``L_g h_j`` per element: the exact relaxation against its closed form
  ``delta_j = max(0, -(L_f h_j + L_g h_j a_min + gamma_j h_j))`` derived independently here, and the
  relaxed CAV row holds at the solution.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from types import SimpleNamespace

import pytest
import torch
from torch import Tensor

from reference_layer import random_inputs
from safeplatoon.config import PlatoonConfig
from safeplatoon.safety import CAVRows, CBFLayer, SafetyConfig
from safeplatoon.safety.cbf import h, lf_h
from safeplatoon.safety.layer import cav_barrier

D = torch.float64
LAYOUTS = [{}, {"n": 9, "cavs": [2, 4, 5, 8], "comm_ahead": 2, "comm_behind": 3}]


@dataclass(frozen=True)
class TensorLg:
    """The paper's barrier, ``L_g h_j = -tau`` as a tensor."""

    tau: float
    name: str = "tensor-lg"

    def __call__(self, s: Tensor, v: Tensor, v_prev: Tensor) -> CAVRows:
        return CAVRows(s - self.tau * v, v_prev - v, torch.full_like(s, -self.tau))


@dataclass(frozen=True)
class Scaled:
    """The paper's rows times ``c = 1 + v / 10 > 0`` (state dependent, so per batch element)."""

    tau: float
    name: str = "scaled"

    def __call__(self, s: Tensor, v: Tensor, v_prev: Tensor) -> CAVRows:
        c = 1.0 + v / 10.0
        return CAVRows(c * h(s, v, self.tau), c * lf_h(v_prev, v), -c * self.tau)


@dataclass(frozen=True)
class RandomLg:
    """The paper's ``h`` and ``L_f h`` with ``L_g h_j`` in ``[-2, -0.05]`` from the state."""

    tau: float
    name: str = "random-lg"

    def __call__(self, s: Tensor, v: Tensor, v_prev: Tensor) -> CAVRows:
        frac = torch.remainder(17.0 * s + 3.0 * v, 1.0)
        return CAVRows(h(s, v, self.tau), lf_h(v_prev, v), -0.05 - 1.95 * frac)



def _layers(pckw: dict, barrier_cls: type, **sc: object) -> tuple[CBFLayer, CBFLayer]:
    pc = PlatoonConfig(**pckw)
    cfg = SafetyConfig(mode="coop-cp", k_rule="scale", **sc)
    paper, other = CBFLayer(pc, cfg), CBFLayer(pc, cfg, barrier=barrier_cls(float(pc.tau)))
    return paper, other


def _run(layer: CBFLayer, u: Tensor, *args: object, grad: bool) -> tuple[object, tuple[Tensor, ...]]:
    u = u.detach().clone().requires_grad_(grad)
    with contextlib.nullcontext() if grad else torch.no_grad():
        out = layer(u, *args)
    if not grad:
        return out, ()
    w = torch.randn(u.shape, generator=torch.Generator().manual_seed(3), dtype=D)
    g = torch.autograd.grad((out.u * w).sum(), (u, layer.gamma_cav_raw, layer.gamma_hdv_raw))
    return out, g


@pytest.mark.parametrize("pckw", LAYOUTS)
@pytest.mark.parametrize("relaxation", ["exact", "penalty"])
@pytest.mark.parametrize("grad", [False, True])
def test_tensor_lg_barrier_gives_the_papers_numbers_exactly(path: str, pckw: dict, relaxation: str,
                                                           grad: bool) -> None:
    paper, other = _layers(pckw, TensorLg, relaxation=relaxation)
    u, view, pred = random_inputs(paper, 60, seed=1)
    other.load_state_dict(paper.state_dict())
    assert not other._paper_rows
    (a, ga), (b, gb) = _run(paper, u, view, pred, grad=grad), _run(other, u, view, pred, grad=grad)
    for name in ("u", "w", "delta", "slack", "qp_status", "relaxed"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert bool(a.relaxed.any()) and bool((a.w != 0).any())  # relaxed and active QPs are in the batch
    for x, y in zip(ga, gb, strict=True):
        assert torch.equal(x, y)


@pytest.mark.parametrize("pckw", LAYOUTS)
def test_scaled_barrier_same_constraints_same_solution(path: str, pckw: dict) -> None:
    paper, other = _layers(pckw, Scaled)
    u, view, pred = random_inputs(paper, 60, seed=2)
    other.load_state_dict(paper.state_dict())
    with torch.no_grad():
        a, b = paper(u, view, pred), other(u, view, pred)
    assert torch.allclose(a.u, b.u, atol=1e-9, rtol=0)
    # delta_j scales with c_j: compare the per-CAV closed forms
    Ta, Tb = paper.cbf_terms(u, view, pred), other.cbf_terms(u, view, pred)
    g = paper.gamma_cav[paper._cav_id]
    c = 1.0 + view.v.gather(2, paper._cav_slot.expand(60, -1, -1)) / 10.0
    da = (-(Ta.dh - Ta.lg * Ta.u_hat + Ta.lg * paper.a_min + g * Ta.h)).clamp_min(0) * paper._cav_okf
    db = (-(Tb.dh - Tb.lg * Tb.u_hat + Tb.lg * paper.a_min + g * Tb.h)).clamp_min(0) * paper._cav_okf
    assert torch.allclose(db, c * da, atol=1e-9, rtol=1e-12)
    assert torch.allclose(b.delta, db.amax(2), atol=1e-12, rtol=1e-12)


@pytest.mark.parametrize("pckw", LAYOUTS)
def test_exact_relaxation_for_general_negative_lg(path: str, pckw: dict) -> None:
    _, layer = _layers(pckw, RandomLg)
    u, view, pred = random_inputs(layer, 80, seed=3)
    with torch.no_grad():
        out = layer(u, view, pred)
        T = layer.cbf_terms(u, view, pred)
    st = layer.structure
    B, m = u.shape
    ok = st.cav_ok.expand(B, m, -1)
    # independent closed form, from the rows themselves: L_f h_j = dh - L_g h_j u_hat
    lf = T.dh - T.lg * T.u_hat
    g = layer.gamma_cav.detach()[st.cav_id]
    delta = torch.where(ok, (-(lf + T.lg * layer.a_min + g * T.h)).clamp_min(0.0), 0.0)
    assert torch.allclose(out.delta, delta.amax(2), atol=1e-12, rtol=1e-12)
    assert bool((out.delta > 0).any()) and bool((out.delta == 0).any())
    # at the solution every CAV row holds with its own delta_j; a relaxed CAV brakes fully
    u_all = T.u_hat + out.w[..., : st.NC]
    row = lf + T.lg * u_all + g * T.h + delta
    assert bool((row[ok] >= -1e-9).all())
    assert bool((u_all[ok & (delta > 1e-9)] - layer.a_min).abs().max() < 1e-9)
    assert bool((out.qp_status == 0).all())


def test_bad_barriers_are_refused() -> None:
    pc = PlatoonConfig()

    @dataclass(frozen=True)
    class Positive:
        name: str = "positive"

        def __call__(self, s: Tensor, v: Tensor, v_prev: Tensor) -> CAVRows:
            return CAVRows(s, v_prev - v, 0.1)

    @dataclass(frozen=True)
    class NaNRows:
        name: str = "nan"

        def __call__(self, s: Tensor, v: Tensor, v_prev: Tensor) -> CAVRows:
            return CAVRows(s / 0.0 * 0.0, v_prev - v, -1.0)

    for cls, msg in ((Positive, "L_g h_j >= 0"), (NaNRows, "NaN or inf rows")):
        layer = CBFLayer(pc, SafetyConfig(mode="coop"), barrier=cls())
        u, view, pred = random_inputs(layer, 4, seed=0)
        with pytest.raises(ValueError, match=msg):
            layer(u, view, pred)
    with pytest.raises(ValueError, match=r"field 'safety.cav_barrier'.*allowed: paper"):
        cav_barrier(pc, SimpleNamespace(cav_barrier="nope"))  # type: ignore[arg-type]
    assert cav_barrier(pc, SafetyConfig(mode="coop")).name == "paper"


def test_fused_kernels_are_keyed_on_the_maths_source() -> None:
    """numba keys a cached kernel on its own code and closure values only: the kernels that inline
    the maths of safety/cbf.py and metrics.py close over a hash of those sources, so editing the
    maths recompiles them (a stale cache would silently keep the old formulas)."""
    import hashlib
    from pathlib import Path

    from safeplatoon.loop import metrics
    from safeplatoon.safety import cbf, fused

    src = Path(cbf.__file__).read_bytes() + Path(metrics.__file__).read_bytes()
    stamp = int(hashlib.sha256(src).hexdigest()[:15], 16)
    for kernel in (fused.cav_terms, fused.cav_terms_given, fused.hdv_rows):
        cells = [c.cell_contents for c in kernel.py_func.__closure__ or ()]
        assert stamp in cells, kernel
