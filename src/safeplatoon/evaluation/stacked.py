"""Several controllers in one batched run: contiguous blocks of environments per controller."""

from __future__ import annotations

import torch
from torch import Tensor

from ..loop.controllers import Controller
from ..loop.view import CAVView


class StackedController:
    """Environments ``[offset_c, offset_c + size_c)`` are driven by controller ``c``.

    The simulator steps every block at once; each controller sees only its own block.
    """

    name = "stacked"

    def __init__(self, controllers: list[Controller], sizes: list[int]) -> None:
        if len(controllers) != len(sizes) or not controllers:
            raise ValueError("one block size per controller is required")
        self.controllers = controllers
        self.sizes = sizes
        self.bounds = [0]
        for s in sizes:
            self.bounds.append(self.bounds[-1] + s)

    def block(self, env: int) -> Controller:
        """The controller that drives environment ``env`` (a backend that runs episodes one at a
        time, :func:`safeplatoon.backends.sumo.run`, runs it alone)."""
        if not 0 <= env < self.bounds[-1]:
            raise ValueError(f"environment {env} outside 0..{self.bounds[-1] - 1}")
        return next(c for c, hi in zip(self.controllers, self.bounds[1:], strict=True) if env < hi)

    def reset(self, batch_size: int) -> None:
        if batch_size != self.bounds[-1]:
            raise ValueError(f"batch size {batch_size} != sum of block sizes {self.bounds[-1]}")
        for c, s in zip(self.controllers, self.sizes, strict=True):
            c.reset(s)

    def act(self, view: CAVView) -> Tensor:
        parts = [
            c.act(view.batch_slice(lo, hi))
            for c, lo, hi in zip(self.controllers, self.bounds[:-1], self.bounds[1:], strict=True)
        ]
        return torch.cat(parts, dim=0)

    def stats(self) -> dict[str, Tensor]:
        per = [c.stats() for c in self.controllers]
        keys = sorted({k for p in per for k in p})
        out: dict[str, Tensor] = {}
        for k in keys:
            chunks = []
            for p, s in zip(per, self.sizes, strict=True):
                chunks.append(p[k].to(torch.float64) if k in p else torch.zeros(s, dtype=torch.float64))
            out[k] = torch.cat(chunks)
        return out
