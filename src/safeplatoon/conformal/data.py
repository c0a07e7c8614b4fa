"""Training / calibration data for the acceleration predictors, from batched closed-loop rollouts.

Pipeline (paper Sec. III-C.1, SPEC 8):

1. :func:`collect_rollouts` runs ``envs`` platoons at once for ``steps`` steps with
   :func:`safeplatoon.loop.rollout.run` (one loop over time, everything inside a step batched over
   environments and vehicles) under ``conformal.scenario`` (the training disturbance by default)
   and the platoon of the config (heterogeneous / noisy HDVs through ``platoon.hdv_params`` and
   ``platoon.hdv_noise_std``). The CAVs are driven by any :class:`~safeplatoon.loop.controllers.Controller`
   (default M1, :class:`~safeplatoon.loop.controllers.CarFollowingController`; a trained MAPPO policy
   later, see :func:`safeplatoon.conformal.calibrate.recalibrate_for_controller`).
2. Each sample is one ``(rollout, step k)``: the observation ``y^k`` of every vehicle in range
   (what a CAV's :class:`~safeplatoon.loop.view.CAVView` holds at step ``k``) and the target, the
   acceleration that vehicle applies from ``k`` to ``k+1`` (the simulator's effective
   acceleration ``(v(k+1) - v(k)) / dt``), i.e. the paper's ``a^{t}`` predicted from ``y^{t-1}``.
3. :func:`split_envs` splits the *rollouts* (never time steps of one rollout) into train /
   validation (early stopping) / calibration / test.

Samples from the step a collision happens on are dropped (vehicles overlap afterwards).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from ..backends.dispatch import run_backend
from ..config import Config
from ..loop.controllers import Controller
from ..loop.view import KIND_CAV, CAVView, Layout, make_view
from ..platoon.simulator import PlatoonState
from .config import ConformalConfig

FEATURES = ("s", "v", "v_prev", "a_last")  # observation y of a CAV; an HDV's is the first three
HDV_INPUTS, CAV_INPUTS = 3, 4


@dataclass(frozen=True)
class VehicleSet:
    """The vehicles some CAV can see, and where: a static map between windows and vehicles.

    ``vehicles (V,)``: vehicle indices in range of at least one CAV, ascending; ``is_cav (V,)``;
    ``rep (V, 2)``: one ``(cav row, slot)`` where each is seen (every CAV sees the same shared
    state of a vehicle, so one slot suffices); ``slot_col (m, W)``: column in ``vehicles`` of each
    window slot (0 on padded slots, which are masked); ``scored (V,)``: the vehicle enters some
    CAV's nonconformity score (it is in a window as a neighbour, not only as the ego).
    """

    vehicles: Tensor
    is_cav: Tensor
    rep: Tensor
    slot_col: Tensor
    scored: Tensor

    @classmethod
    def from_layout(cls, layout: Layout) -> VehicleSet:
        idx, mask = layout.idx, layout.mask
        vehicles = torch.unique(idx[mask])  # sorted
        V = vehicles.numel()
        col_of = torch.full((layout.n + 1,), -1, dtype=torch.long)
        col_of[vehicles] = torch.arange(V)
        slot_col = torch.where(mask, col_of[idx], torch.zeros_like(idx))
        flat = torch.where(mask.reshape(-1), slot_col.reshape(-1), torch.full_like(slot_col.reshape(-1), V))
        first = torch.full((V + 1,), layout.m * layout.W, dtype=torch.long)
        first = first.scatter_reduce(0, flat, torch.arange(flat.numel()), reduce="amin")[:V]
        rep = torch.stack([first // layout.W, first % layout.W], dim=1)
        kind = layout.kind[rep[:, 0], rep[:, 1]]
        nonego = mask.clone()
        nonego[:, layout.ego_slot] = False
        scored = torch.zeros(V, dtype=torch.bool)
        scored[slot_col[nonego]] = True
        return cls(vehicles, kind == KIND_CAV, rep, slot_col, scored)

    @property
    def hdv_cols(self) -> Tensor:
        return torch.nonzero(~self.is_cav).reshape(-1)

    @property
    def cav_cols(self) -> Tensor:
        return torch.nonzero(self.is_cav).reshape(-1)

    def features(self, view: CAVView) -> Tensor:
        """``(B, V, 4)`` observation ``(s, v, v_prev, a_last)`` of every vehicle in range."""
        c, w = self.rep[:, 0], self.rep[:, 1]
        return torch.stack(
            [view.s[:, c, w], view.v[:, c, w], view.v_prev[:, c, w], view.a_last[:, c, w]], dim=-1
        )

    def to_windows(self, x: Tensor, layout: Layout) -> Tensor:
        """Per-vehicle values ``(B, V)`` into window tensors ``(B, m, W)`` (padded slots 0)."""
        B = x.shape[0]
        out = x[:, self.slot_col.reshape(-1)].reshape(B, layout.m, layout.W)
        return out * layout.mask.to(out.dtype)


@dataclass
class RolloutData:
    """Recorded rollouts, ``T`` steps x ``E`` environments.

    ``s (T, E, n)``, ``v (T, E, n+1)``: state at step ``k``; ``a_last (T, E, n+1)``: acceleration
    applied from ``k-1`` to ``k`` (0 at ``k = 0``, as after a simulator reset); ``a_next``: the
    acceleration applied from ``k`` to ``k+1`` (the prediction target); ``valid (T, E)``: no
    collision up to step ``k+1``.
    """

    s: Tensor
    v: Tensor
    a_last: Tensor
    a_next: Tensor
    valid: Tensor
    dt: float
    provenance: dict[str, Any]

    @property
    def T(self) -> int:
        return self.s.shape[0]

    @property
    def E(self) -> int:
        return self.s.shape[1]

    def flat_view(self, layout: Layout, envs: Tensor) -> CAVView:
        """The CAV views of every ``(step, env)`` of ``envs`` as one batch of ``T * len(envs)``
        rows (time-major), through :func:`safeplatoon.loop.view.make_view` like a live run."""
        n = self.s.shape[-1]
        st = PlatoonState(
            self.s[:, envs].reshape(-1, n),
            self.v[:, envs].reshape(-1, n + 1),
            self.a_last[:, envs].reshape(-1, n + 1),
            0,
        )
        return make_view(layout, st, self.dt)

    def flat_target(self, envs: Tensor) -> Tensor:
        """``(T * len(envs), n+1)`` acceleration applied from each row's step to the next."""
        return self.a_next[:, envs].reshape(-1, self.a_next.shape[-1])

    def flat_valid(self, envs: Tensor) -> Tensor:
        return self.valid[:, envs].reshape(-1)


