"""Config field ``mappo.layouts``: the platoon layouts a layout-agnostic policy trains over.

Only the pydantic model lives here, so that :mod:`safeplatoon.config` can import it; the drawing is
:func:`safeplatoon.rl.layouts.draw_layouts`.

Training splits its ``mappo.envs`` environments into ``groups`` layout groups of equal size; each
group is one batched :class:`~safeplatoon.rl.env.PlatoonVecEnv` of ``n`` vehicles (uniform in
``n..n_max``) with ``cavs`` CAVs at positions drawn uniformly (distinct layouts, drawn once per run
from the run's seed). The CAV count is the same in every group in this version: the rollout
buffer and the actions keep one shape (``m`` agents); the actor's input and the critic do not
depend on ``n`` or on the positions (``mappo.observation: neighbours``), the views are padded to
the largest window.
"""

from __future__ import annotations

import math

from pydantic import BaseModel, ConfigDict, Field, model_validator


class LayoutsConfig(BaseModel):
    """``n`` vehicles, ``cavs`` CAVs at uniformly drawn positions, ``groups`` distinct layouts."""

    model_config = ConfigDict(extra="forbid")

    n: int = Field(7, ge=2, le=200)  # [paper Sec. IV] vehicles behind the head (the smallest n)
    n_max: int | None = Field(None, ge=2, le=200)  # [ours] the largest n drawn; None = n
    cavs: int = Field(2, ge=1)  # [paper Sec. IV] CAVs per layout (2 of 7: about 30 % penetration)
    # [ours] layout groups, each a batched env (the one Python loop of a step is over them)
    groups: int = Field(4, ge=1, le=64)

    @property
    def largest(self) -> int:
        """The largest ``n`` a group may draw."""
        return self.n if self.n_max is None else self.n_max

    @model_validator(mode="after")
    def _check(self) -> LayoutsConfig:
        if self.n_max is not None and self.n_max < self.n:
            raise ValueError(f"n_max: {self.n_max} below n={self.n}; allowed: {self.n}..200 or null")
        if self.cavs > self.n:
            raise ValueError(f"cavs: {self.cavs} CAVs in a platoon of n={self.n}; allowed: 1..{self.n}")
        most = sum(math.comb(k, self.cavs) for k in range(self.n, self.largest + 1))
        if self.groups > most:
            raise ValueError(
                f"groups: {self.groups} distinct layouts of {self.cavs} CAVs in {self.n}..{self.largest} "
                f"vehicles do not exist; allowed: 1..{min(most, 64)}")
        return self
