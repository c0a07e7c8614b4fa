"""Running normalisers that are part of a policy checkpoint.

- :class:`RunningMeanStd`: running mean/variance of the actor observations and of the critic's
  state (Chan et al. parallel update), applied as ``clip((x - mean) / sqrt(var + eps))``.
- :class:`ValueNorm`: MAPPO's value normalisation (Yu et al. 2022, Sec. 4.1 "value
  normalization"): a debiased exponential moving average of the mean and the mean square of the
  value targets; the critic predicts normalised values.

Both keep their statistics in float64 and expose ``state_dict`` / ``load_state_dict`` with plain
tensors only (``torch.load(weights_only=True)`` reads them).
"""

from __future__ import annotations

import torch
from torch import Tensor


class RunningMeanStd:
    """Per-feature running mean and variance over all samples seen so far."""

    def __init__(
        self, dim: int, clip: float = 10.0, eps: float = 1e-8, enabled: bool = True,
        raw: Tensor | None = None,
    ) -> None:
        """``raw (dim,)`` bool: features passed through as they are (0/1 flags: a flag constant over
        training has variance ~0, and one that turns up later would be read as ``clip``)."""
        self.dim = dim
        self.raw = raw
        self.clip = clip
        self.eps = eps
        self.enabled = enabled
        self.mean = torch.zeros(dim, dtype=torch.float64)
        self.var = torch.ones(dim, dtype=torch.float64)
        self.count = torch.tensor(1e-4, dtype=torch.float64)

    def update(self, x: Tensor) -> None:
        """Fold a batch ``x (..., dim)`` into the statistics."""
        if not self.enabled:
            return
        x = x.reshape(-1, self.dim).to(torch.float64)
        b_mean = x.mean(dim=0)
        b_var = x.var(dim=0, unbiased=False)
        b_n = x.shape[0]
        delta = b_mean - self.mean
        tot = self.count + b_n
        self.mean = self.mean + delta * b_n / tot
        m2 = self.var * self.count + b_var * b_n + delta**2 * self.count * b_n / tot
        self.var = m2 / tot
        self.count = tot

    def normalize(self, x: Tensor) -> Tensor:
        """``clip((x - mean) / sqrt(var + eps), -clip, clip)`` as float32 (identity if disabled)."""
        if not self.enabled:
            return x.float()
        y = (x.to(torch.float64) - self.mean) / torch.sqrt(self.var + self.eps)
        y = y.clamp(-self.clip, self.clip)
        if self.raw is not None:
            y = torch.where(self.raw, x.to(torch.float64), y)
        return y.float()

    def state_dict(self) -> dict[str, Tensor]:
        return {"mean": self.mean.clone(), "var": self.var.clone(), "count": self.count.clone()}

    def load_state_dict(self, sd: dict[str, Tensor]) -> None:
        if sd["mean"].shape != (self.dim,):
            raise ValueError(f"normaliser has {tuple(sd['mean'].shape)} features, expected {self.dim}")
        self.mean = sd["mean"].to(torch.float64).clone()
        self.var = sd["var"].to(torch.float64).clone()
        self.count = sd["count"].to(torch.float64).clone()


class ValueNorm:
    """MAPPO ValueNorm: debiased EMA of ``E[x]`` and ``E[x^2]`` with factor ``beta``."""

    def __init__(self, beta: float = 0.99999, eps: float = 1e-5, enabled: bool = True) -> None:
        self.beta = beta
        self.eps = eps
        self.enabled = enabled
        self.running_mean = torch.zeros((), dtype=torch.float64)
        self.running_mean_sq = torch.zeros((), dtype=torch.float64)
        self.debias = torch.zeros((), dtype=torch.float64)

    def _stats(self) -> tuple[Tensor, Tensor]:
        d = self.debias.clamp_min(self.eps)
        mean = self.running_mean / d
        var = (self.running_mean_sq / d - mean**2).clamp_min(1e-2)
        return mean, var

    def update(self, x: Tensor) -> None:
        if not self.enabled:
            return
        x = x.detach().to(torch.float64).reshape(-1)
        w = self.beta
        self.running_mean = w * self.running_mean + (1 - w) * x.mean()
        self.running_mean_sq = w * self.running_mean_sq + (1 - w) * (x**2).mean()
        self.debias = w * self.debias + (1 - w)

    def normalize(self, x: Tensor) -> Tensor:
        if not self.enabled:
            return x
        mean, var = self._stats()
        return ((x.to(torch.float64) - mean) / var.sqrt()).to(x.dtype)

    def denormalize(self, x: Tensor) -> Tensor:
        if not self.enabled:
            return x
        mean, var = self._stats()
        return (x.to(torch.float64) * var.sqrt() + mean).to(x.dtype)

    def state_dict(self) -> dict[str, Tensor]:
        return {
            "running_mean": self.running_mean.clone(),
            "running_mean_sq": self.running_mean_sq.clone(),
            "debias": self.debias.clone(),
        }

    def load_state_dict(self, sd: dict[str, Tensor]) -> None:
        self.running_mean = sd["running_mean"].to(torch.float64).clone()
        self.running_mean_sq = sd["running_mean_sq"].to(torch.float64).clone()
        self.debias = sd["debias"].to(torch.float64).clone()