def collect_rollouts(
    cfg: Config,
    controller: Controller,
    ccfg: ConformalConfig,
    *,
    envs: int | None = None,
    steps: int | None = None,
    seed: int | None = None,
) -> RolloutData:
    """Run ``envs`` rollouts of ``steps`` steps with ``controller`` under ``ccfg.scenario``."""
    E = ccfg.envs if envs is None else envs
    T = (ccfg.steps or cfg.platoon.steps) if steps is None else steps
    seed = (ccfg.seed if ccfg.seed is not None else cfg.seed) if seed is None else seed
    run_cfg = cfg.model_copy(update={"scenario": ccfg.scenario})
    res = run_backend(run_cfg, controller, batch_size=E, steps=T, record=True, seed=seed,
                      progress="collect rollouts")
    tr = res.trajectory
    assert tr is not None
    a_last = torch.cat([torch.zeros_like(tr.a[:1]), tr.a[:-1]], dim=0)
    s_all = torch.cat([tr.s, tr.final_s[None]], dim=0)
    collided = torch.cummax((s_all <= 0).any(dim=-1).to(torch.long), dim=0).values.bool()
    prov = {
        "controller": str(getattr(controller, "name", type(controller).__name__)),
        "scenario": ccfg.scenario.model_dump(mode="json"),
        "envs": E,
        "steps": T,
        "seed": seed,
        "collided_envs": int(collided[-1].sum()),
    }
    return RolloutData(tr.s, tr.v, a_last, tr.a, ~collided[1:], tr.dt, prov)


def split_envs(E: int, ccfg: ConformalConfig, generator: torch.Generator) -> dict[str, Tensor]:
    """Random split of rollout indices into ``train, val, cal, test`` (each non-empty)."""
    counts = {k: max(1, round(getattr(ccfg, f"{k}_frac") * E)) for k in ("val", "cal", "test")}
    counts["train"] = E - sum(counts.values())
    if counts["train"] < 1:
        raise ValueError(f"{E} rollouts cannot be split into four non-empty parts")
    perm = torch.randperm(E, generator=generator)
    out, start = {}, 0
    for k in ("train", "val", "cal", "test"):
        out[k] = perm[start : start + counts[k]].sort().values
        start += counts[k]
    return out
