"""What a CAV may see: the states of the vehicles within its communication range (paper Sec. II-A).

Each CAV ``j`` sees a fixed-size window of slots with offsets ``-R_ahead..R_behind`` around
itself (vehicle ``j + offset``); slots outside ``1..n`` are padded and masked. For every valid
slot it knows the shared spacing ``s``, velocity ``v``, the velocity of that vehicle's
predecessor ``v_prev`` and the last observed acceleration ``a_last`` (from the shared
velocities, ``(v(k) - v(k-1)) / dt``). Never the HDV model or its parameters. Under V2V
imperfections (:mod:`~safeplatoon.loop.observation`) a view may also carry :class:`SlotReadings`:
the age of each slot's values and of its predecessor's, and each slot's own current sensor
readings (what a ``safety.v2v_aware`` layer reads).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from ..config import ConfigError, PlatoonConfig
from ..platoon.simulator import PlatoonState

if TYPE_CHECKING:
    from .observation import Readings

KIND_PAD, KIND_CAV, KIND_HDV = -1, 1, 2


@dataclass(frozen=True)
class Layout:
    """Static window geometry of every CAV (shared by the views, the RL observation, the CBF)."""

    n: int
    cavs: tuple[int, ...]
    ahead: int
    behind: int
    idx: Tensor  # (m, W) vehicle index per slot, 0 where padded
    mask: Tensor  # (m, W) bool, slot holds a vehicle of 1..n
    kind: Tensor  # (m, W) KIND_* per slot
    ego_slot: int  # slot of the ego CAV (= ahead)

    @property
    def m(self) -> int:
        return len(self.cavs)

    @property
    def W(self) -> int:
        return self.ahead + 1 + self.behind

    @classmethod
    def from_config(cls, cfg: PlatoonConfig) -> Layout:
        if not cfg.cavs:
            raise ConfigError("field 'platoon.cavs': controllers need at least one CAV position in 1..n")
        n = cfg.n
        ahead = n - 1 if cfg.comm_ahead is None else min(cfg.comm_ahead, n - 1)
        behind = n - 1 if cfg.comm_behind is None else min(cfg.comm_behind, n - 1)
        cav = torch.tensor(cfg.cavs, dtype=torch.long)
        offsets = torch.arange(-ahead, behind + 1, dtype=torch.long)
        veh = cav[:, None] + offsets[None, :]
        mask = (veh >= 1) & (veh <= n)
        idx = torch.where(mask, veh, torch.zeros_like(veh))
        is_cav = torch.zeros(n + 1, dtype=torch.bool)
        is_cav[cav] = True
        kind = torch.where(is_cav[idx], KIND_CAV, KIND_HDV)
        kind = torch.where(mask, kind, torch.full_like(kind, KIND_PAD))
        return cls(n, tuple(cfg.cavs), ahead, behind, idx, mask, kind, ahead)


@dataclass(frozen=True)
class SlotReadings:
    """Per-CAV window readings ``(B, m, W)`` beside a view's values (padded slots 0): ``age`` steps
    since the truth that slot's ``s``, ``v``, ``a_last`` hold, ``age_prev`` the same for its
    ``v_prev`` (the predecessor's packet), ``own_s`` / ``own_v`` the slot vehicle's own current
    readings of its spacing and velocity, ``v_hat`` / ``v_sd`` the estimate of the slot vehicle's
    velocity at its sample time and its std, ``v_hat_prev`` / ``v_sd_prev`` the predecessor's;
    ``std_s``, ``std_v`` the sensor noise stds."""

    age: Tensor
    age_prev: Tensor
    own_s: Tensor
    own_v: Tensor
    v_hat: Tensor
    v_sd: Tensor
    v_hat_prev: Tensor
    v_sd_prev: Tensor
    std_s: float
    std_v: float

    def batch_slice(self, lo: int, hi: int) -> SlotReadings:
        return SlotReadings(self.age[lo:hi], self.age_prev[lo:hi], self.own_s[lo:hi], self.own_v[lo:hi],
                            self.v_hat[lo:hi], self.v_sd[lo:hi], self.v_hat_prev[lo:hi],
                            self.v_sd_prev[lo:hi], self.std_s, self.std_v)


@dataclass
class CAVView:
    """Per-CAV observations, each ``(B, m, W)``; padded slots hold zeros."""

    layout: Layout
    s: Tensor
    v: Tensor
    v_prev: Tensor
    a_last: Tensor
    k: int
    dt: float
    readings: SlotReadings | None = None  # V2V on: what is known of the values (None: the truth)
    observed: CAVView | None = None  # an estimate's source: the observed view it was made from

    def batch_slice(self, lo: int, hi: int) -> CAVView:
        """The views of environments ``lo..hi-1``."""
        r = None if self.readings is None else self.readings.batch_slice(lo, hi)
        o = None if self.observed is None else self.observed.batch_slice(lo, hi)
        return CAVView(
            self.layout, self.s[lo:hi], self.v[lo:hi], self.v_prev[lo:hi], self.a_last[lo:hi], self.k,
            self.dt, r, o,
        )

    @property
    def ego(self) -> tuple[Tensor, Tensor, Tensor]:
        """``(s, v, v_prev)`` of each ego CAV, ``(B, m)``."""
        e = self.layout.ego_slot
        return self.s[..., e], self.v[..., e], self.v_prev[..., e]


def make_view(layout: Layout, state: PlatoonState, dt: float, readings: Readings | None = None) -> CAVView:
    """Gather the window of every CAV from the full state (one gather, no loops); with the
    filter's ``readings`` (:meth:`ObservationFilter.readings
    <safeplatoon.loop.observation.ObservationFilter.readings>`) gathered into the same slots."""
    B = state.s.shape[0]
    zero = torch.zeros(B, 1, dtype=state.s.dtype)
    s_full = torch.cat([zero, state.s], dim=1)  # column i = vehicle i, column 0 unused
    v_prev_full = torch.cat([zero, state.v[:, :-1]], dim=1)
    flat = layout.idx.reshape(-1)
    mask = layout.mask.to(state.s.dtype)

    def gather(x: Tensor) -> Tensor:
        return x[:, flat].reshape(B, layout.m, layout.W) * mask

    slots = None
    if readings is not None:
        dt_ = state.s.dtype
        age, v_hat, v_sd = (x.to(dt_) for x in (readings.age, readings.v_hat, readings.v_sd))

        def prev(x: Tensor) -> Tensor:
            return torch.cat([zero, x[:, :-1]], dim=1)  # column i: vehicle i - 1's

        slots = SlotReadings(
            gather(age), gather(prev(age)), gather(torch.cat([zero, readings.own_s.to(dt_)], dim=1)),
            gather(readings.own_v.to(dt_)), gather(v_hat), gather(v_sd), gather(prev(v_hat)),
            gather(prev(v_sd)), readings.std_s, readings.std_v,
        )
    return CAVView(layout, gather(s_full), gather(state.v), gather(v_prev_full), gather(state.a), state.k, dt,
                   slots)
