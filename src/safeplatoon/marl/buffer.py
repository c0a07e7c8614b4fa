"""Rollout storage and generalised advantage estimation (GAE, Schulman et al. 2016).

Time-major tensors ``(T, E, ...)``. Truncation vs termination (PPO bootstrap):

- ``next_values[t]`` is ``V(final_state[t])``, the state the transition ``t`` reached, taken
  *before* the environment's auto-reset (``EnvStep.final_state``). For a step that did not end an
  episode it equals the next stored state, so one critic pass over ``final_state`` covers every
  case.
- a collision *terminates* the episode: the successor's value is not bootstrapped
  (``terminated[t] = True`` zeroes it);
- the step limit *truncates* it: the successor's value is bootstrapped from ``V(final_state)``;
- either way the recursion stops at an episode end (``done[t]``), because the next stored state
  belongs to a new episode.

``delta_t = r_t + gamma (1 - terminated_t) V(x'_t) - V(x_t)``,
``A_t = delta_t + gamma lambda (1 - done_t) A_{t+1}``, ``R_t = A_t + V(x_t)``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import NamedTuple

import torch
from torch import Tensor


def compute_gae(
    rewards: Tensor, values: Tensor, next_values: Tensor, terminated: Tensor, done: Tensor,
    gamma: float, lam: float,
) -> tuple[Tensor, Tensor]:
    """Advantages and value targets, each ``(T, E)``; see the module docstring for the recursion."""
    T = rewards.shape[0]
    not_term = (~terminated).to(values.dtype)
    not_done = (~done).to(values.dtype)
    deltas = rewards + gamma * not_term * next_values - values
    adv = torch.zeros_like(values)
    last = torch.zeros_like(values[0])
    for t in range(T - 1, -1, -1):
        last = deltas[t] + gamma * lam * not_done[t] * last
        adv[t] = last
    return adv, adv + values


@dataclass
class Rollout:
    """One batch: ``T`` steps of ``E`` environments with ``m`` CAVs and windows of ``W`` slots.

    ``obs``/``state``/``final_state`` are the *normalised* network inputs used at collection;
    the ``view_*`` and ``pred_*`` tensors are the raw inputs of the safety layer, so that the
    update can recompute the safe mean ``u = layer(actor(obs), view, pred).u`` exactly.
    """

    obs: Tensor  # (T, E, m, obs_dim) float32
    state: Tensor  # (T, E, S) float32
    final_state: Tensor  # (T, E, S) float32
    action: Tensor  # (T, E, m) sampled a ~ N(mean, std), unclipped
    log_prob: Tensor  # (T, E, m) log N(a; mean, std) at collection
    reward: Tensor  # (T, E)
    terminated: Tensor  # (T, E) bool
    truncated: Tensor  # (T, E) bool
    view_s: Tensor  # (T, E, m, W) float64
    view_v: Tensor
    view_v_prev: Tensor
    view_a_last: Tensor
    pred_a_hat: Tensor  # (T, E, m, W)
    pred_bound: Tensor  # (T, E, m)
    # (T, E) long: the training-mix component of each transition (rl.mixture: PAPER, BRAKE, ...;
    # 0 under the paper mix); only ``mappo.adv_norm_groups = component`` reads it
    group: Tensor

    @classmethod
    def allocate(cls, T: int, E: int, m: int, obs_dim: int, S: int, W: int, vdtype: torch.dtype) -> Rollout:
        f32 = torch.float32
        return cls(
            obs=torch.zeros(T, E, m, obs_dim, dtype=f32),
            state=torch.zeros(T, E, S, dtype=f32),
            final_state=torch.zeros(T, E, S, dtype=f32),
            action=torch.zeros(T, E, m, dtype=f32),
            log_prob=torch.zeros(T, E, m, dtype=f32),
            reward=torch.zeros(T, E, dtype=f32),
            terminated=torch.zeros(T, E, dtype=torch.bool),
            truncated=torch.zeros(T, E, dtype=torch.bool),
            view_s=torch.zeros(T, E, m, W, dtype=vdtype),
            view_v=torch.zeros(T, E, m, W, dtype=vdtype),
            view_v_prev=torch.zeros(T, E, m, W, dtype=vdtype),
            view_a_last=torch.zeros(T, E, m, W, dtype=vdtype),
            pred_a_hat=torch.zeros(T, E, m, W, dtype=vdtype),
            pred_bound=torch.zeros(T, E, m, dtype=vdtype),
            group=torch.zeros(T, E, dtype=torch.long),
        )

    def flat(self) -> dict[str, Tensor]:
        """Every field with time and environment merged: ``(T*E, ...)``."""
        out = {}
        for f in fields(self):
            x: Tensor = getattr(self, f.name)
            out[f.name] = x.reshape(-1, *x.shape[2:])
        return out


class Minibatch(NamedTuple):
    """Rows ``idx`` of a :class:`PPOBatch`: the stored inputs of one PPO step (``(B, ...)``)."""

    obs: Tensor  # (B, m, obs_dim) normalised observations
    state: Tensor  # (B, S) normalised critic input
    action: Tensor  # (B, m) stored sampled action
    log_prob: Tensor  # (B, m) its log-probability at collection
    view_s: Tensor  # (B, m, W) safety-layer inputs
    view_v: Tensor
    view_v_prev: Tensor
    view_a_last: Tensor
    pred_a_hat: Tensor  # (B, m, W)
    pred_bound: Tensor  # (B, m)
    adv: Tensor  # (B,) team advantage
    ret_n: Tensor  # (B,) value target, ValueNorm units
    old_v_n: Tensor  # (B,) value at collection, ValueNorm units


class PPOBatch(NamedTuple):
    """One update's batch: the flat rollout (:meth:`Rollout.flat`, ``N = T*E`` rows), the
    advantages, the normalised value targets and old values ``(N,)``, the explained variance."""

    data: dict[str, Tensor]
    adv: Tensor
    ret_n: Tensor
    old_v_n: Tensor
    explained_var: float

    def minibatch(self, idx: Tensor) -> Minibatch:
        d = self.data
        return Minibatch(
            d["obs"][idx], d["state"][idx], d["action"][idx], d["log_prob"][idx],
            d["view_s"][idx], d["view_v"][idx], d["view_v_prev"][idx], d["view_a_last"][idx],
            d["pred_a_hat"][idx], d["pred_bound"][idx],
            self.adv[idx], self.ret_n[idx], self.old_v_n[idx],
        )
