"""The layout-agnostic observation ``mappo.observation: neighbours`` [ours] (actor and critic).

The paper's observation (and ``relative`` / ``predecessor``, :mod:`safeplatoon.rl.env`) holds one
slot per vehicle of the CAV's whole communication window and a one-hot agent id: its size and the
meaning of each input depend on ``n`` and on where the CAVs sit, so a policy runs on its training
layout only. ``neighbours`` is the same input for any ``n`` and any CAV positions:

Actor (CAV ``j``), cruise-invariant as ``predecessor``: the reference is the velocity of the vehicle
it follows, ``v_ref = v_{j-1}`` (always observed), and the spacing its own constant-time-headway
rule wants at that speed, ``s_ref = s_eq(v_ref) = s* + T_h (v_ref - v*)``
(:func:`~safeplatoon.rl.env.equilibrium_spacing`, ``T_h`` = ``mappo.relative_headway``). Inputs
(``2 + 8 r``, ``r`` = ``mappo.neighbours``)::

    s_j - s_ref, v_j - v_ref,                                  # the ego
    present_o, cav_o, present_o (s_{j+o} - s_ref), present_o (v_{j+o} - v_ref)
                                                               # o = -r..-1, 1..r (4 blocks of 2r)

``present_o`` = vehicle ``j + o`` exists (``1 <= j + o <= n``) and lies within the communication
range (``platoon.comm_ahead`` / ``comm_behind``); ``cav_o`` = it is a CAV. No agent id, no
absolute index: two CAVs whose ``r`` vehicles on either side are alike see the same input in any
platoon (the head vehicle 0 is never a slot, as in the other kinds; its velocity is ``v_ref`` of
the CAV at position 1). Parameters are shared by all CAVs (one :class:`~safeplatoon.marl.networks.Actor`).

Critic (CTDE: the truth of the whole platoon), one row of :data:`STATE_FEATURES` features per
vehicle ``i = 1..n``, padded with zero rows to ``pad`` vehicles::

    present, cav, s_i - s_eq(v_0), v_i - v_0, v_i - v_{i-1}

read by :class:`~safeplatoon.marl.networks.PooledCritic` (a masked pooling over the rows: its value
does not change with the padding).
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..loop.view import KIND_CAV, CAVView, Layout
from ..platoon.simulator import PlatoonState

STATE_FEATURES = 5  # per-vehicle features of the critic's state (module docstring)


def obs_dim(r: int) -> int:
    """Actor inputs of a window of ``r`` slots ahead and ``r`` behind (module docstring)."""
    return 2 + 8 * r


def flag_features(r: int) -> Tensor:
    """``(2 + 8 r,)`` bool: the ``present`` and ``cav`` inputs, which the actor's normaliser leaves
    as 0/1 (:class:`~safeplatoon.marl.normalizers.RunningMeanStd` ``raw``): a slot kind never seen
    in training (a CAV two slots ahead, say) would otherwise reach the actor as the clip value."""
    out = torch.zeros(obs_dim(r), dtype=torch.bool)
    out[2 : 2 + 4 * r] = True
    return out


def _slots(layout: Layout, r: int) -> tuple[Tensor, Tensor, Tensor]:
    """Window columns of the slots ``o = -r..-1, 1..r`` (clamped into the window), whether each holds
    a vehicle (``(m, 2r)`` bool) and whether that vehicle is a CAV (``(m, 2r)`` bool)."""
    o = torch.cat([torch.arange(-r, 0), torch.arange(1, r + 1)])
    inside = (o >= -layout.ahead) & (o <= layout.behind)  # within the communication range
    col = (layout.ego_slot + o).clamp(0, layout.W - 1)
    present = layout.mask[:, col] & inside[None, :]
    cav = present & (layout.kind[:, col] == KIND_CAV)
    return col, present, cav


def neighbour_observation(
    layout: Layout, view: CAVView, s_star: float, v_star: float, headway: float, r: int
) -> Tensor:
    """Actor observations ``(B, m, 2 + 8 r)`` (module docstring)."""
    e = layout.ego_slot
    v_ref = view.v_prev[..., e : e + 1]  # v_{j-1}, (B, m, 1)
    s_ref = s_star + headway * (v_ref - v_star)
    col, present, cav = _slots(layout, r)
    p = present.to(view.s.dtype).expand(view.s.shape[0], -1, -1)
    ds = (view.s[..., col] - s_ref) * p
    dv = (view.v[..., col] - v_ref) * p
    ego = torch.cat([view.s[..., e : e + 1] - s_ref, view.v[..., e : e + 1] - v_ref], dim=-1)
    return torch.cat([ego, p, cav.to(view.s.dtype).expand_as(p), ds, dv], dim=-1).float()


def neighbour_state(
    st: PlatoonState, is_cav: Tensor, s_star: float, v_star: float, headway: float, pad: int
) -> Tensor:
    """The critic's state ``(B, STATE_FEATURES * pad)``: per-vehicle rows (module docstring), the
    ``n`` vehicles first, then ``pad - n`` zero rows. ``is_cav (n,)`` bool over vehicles 1..n."""
    B, n = st.s.shape
    if pad < n:
        raise ValueError(f"pad {pad} below the platoon's n={n}")
    v0 = st.v[:, :1]
    s_ref = s_star + headway * (v0 - v_star)
    one = torch.ones_like(st.s)
    rows = torch.stack([
        one, is_cav.to(st.s.dtype).expand(B, n), st.s - s_ref, st.v[:, 1:] - v0, st.v[:, 1:] - st.v[:, :-1],
    ], dim=-1)  # (B, n, F)
    if pad > n:
        rows = torch.cat([rows, torch.zeros(B, pad - n, STATE_FEATURES, dtype=rows.dtype)], dim=1)
    return rows.reshape(B, pad * STATE_FEATURES).float()
