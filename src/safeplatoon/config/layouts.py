"""Config field ``mappo.layouts``: the platoon layouts a layout-agnostic policy trains over.

Only the pydantic model lives here, so that :mod:`safeplatoon.config` can import it; the drawing is
:func:`safeplatoon.rl.layouts.draw_layouts`.

Training splits its ``mappo.envs`` environments into ``groups`` layout groups of equal size; each
group is one batched :class:`~safeplatoon.rl.env.PlatoonVecEnv` of ``n`` vehicles (uniform in
``n..n_max``) with a CAV count uniform in ``cavs..cavs_max`` at positions drawn uniformly
(distinct layouts, drawn once per run from the run's seed). The actor's input and the critic do
not depend on ``n``, the count or the positions (``mappo.observation: neighbours``); the rollout
pads the agents to the largest count (masked out of the loss and the normaliser) and the views to
the largest window.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator


class LayoutsConfig(BaseModel):
    """``n`` vehicles, ``cavs`` CAVs at uniformly drawn positions, ``groups`` distinct layouts."""

    model_config = ConfigDict(extra="forbid")

    n: int = Field(7, ge=2, le=200)  # [paper Sec. IV] vehicles behind the head (the smallest n)
    n_max: int | None = Field(None, ge=2, le=200)  # [ours] the largest n drawn; None = n
    cavs: int = Field(2, ge=1)  # [paper Sec. IV] CAVs per layout (2 of 7: about 30 % penetration)
    cavs_max: int | None = Field(None, ge=1)  # [ours] the largest CAV count drawn; None = cavs
    # [ours] layout groups, each a batched env (the one Python loop of a step is over them)
    groups: int = Field(4, ge=1, le=64)
    # [ours] advantage normalisation over the whole batch (MAPPO's) or within each layout group:
    # layouts differ in their return scale (a CAV right behind the head: ~16x lower, measured with
    # M1 on the 21 two-CAV placements of n = 7), so one normalisation lets them dominate the update
    adv_norm: Literal["batch", "group"] = "batch"

    @property
    def largest(self) -> int:
        """The largest ``n`` a group may draw."""
        return self.n if self.n_max is None else self.n_max

    @property
    def most_cavs(self) -> int:
        """The largest CAV count a group may draw."""
        return self.cavs if self.cavs_max is None else self.cavs_max

    @model_validator(mode="after")
    def _check(self) -> LayoutsConfig:
        if self.n_max is not None and self.n_max < self.n:
            raise ValueError(f"n_max: {self.n_max} below n={self.n}; allowed: {self.n}..200 or null")
        if self.cavs > self.n:
            raise ValueError(f"cavs: {self.cavs} CAVs in a platoon of n={self.n}; allowed: 1..{self.n}")
        if self.cavs_max is not None and not self.cavs <= self.cavs_max <= self.n:
            raise ValueError(
                f"cavs_max: {self.cavs_max} outside cavs..n; allowed: {self.cavs}..{self.n} or null")
        most = sum(math.comb(k, c) for k in range(self.n, self.largest + 1)
                   for c in range(self.cavs, self.most_cavs + 1))
        if self.groups > most:
            raise ValueError(
                f"groups: {self.groups} distinct layouts of {self.cavs}..{self.most_cavs} CAVs in "
                f"{self.n}..{self.largest} vehicles do not exist; allowed: 1..{min(most, 64)}")
        return self
