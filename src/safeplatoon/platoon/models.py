"""Car-following models of the HDVs, batched over environments and vehicles (SPEC.md section 1).

All models share one interface: :func:`hdv_acceleration` maps spacing ``s``, velocity ``v`` and
preceding velocity ``v_prev`` (each ``(B, n)``, column ``i-1`` is vehicle ``i``) to accelerations,
with per-vehicle parameters held in :class:`CarFollowingParams` (heterogeneous platoons).

Models
------
``fvd``  Paper Sec. IV-A, Eq. (optimal_speed): ``F = alpha (V(s) - v) + beta (v_prev - v)`` with
         ``V(s) = 0`` for ``s <= s_st``, ``v_max/2 (1 - cos(pi (s - s_st)/(s_go - s_st)))`` between
         and ``v_max`` for ``s >= s_go``. Paper: ``alpha=0.6, beta=0.9, s_st=5, s_go=35``; the
         paper gives no ``v_max``, ``V(20) = 15`` forces ``v_max = 30`` [SPEC default].
``ovm``  The optimal-velocity model as used in the LCC literature (Jin & Orosz 2014; Wang et al.
         2021 "Leading cruise control"; DeeP-LCC, Wang et al. 2023): the same
         ``alpha (V(s) - v) + beta (v_prev - v)`` law with the cosine ``V`` (note: it *has* the
         relative-velocity gain ``beta``; it is not "FVD with beta = 0"), plus what makes it its own
         model there: the driver's acceleration saturation ``[a_lo, a_hi]`` (DeeP-LCC: ``[-5, 2]``)
         and the kinematic emergency-braking rule ``a = a_lo`` whenever the deceleration needed to
         match the leader's speed within the gap, ``(v^2 - v_prev^2) / (2 s)``, exceeds ``|a_lo|``.
         Defaults are DeeP-LCC's (``alpha=0.6, beta=0.9, s_st=5, s_go=35, v_max=30``).
``idm``  Intelligent driver model (Treiber et al. 2000):
         ``a (1 - (v/v0)^delta - (s_des/s)^2)``, ``s_des = s0 + max(0, v T + v (v - v_prev)/(2 sqrt(a b)))``.
         Defaults ``v0=30, s0=2, a=1, b=1.5, delta=4`` and ``T = 1.1574`` so that the equilibrium at
         ``v = 15`` is ``s = 20`` like the paper's FVD [ours].

Gaussian acceleration noise (stochastic drivers) is added by the simulator, not here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import torch
from torch import Tensor

from ..config import HDVParams, PlatoonConfig

MODEL_KINDS: tuple[str, ...] = ("fvd", "ovm", "idm")

# [paper Sec. IV-A]; v_max from V(20) = 15 [SPEC default].
FVD_DEFAULTS = {"alpha": 0.6, "beta": 0.9, "s_st": 5.0, "s_go": 35.0, "v_max": 30.0}
# DeeP-LCC's OVM (Wang et al. 2023) defaults, with its bounds and emergency braking.
OVM_DEFAULTS = {
    "alpha": 0.6,
    "beta": 0.9,
    "s_st": 5.0,
    "s_go": 35.0,
    "v_max": 30.0,
    "a_lo": -5.0,
    "a_hi": 2.0,
    "emergency_braking": 1.0,
}
# [ours] T chosen so that the IDM equilibrium at v = 15 m/s is s = 20 m.
IDM_DEFAULTS = {
    "v0": 30.0,
    "T": (20.0 * math.sqrt(1.0 - 0.5**4) - 2.0) / 15.0,
    "s0": 2.0,
    "a": 1.0,
    "b": 1.5,
    "delta": 4.0,
}
_FIELDS = (
    "alpha",
    "beta",
    "s_st",
    "s_go",
    "v_max",
    "a_lo",
    "a_hi",
    "emergency_braking",
    "v0",
    "T",
    "s0",
    "a",
    "b",
    "delta",
)
_NEUTRAL = {"a_lo": -math.inf, "a_hi": math.inf, "emergency_braking": 0.0}


@dataclass(frozen=True)
class CarFollowingParams:
    """Per-vehicle model parameters (column ``i-1`` = vehicle ``i``).

    Each tensor is ``(n,)`` (one platoon of parameters shared by the batch, as built by
    :func:`build_params`) or ``(B, n)`` (per environment and vehicle, as drawn by
    :mod:`safeplatoon.platoon.population`); the models broadcast either against ``(B, n)`` states.
    ``kind`` indexes :data:`MODEL_KINDS`. Entries of CAV columns are ignored by the simulator.
    """

    kind: Tensor
    values: dict[str, Tensor]
    noise_std: Tensor

    @cached_property
    def kinds_present(self) -> list[int]:
        """Model kinds that occur (computed once: the parameters are immutable)."""
        return sorted(set(self.kind.reshape(-1).tolist()))

    def __getitem__(self, name: str) -> Tensor:
        return self.values[name]


def _defaults(kind: str) -> dict[str, float]:
    base = {k: 1.0 for k in _FIELDS} | _NEUTRAL
    base |= FVD_DEFAULTS  # placeholders so every field is finite for unused models
    base |= IDM_DEFAULTS
    if kind == "fvd":
        base |= FVD_DEFAULTS | _NEUTRAL
    elif kind == "ovm":
        base |= OVM_DEFAULTS
    return base


def build_params(
    cfg: PlatoonConfig, dtype: torch.dtype = torch.float64, model: str | None = None
) -> CarFollowingParams:
    """Parameters for vehicles ``1..n`` from the config (defaults + per-HDV overrides).

    ``model`` forces one model for every vehicle (used for the M1 CAV controller).
    """
    n = cfg.n
    kinds: list[int] = []
    cols: dict[str, list[float]] = {k: [] for k in _FIELDS}
    noise: list[float] = []
    for i in range(1, n + 1):
        over: HDVParams = cfg.hdv_params.get(i, HDVParams())
        kind = model or over.model or cfg.hdv_model
        vals = _defaults(kind)
        for k in _FIELDS:
            ov = getattr(over, k, None) if model is None else None
            if ov is not None:
                vals[k] = float(ov)
        if vals["s_go"] <= vals["s_st"]:
            raise ValueError(f"hdv_params.{i}: s_go must exceed s_st")
        kinds.append(MODEL_KINDS.index(kind))
        for k in _FIELDS:
            cols[k].append(vals[k])
        ns = over.noise_std if (over.noise_std is not None and model is None) else cfg.hdv_noise_std
        noise.append(0.0 if model is not None else float(ns))
    return CarFollowingParams(
        kind=torch.tensor(kinds, dtype=torch.long),
        values={k: torch.tensor(v, dtype=dtype) for k, v in cols.items()},
        noise_std=torch.tensor(noise, dtype=dtype),
    )


def optimal_velocity(s: Tensor, s_st: Tensor, s_go: Tensor, v_max: Tensor) -> Tensor:
    """``V(s)`` of paper Eq. (optimal_speed), evaluated at ``s`` clipped to ``[s_st, s_go]``."""
    sc = torch.minimum(torch.maximum(s, s_st), s_go)
    return 0.5 * v_max * (1.0 - torch.cos(math.pi * (sc - s_st) / (s_go - s_st)))


def fvd(s: Tensor, v: Tensor, v_prev: Tensor, p: CarFollowingParams) -> Tensor:
    """Paper's FVD: ``alpha (V(s) - v) + beta (v_prev - v)``."""
    vs = optimal_velocity(s, p["s_st"], p["s_go"], p["v_max"])
    return p["alpha"] * (vs - v) + p["beta"] * (v_prev - v)


