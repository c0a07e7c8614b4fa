"""Fully connected acceleration predictors ``a_hat = xi(y)`` (paper Sec. III-C.1), as ensembles.

:class:`EnsembleMLP` holds ``K`` independent fully connected nets with identical shapes, stacked
in ``(K, ...)`` weight tensors and evaluated with batched matrix products, so one call evaluates
every vehicle's own net (``share="vehicle"``) or one shared net (``K = 1``, ``share="type"``)
without a Python loop over vehicles. Input and output normalisation are part of the module.

:func:`train_ensemble` trains an ensemble with Adam (paper Sec. IV-A: lr 1e-3) on the MSE,
with early stopping on a validation loss *per net*: each net keeps the parameters of its best
validation epoch, training stops when no net has improved for ``patience`` epochs.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from ..runtime.progress import progress_bar

ACTIVATIONS = {"tanh": torch.tanh, "relu": torch.relu, "silu": nn.functional.silu}
STD_FLOOR = 1e-6  # [ours] normalisation never divides by a (near-)constant feature's std


class EnsembleMLP(nn.Module):
    """``K`` MLPs ``d_in -> hidden... -> 1`` evaluated together; inputs ``(K, N, d_in)``."""

    def __init__(
        self,
        K: int,
        d_in: int,
        hidden: Sequence[int],
        activation: str = "tanh",
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        self.K, self.d_in, self.hidden, self.activation = K, d_in, list(hidden), activation
        dims = [d_in, *hidden, 1]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for a, b in itertools.pairwise(dims):
            bound = 1.0 / math.sqrt(a)  # nn.Linear's default uniform init, per net
            w = (torch.rand(K, a, b, generator=generator) * 2 - 1) * bound
            c = (torch.rand(K, 1, b, generator=generator) * 2 - 1) * bound
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(c))
        self.register_buffer("x_mean", torch.zeros(K, d_in))
        self.register_buffer("x_std", torch.ones(K, d_in))
        self.register_buffer("y_mean", torch.zeros(K))
        self.register_buffer("y_std", torch.ones(K))

    def set_normalisation(self, x: Tensor, y: Tensor) -> None:
        """Per-net mean/std from training data ``x (N, K, d_in)``, ``y (N, K)``."""
        self.x_mean.copy_(x.mean(dim=0))
        self.x_std.copy_(x.std(dim=0).clamp_min(STD_FLOOR))
        self.y_mean.copy_(y.mean(dim=0))
        self.y_std.copy_(y.std(dim=0).clamp_min(STD_FLOOR))

    def forward_normalised(self, z: Tensor, net_of: Tensor | None = None) -> Tensor:
        """Normalised inputs ``z (K', N, d_in)`` -> normalised outputs ``(K', N)``.

        ``net_of (K',)`` picks the net of each leading row (default: row ``k`` uses net ``k``).
        """
        act = ACTIVATIONS[self.activation]
        L = len(self.weights)
        h = z
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            if net_of is not None:
                w, b = w[net_of], b[net_of]
            h = torch.baddbmm(b, h, w)
            if i < L - 1:
                h = act(h)
        return h.squeeze(-1)

    def forward(self, x: Tensor, net_of: Tensor | None = None) -> Tensor:
        """Raw inputs ``x (K', N, d_in)`` -> predicted accelerations ``(K', N)`` (m/s^2)."""
        sel = (lambda t: t) if net_of is None else (lambda t: t[net_of])
        z = (x - sel(self.x_mean)[:, None, :]) / sel(self.x_std)[:, None, :]
        y = self.forward_normalised(z, net_of)
        return y * sel(self.y_std)[:, None] + sel(self.y_mean)[:, None]

    # ------------------------------------------------------------------ plain-tensor (de)serialisation
    def to_dict(self) -> dict[str, Any]:
        return {
            "K": self.K,
            "d_in": self.d_in,
            "hidden": list(self.hidden),
            "activation": self.activation,
            "state": {k: v.detach().clone() for k, v in self.state_dict().items()},
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EnsembleMLP:
        net = cls(int(d["K"]), int(d["d_in"]), [int(h) for h in d["hidden"]], str(d["activation"]))
        net.load_state_dict(d["state"], strict=True)
        return net


@dataclass
class TrainData:
    """One ensemble's data: ``x (N, K, d_in)``, ``y (N, K)`` for train and validation."""

    x_train: Tensor
    y_train: Tensor
    x_val: Tensor
    y_val: Tensor


@dataclass
class TrainReport:
    epochs: int
    best_val_mse: Tensor  # (K,) normalised units
    train_mse: Tensor  # (K,)


def _mse(net: EnsembleMLP, x: Tensor, y: Tensor) -> Tensor:
    """Per-net MSE ``(K,)`` in normalised output units; ``x (N, K, d_in)``, ``y (N, K)``."""
    z = (x.transpose(0, 1) - net.x_mean[:, None, :]) / net.x_std[:, None, :]
    t = (y.transpose(0, 1) - net.y_mean[:, None]) / net.y_std[:, None]
    return ((net.forward_normalised(z) - t) ** 2).mean(dim=1)


def train_ensemble(
    net: EnsembleMLP,
    data: TrainData,
    *,
    lr: float,
    batch_size: int,
    max_epochs: int,
    patience: int,
    generator: torch.Generator,
    progress: str | None = None,
) -> TrainReport:
    """Adam on the sum of the ``K`` nets' MSEs (the nets share no parameter, so each gets its own
    MSE gradient); per-net early stopping on the validation MSE, best epoch restored.
    ``progress``: label of a bar over the epochs (terminal only; ends early with early stopping)."""
    net.set_normalisation(data.x_train, data.y_train)
    N = data.x_train.shape[0]
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    best = torch.full((net.K,), math.inf)
    best_state = {k: v.clone() for k, v in net.state_dict().items()}
    bad = torch.zeros(net.K, dtype=torch.long)
    epoch = 0
    bar = progress_bar(max_epochs, progress or "", unit="epoch", leave=False,
                       force=None if progress else False)
    for epoch in range(1, max_epochs + 1):  # noqa: B007  (reported below)
        perm = torch.randperm(N, generator=generator)
        for start in range(0, N, batch_size):
            idx = perm[start : start + batch_size]
            loss = _mse(net, data.x_train[idx], data.y_train[idx]).sum()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        with torch.no_grad():
            val = _mse(net, data.x_val, data.y_val)
            better = val < best
            best = torch.where(better, val, best)
            bad = torch.where(better, 0, bad + 1)
            for k, v in net.state_dict().items():  # every tensor has the net axis first
                best_state[k][better] = v[better]
        if not bar.disable:
            bar.set_postfix(best_val_mse=f"{float(best.mean()):.4g}", refresh=False)
            bar.update()
        if bool((bad >= patience).all()):
            break
    bar.close()
    with torch.no_grad():
        net.load_state_dict(best_state)
        train_mse = _mse(net, data.x_train, data.y_train)
    return TrainReport(epoch, best, train_mse)
