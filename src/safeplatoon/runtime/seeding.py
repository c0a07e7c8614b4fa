"""Seeds: one place that turns a run seed (plus a fixed offset per stream) into a generator.

The configuration accepts seeds in ``0..SEED_MAX`` (``2**32 - 1``). A stream's seed is
``(seed + offset) mod 2**64``: torch generators take any value in ``0..2**64 - 1``, so every seed
the configuration allows, with the small offsets used here (``+1`` network initialisation,
``+2`` action sampling in :mod:`safeplatoon.marl.mappo`), is passed through unchanged (today's
values are kept bit for bit); the reduction only keeps larger library-level seeds from
overflowing (``torch.Generator.manual_seed`` raises for ``>= 2**64``).
"""

from __future__ import annotations

import operator

import torch

SEED_MAX = 2**32 - 1  # the configuration's range of ``seed`` (0..SEED_MAX)
_MOD = 2**64  # torch.Generator.manual_seed accepts 0..2**64 - 1


def stream_seed(seed: int, offset: int = 0) -> int:
    """``(seed + offset) mod 2**64``: the seed of one random stream (``seed`` any integer, numpy
    integers included; bools and floats raise TypeError)."""
    if isinstance(seed, bool):
        raise TypeError("seed must be an integer, got bool")
    return (operator.index(seed) + operator.index(offset)) % _MOD


def torch_generator(seed: int, offset: int = 0, device: str | torch.device = "cpu") -> torch.Generator:
    """A ``torch.Generator`` on ``device`` seeded with :func:`stream_seed` ``(seed, offset)``."""
    return torch.Generator(device=device).manual_seed(stream_seed(seed, offset))
