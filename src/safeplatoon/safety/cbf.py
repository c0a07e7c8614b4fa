r"""The CBF maths of the safety layer, written once (paper Sec. III-B, III-D; SPEC.md section 6).

Every formula the layer evaluates -- the candidates ``h`` and ``h_suf``, their Lie derivatives
along the dynamics ``ds_i/dt = v_{i-1} - v_i``, ``dv_i/dt = u_i`` (CAV) or ``F_i`` (HDV), the
right-hand sides of the QP rows, the closed-form relaxation and the conformal margin ``E_con`` --
is a function here, and nowhere else.

**Why one definition serves both paths (the design choice).** The layer has a tensor path (any
dtype / device, differentiable in every input, built by autograd) and a fused path (numba kernels
for the float64 CPU calls of rollouts, evaluation and PPO updates). Both must give the same numbers
to the last bit, gradients included. The elementwise functions below are plain arithmetic
(``+ - *`` on their arguments, no torch or numpy call), so *the same function object* is called
on tensors by the tensor path and compiled by numba (``njit(inline="always")``) into the kernels
of :mod:`.fused`. An IEEE operation gives the same result whichever engine performs it, so the two
paths agree by construction, and a change here changes both (the kernels' cache is keyed on this
module's source, see :mod:`.fused`). The alternatives were rejected: a hand-written
``torch.autograd.Function`` backward would be a second derivation of the same maths (and a third
copy to keep exact), and the tensor path alone pays the per-operation overhead of some 40 tensor
operations per call, which dominates on the small batches of a rollout. Reductions that are not
elementwise -- the ``K`` sums ``sum_{j in S_i} k_i x_j`` -- are ``torch.bmm`` calls shared by both
paths (BLAS rounding is only reproduced by the same call), and the clamps / maxima are written per
engine.

Formulas (``tau`` time headway, ``k_i`` the gain of ``S_i``, ``s = +1`` [SPEC correction]):

* candidate (paper Sec. III-B): :math:`h_i = s_i - \tau v_i` -- :func:`h`
  (:func:`safeplatoon.loop.metrics.cbf_h`, in the core so that metrics use it too);
* CAV ``j`` (paper Eq. cbf_CAV_expand with the SPEC correction ``gamma (s_j - tau v_j)``):
  :math:`L_f h_j = v_{j-1} - v_j` (:func:`lf_h`), :math:`L_g h_j = -\tau` (:func:`lg_cav`); the
  row :math:`L_f h_j + L_g h_j u_j + \gamma_j h_j \ge 0` comes from a pluggable
  :class:`CAVBarrier` (:class:`PaperBarrier` here) as :class:`CAVRows` ``(h_j, L_f h_j, L_g h_j)``;
* HDV ``i``: :math:`L_f h_i = v_{i-1} - v_i - \tau \hat F_i` (:func:`lf_hdv`), :math:`L_g h_i = 0`;
* reduced-order candidate (paper Eq. cbf_reduced): :math:`h_{i,suf} = h_i - \sum_{j \in S_i} k_i h_j`
  (:func:`h_suf`), :math:`L_f h_{i,suf} = L_f h_i - \sum_j k_i (v_{j-1} - v_j)` (:func:`lf_suf`),
  :math:`L_g h_{i,suf} u = s \tau \sum_j k_i u_j` (:func:`lg_suf_gain`, then :func:`lie`): from
  :math:`-k_i \dot h_j = -k_i (v_{j-1} - v_j) + \tau k_i u_j`; the paper prints
  :math:`s = -1` (``SafetyConfig.printed_sign``, ablation only);
* rows: :math:`\dot h = L_f h + L_g h\,u` (:func:`lie`), right-hand side
  :math:`\dot h + \gamma h` (:func:`cbf_rhs`); HDV rows subtract ``E_con``;
* exact relaxation (``SafetyConfig.relaxation = "exact"``) of the CAV row
  :math:`L_f h_j + L_g h_j (\hat u_j + u_{safe,j}) + \gamma_j h_j + \delta_j \ge 0` with
  :math:`a_{min} \le \hat u_j + u_{safe,j}` and :math:`L_g h_j < 0`: the left side is largest at
  full braking :math:`\hat u_j + u_{safe,j} = a_{min}`, so the smallest feasible relaxation is
  :math:`\delta_j = \max(0, -(L_f h_j + L_g h_j a_{min} + \gamma_j h_j))`. In the QP's
  ``G w <= rhs`` form the row is :math:`-L_g h_j\, u_{safe,j} \le r_j`,
  :math:`r_j = L_f h_j + L_g h_j \hat u_j + \gamma_j h_j`, and
  :math:`\delta_j = \max(0, b_j - r_j)` with :func:`full_braking`
  :math:`b_j = -L_g h_j (a_{min} - \hat u_j)`; the layer uses :math:`\max(r_j, b_j)`. A CAV row
  involves only its own ``u_safe_j`` and box, and HDV rows always have their slack, so this makes
  the whole QP feasible (for any negative :math:`L_g h_j`, per QP or per batch element);
* conformal margin (paper Eq. represent error bound): :func:`e_con`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Protocol, TypeVar

import numpy as np
import torch
from torch import Tensor

from ..loop.metrics import cbf_h as h

_X = TypeVar("_X", Tensor, np.ndarray, float)

__all__ = [
    "CAVBarrier",
    "CAVRows",
    "PaperBarrier",
    "cbf_rhs",
    "e_con",
    "e_con_coef",
    "full_braking",
    "h",
    "h_suf",
    "lf_h",
    "lf_hdv",
    "lf_suf",
    "lg_cav",
    "lg_suf_gain",
    "lie",
]


# ---------------------------------------------------------------------------------------- h, L_f, L_g
def lf_h(v_prev: _X, v: _X) -> _X:
    """``ds_i/dt = v_{i-1} - v_i``: ``L_f h_j`` of a CAV (``dv_j/dt = u_j`` enters ``L_g``), and
    the spacing part of every ``L_f h_i``."""
    return v_prev - v


def lf_hdv(lf: _X, a_hat: _X, tau: float) -> _X:
    """``L_f h_i = v_{i-1} - v_i - tau F_hat_i`` of an HDV from ``lf = lf_h(v_{i-1}, v_i)`` and its
    predicted acceleration ``a_hat = F_hat_i``."""
    return lf - tau * a_hat


def lg_cav(tau: float) -> float:
    """``L_g h_j = -tau`` of the paper's CAV candidate (``dh_j/dt = ... - tau u_j``)."""
    return -tau


