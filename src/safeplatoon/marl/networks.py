"""Actor and centralised critic of MAPPO (paper Sec. II-A, III-A; CTDE).

- :class:`Actor`: one network shared by every CAV (the one-hot agent id is part of the
  observation). It outputs the nominal action ``u_RL`` (the Gaussian's mean before the safety
  layer) and holds a state-independent log standard deviation.
- :class:`Critic`: ``V_phi(x)`` on the full platoon state (paper Eq. (critic loss)); it predicts
  the *normalised* value when value normalisation is on.
- :class:`PooledCritic` [ours] (``mappo.observation: neighbours``): the same value from one row per
  vehicle, padded to any number of vehicles: a shared encoder ``phi`` per row, a masked mean and a
  masked max over the present rows, and ``rho`` on the two. Padding rows change nothing, and the
  network has no size tied to ``n`` or to the CAV positions (the rows say which vehicle is a CAV
  and carry its relative speed to its predecessor, so order enters through the features). Chosen
  over an MLP on the padded vector: that one would give every index its own weights, so a vehicle
  would mean something else at another position and the value of a platoon would depend on the
  padding length.

Orthogonal initialisation as in MAPPO / CleanRL: gain ``sqrt(2)`` on hidden layers, ``0.01`` on
the actor's output (the initial policy is close to ``u_RL = 0``), ``1`` on the critic's output.
The generator argument makes initialisation independent of the global RNG.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

_ACT = {"tanh": nn.Tanh, "relu": nn.ReLU}


def mlp(sizes: list[int], activation: str, out_gain: float, generator: torch.Generator) -> nn.Sequential:
    """Fully connected network with orthogonal weights and zero biases."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        lin = nn.Linear(sizes[i], sizes[i + 1])
        last = i == len(sizes) - 2
        nn.init.orthogonal_(lin.weight, gain=out_gain if last else math.sqrt(2), generator=generator)
        nn.init.zeros_(lin.bias)
        layers.append(lin)
        if not last:
            layers.append(_ACT[activation]())
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """Shared decentralised actor: ``obs (B, m, obs_dim) -> u_RL (B, m)``."""

    def __init__(
        self, obs_dim: int, hidden: list[int], activation: str, init_log_std: float,
        generator: torch.Generator,
    ) -> None:
        super().__init__()
        self.net = mlp([obs_dim, *hidden, 1], activation, 0.01, generator)
        self.log_std = nn.Parameter(torch.full((1,), float(init_log_std)))

    def forward(self, obs: Tensor) -> Tensor:
        return self.net(obs).squeeze(-1)


class Critic(nn.Module):
    """Centralised critic: ``state (B, state_dim) -> V (B,)``."""

    def __init__(
        self, state_dim: int, hidden: list[int], activation: str, generator: torch.Generator
    ) -> None:
        super().__init__()
        self.net = mlp([state_dim, *hidden, 1], activation, 1.0, generator)

    def forward(self, state: Tensor) -> Tensor:
        return self.net(state).squeeze(-1)


def gaussian_log_prob(a: Tensor, mean: Tensor, log_std: Tensor) -> Tensor:
    """``log N(a; mean, exp(log_std)^2)`` elementwise."""
    return -0.5 * ((a - mean) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)


def gaussian_entropy(log_std: Tensor) -> Tensor:
    """Entropy of ``N(., exp(log_std)^2)``: ``0.5 log(2 pi e) + log_std``."""
    return 0.5 * math.log(2 * math.pi * math.e) + log_std


class PooledCritic(nn.Module):
    """Critic over per-vehicle rows: ``state (B, N * features)`` -> ``V (B,)`` (module docstring).

    Column 0 of each row is its presence mask (1: a vehicle, 0: padding); ``N`` is read from the
    input, so one critic takes any padding."""

    def __init__(
        self, features: int, hidden: list[int], activation: str, generator: torch.Generator
    ) -> None:
        super().__init__()
        self.features = features
        h = hidden[0]
        self.phi = nn.Sequential(
            mlp([features, *hidden], activation, math.sqrt(2), generator), _ACT[activation]())
        self.rho = mlp([2 * hidden[-1], h, 1], activation, 1.0, generator)

    def forward(self, state: Tensor) -> Tensor:
        rows = state.reshape(*state.shape[:-1], -1, self.features)
        present = rows[..., :1] > 0.5  # (B, N, 1)
        z = self.phi(rows)
        w = present.to(z.dtype)
        mean = (z * w).sum(-2) / w.sum(-2).clamp_min(1.0)
        mx = torch.where(present, z, torch.full_like(z, -torch.inf)).amax(-2)
        return self.rho(torch.cat([mean, mx], dim=-1)).squeeze(-1)