def ovm(s: Tensor, v: Tensor, v_prev: Tensor, p: CarFollowingParams) -> Tensor:
    """LCC-literature OVM: FVD law, saturated to ``[a_lo, a_hi]``, with emergency braking."""
    a = torch.minimum(torch.maximum(fvd(s, v, v_prev, p), p["a_lo"]), p["a_hi"])
    need = (v * v - v_prev * v_prev) / (2.0 * s.clamp_min(1e-9))
    brake = (p["emergency_braking"] > 0) & (need > -p["a_lo"])
    return torch.where(brake, p["a_lo"].expand_as(a), a)


def idm(s: Tensor, v: Tensor, v_prev: Tensor, p: CarFollowingParams) -> Tensor:
    """Intelligent driver model (Treiber et al. 2000)."""
    a_max, b = p["a"], p["b"]
    s_des = p["s0"] + torch.clamp(v * p["T"] + v * (v - v_prev) / (2.0 * torch.sqrt(a_max * b)), min=0)
    return a_max * (1.0 - (v.clamp_min(0) / p["v0"]) ** p["delta"] - (s_des / s.clamp_min(1e-3)) ** 2)


_MODELS = (fvd, ovm, idm)


def hdv_acceleration(s: Tensor, v: Tensor, v_prev: Tensor, p: CarFollowingParams) -> Tensor:
    """Model acceleration ``F_i(s_i, v_i, v_{i-1})`` for every column (``(B, n)``)."""
    present = p.kinds_present
    if len(present) == 1:
        return _MODELS[present[0]](s, v, v_prev, p)
    out = torch.zeros_like(s)
    for k in present:  # at most three model kinds (each on the whole batch, selected by mask)
        out = torch.where(p.kind == k, _MODELS[k](s, v, v_prev, p), out)
    return out


PARAM_FIELDS: tuple[str, ...] = _FIELDS


def default_values(kind: str) -> dict[str, float]:
    """Every parameter field for a vehicle of model ``kind``: its defaults, finite placeholders
    for the fields other models use (so every model can be evaluated on every column)."""
    return _defaults(kind)


def equilibrium_spacing(p: CarFollowingParams, v: float) -> Tensor:
    """Spacing ``s_e`` with ``F(s_e, v, v) = 0`` for every column of ``p`` (closed forms):

    - FVD / OVM: ``V(s_e) = v``, ``s_e = s_st + (s_go - s_st) arccos(1 - 2 v / v_max) / pi``
      (needs ``0 <= v <= v_max``; OVM's saturation and emergency braking are inactive at
      ``v_prev = v``);
    - IDM: ``s_e = (s0 + v T) / sqrt(1 - (v / v0)^delta)`` (needs ``v < v0``).
    """
    fv = p["s_st"] + (p["s_go"] - p["s_st"]) * torch.arccos(1.0 - 2.0 * v / p["v_max"]) / math.pi
    iv = (p["s0"] + v * p["T"]) / torch.sqrt(1.0 - (v / p["v0"]) ** p["delta"])
    return torch.where(p.kind == MODEL_KINDS.index("idm"), iv, fv)