def h_suf(h_i: _X, k_h: _X) -> _X:
    """``h_{i,suf} = h_i - sum_{j in S_i} k_i h_j`` (paper Eq. cbf_reduced), ``k_h`` the sum."""
    return h_i - k_h


def lf_suf(lf_i: _X, k_lf: _X) -> _X:
    """``L_f h_{i,suf} = L_f h_i - sum_j k_i (v_{j-1} - v_j)``, ``k_lf`` the sum."""
    return lf_i - k_lf


def lg_suf_gain(tau: float, printed_sign: bool = False) -> float:
    """The factor ``s tau`` of ``L_g h_{i,suf} u = s tau sum_{j in S_i} k_i u_j``: ``s = +1``
    [SPEC correction: ``-k_i dh_j/dt`` contributes ``+ tau k_i u_j``]; ``s = -1`` reproduces the
    paper's printed sign (ablation only)."""
    return (-1.0 if printed_sign else 1.0) * tau


# ---------------------------------------------------------------------------------------- rows
def lie(lf: _X, lg: _X | float, u: _X) -> _X:
    """``dh/dt = L_f h + L_g h u`` along ``u`` (``lg`` a coefficient, scalar or elementwise).

    For ``h_suf``: ``lie(L_f h_suf, lg_suf_gain(tau), sum_j k_i u_j)``."""
    return lf + lg * u


def cbf_rhs(dh: _X, gamma: _X, h_val: _X) -> _X:
    """``dh/dt + gamma h``: the CBF condition ``dh/dt + gamma h >= 0`` with the linear class-K
    function ``alpha(h) = gamma h`` (paper Eqs. cbf_CAV_expand, cbf_HDV); the HDV rows then
    subtract ``E_con`` (Eq. cbf_HDV with the conformal margin)."""
    return dh + gamma * h_val


def full_braking(lg: _X | float, u_hat: _X, a_min: float) -> _X:
    """``-L_g h_j (a_min - u_hat_j)``: the left side ``-L_g h_j u_safe_j`` of a CAV row in the QP's
    ``G w <= rhs`` form at full braking ``u_hat_j + u_safe_j = a_min`` (module doc: exact
    relaxation ``delta_j = max(0, full_braking - rhs)``)."""
    return -lg * (a_min - u_hat)


