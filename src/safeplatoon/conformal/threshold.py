"""Split conformal prediction: nonconformity scores, the threshold ``C`` and the margin ``E_con``.

- :func:`nonconformity_scores`: paper Sec. III-C.2, ``R = max_j |a_j - a_hat_j|`` over the vehicles
  in a CAV's range (its preceding and following vehicles, not the ego itself), batched.
- :func:`conformal_threshold`: paper Eq. (prediction error regions), ``C = R_(p)`` with
  ``p = ceil((N+1)(1-eps))`` on the sorted calibration scores with ``R_(N+1) = +inf`` appended.
- :func:`threshold_at_levels`: the same quantile for a tensor of levels (online adaptive CI).
- :func:`e_con`: paper Eq. (represent error bound), ``E_con = C |c_1|^T 1 + C |c_1|^T |g| 1``;
  defined once in :mod:`safeplatoon.safety.cbf` (the safety layer applies it), re-exported here.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ..loop.view import Layout
from ..safety.cbf import e_con

__all__ = ["conformal_index", "conformal_threshold", "e_con", "nonconformity_scores", "score_mask",
           "threshold_at_levels", "window_gather"]


def _check_eps(eps: float) -> None:
    if not (isinstance(eps, int | float) and 0.0 < float(eps) < 1.0):
        raise ValueError(f"eps must lie in the open interval (0, 1), got {eps!r}")


def conformal_index(n: int, eps: float) -> int:
    """``p = ceil((N + 1)(1 - eps))`` (1-based), paper Eq. (prediction error regions).

    The product is rounded to 9 decimals first so that float noise (e.g. ``1000 * 0.9 =
    900.0000000000001``) cannot push ``p`` one rank up.
    """
    _check_eps(eps)
    return math.ceil(round((n + 1) * (1.0 - float(eps)), 9))


def conformal_threshold(scores: Tensor, eps: float) -> float:
    """The ``p``-th smallest of ``scores`` (any shape, flattened), ``+inf`` when ``p > N``.

    Raises ``ValueError`` for ``eps`` outside ``(0, 1)`` or non-finite scores.
    """
    r = torch.as_tensor(scores).reshape(-1)
    p = conformal_index(r.numel(), eps)
    if not bool(torch.isfinite(r).all()):
        raise ValueError("calibration scores must be finite")
    if p > r.numel():
        return math.inf
    return float(torch.sort(r).values[p - 1])


def threshold_at_levels(sorted_scores: Tensor, alpha: Tensor, cap: float) -> Tensor:
    """``C(alpha)`` for every entry of ``alpha`` (any shape) on ascending ``sorted_scores (N,)``.

    Same rank rule as :func:`conformal_threshold` with ``eps = alpha``, extended as in Gibbs &
    Candes (2021): ``alpha <= 0`` (rank ``> N``) gives the whole space, here ``cap`` (the largest
    possible error ``a_max - a_min``, which already covers every outcome); ``alpha >= 1`` (rank
    ``< 1``) gives the empty set, here ``0``.
    """
    N = sorted_scores.numel()
    p = torch.ceil(torch.round((N + 1) * (1.0 - alpha.to(torch.float64)), decimals=9)).long()
    p = p.clamp(0, N + 1)
    ext = torch.cat(
        [sorted_scores.new_zeros(1), sorted_scores.clamp_max(cap), sorted_scores.new_full((1,), cap)]
    )
    return ext[p]


def window_gather(layout: Layout, x_full: Tensor) -> Tensor:
    """Per-vehicle values ``(B, n+1)`` (column = vehicle index) into windows ``(B, m, W)``."""
    B = x_full.shape[0]
    out = x_full[:, layout.idx.reshape(-1)].reshape(B, layout.m, layout.W)
    return out * layout.mask.to(out.dtype)


def score_mask(layout: Layout) -> Tensor:
    """``(m, W)`` bool: slots that enter a CAV's score (valid and not the ego itself)."""
    mask = layout.mask.clone()
    mask[:, layout.ego_slot] = False
    return mask


def nonconformity_scores(a_true: Tensor, a_hat: Tensor, layout: Layout) -> Tensor:
    """``R (B, m)``: ``max_j |a_j - a_hat_j|`` over each CAV's in-range neighbours.

    ``a_true, a_hat (B, m, W)`` are window tensors; padded slots and the ego slot are ignored
    (a CAV knows its own input). A CAV without neighbours in range scores 0.
    """
    err = (a_true - a_hat).abs() * score_mask(layout).to(a_true.dtype)
    return err.amax(dim=-1)