# ---------------------------------------------------------------------------------------- CAV barrier
class CAVRows(NamedTuple):
    """What a CAV barrier gives the QP, per CAV (any common shape, e.g. ``(B, m, NC)``).

    The row is ``lf + lg u_j + gamma_cav_j h >= 0``, linear in ``u_j``, with ``lg < 0``
    everywhere (required by the exact relaxation, module doc).
    """

    h: Tensor
    """The barrier value ``h_j``."""
    lf: Tensor
    """``L_f h_j``."""
    lg: Tensor | float
    """``L_g h_j`` (< 0): a float when it is one constant, else a tensor of the shape of ``h``."""


class CAVBarrier(Protocol):
    """A CAV barrier: ``rows = barrier(s, v, v_prev)`` elementwise, from the spacing ``s_j``, speed
    ``v_j`` and predecessor speed ``v_{j-1}`` of CAVs (tensors of one shape).

    The layer takes every CAV row of its QPs from it (:class:`CAVRows`); the HDV rows keep the
    paper's ``h_suf`` of the paper's ``h_j`` whatever the CAV barrier.
    """

    name: str

    def __call__(self, s: Tensor, v: Tensor, v_prev: Tensor) -> CAVRows: ...


@dataclass(frozen=True)
class PaperBarrier:
    """The paper's CAV barrier ``h_j = s_j - tau v_j`` (SPEC 6): ``L_f h_j = v_{j-1} - v_j``,
    ``L_g h_j = -tau`` (a constant, so the QP's ``G`` is one matrix for all batches)."""

    tau: float
    name: str = "paper"

    def __call__(self, s: Tensor, v: Tensor, v_prev: Tensor) -> CAVRows:
        return CAVRows(h(s, v, self.tau), lf_h(v_prev, v), lg_cav(self.tau))


# ---------------------------------------------------------------------------------------- E_con
def e_con_coef(c1: Tensor, g: Tensor) -> Tensor:
    """``|c_1|^T 1_{2n} + |c_1|^T |g| 1_m``: the ``C``-independent factor of :func:`e_con`
    (``c1 (..., 2n)``, ``g (2n, m)`` or batched ``(..., 2n, m)`` broadcastable with ``c1[..., :]``)."""
    a1 = c1.abs()
    return a1.sum(dim=-1) + torch.matmul(a1.unsqueeze(-2), g.abs().to(a1.dtype)).squeeze(-2).sum(dim=-1)


def e_con(C: Tensor, c1: Tensor, g: Tensor, constraint_dims: int = 1) -> Tensor:
    """Conformal margin of paper Eq. (represent error bound), batched -- the one definition.

    ``E_con = C |c_1|^T 1_{2n} + C |c_1|^T |g| 1_m`` for every constraint.

    Args:
        C: ``(B, m)`` conformal bound of each CAV's QP (e.g. ``Prediction.bound``).
        c1: ``(..., 2n)`` linear form ``h = c_1^T x + c_2`` of each constraint's candidate on
            ``x = [s_1, v_1, ..., s_n, v_n]`` (any ordering shared with ``g``), e.g. ``(m, NH, 2n)``
            for ``NH`` HDV constraints in each CAV's QP, or batched ``(B, m, NH, 2n)``.
        g: ``(2n, m_cav)`` input matrix, or batched ``(..., 2n, m_cav)`` broadcastable with ``c1``.
        constraint_dims: how many axes of ``c1.shape[:-1]`` follow the CAV axis (1 for ``NH``);
            ``C`` is broadcast as ``(B, m, 1, ...)`` against ``c1.shape[:-1]``.

    Returns:
        ``E_con`` of the broadcast shape, e.g. ``(B, m, NH)``.

    Note: as printed, the first term bounds every entry of ``e_f`` by ``C``, spacing entries
    (whose dynamics ``v_{i-1} - v_i`` are known) included; this is the paper's margin, kept.
    """
    if C.ndim != 2:
        raise ValueError(f"C must be (B, m), got shape {tuple(C.shape)}")
    return scale_e_con(C, e_con_coef(c1, g), constraint_dims)


def scale_e_con(C: Tensor, coef: Tensor, constraint_dims: int = 1) -> Tensor:
    """``E_con = C coef`` from :func:`e_con_coef` (the layer caches ``coef``, a layout constant)."""
    Cx = C[(..., *([None] * constraint_dims))]
    return Cx * (coef if coef.dtype == C.dtype else coef.to(C.dtype))
