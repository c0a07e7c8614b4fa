"""Config field ``mappo.layouts``: the platoon layouts a layout-agnostic policy trains over.

Only the pydantic model lives here, so that :mod:`safeplatoon.config` can import it; the drawing is
:func:`safeplatoon.rl.layouts.draw_layouts`.

Training splits its ``mappo.envs`` environments into ``groups`` layout groups of equal size; each
group is one batched :class:`~safeplatoon.rl.env.PlatoonVecEnv` of ``n`` vehicles with ``cavs``
CAVs at positions drawn uniformly (distinct placements, drawn once per run from the run's seed).
The CAV count and ``n`` are the same in every group in this version: the rollout buffer, the
actions and the views keep one shape (``m`` agents, windows of ``2 n - 1`` slots); the actor's
input and the critic do not depend on either (``mappo.observation: neighbours``).
"""

from __future__ import annotations

import math

from pydantic import BaseModel, ConfigDict, Field, model_validator


class LayoutsConfig(BaseModel):
    """``n`` vehicles, ``cavs`` CAVs at uniformly drawn positions, ``groups`` distinct layouts."""

    model_config = ConfigDict(extra="forbid")

    n: int = Field(7, ge=2, le=200)  # [paper Sec. IV] vehicles behind the head of every layout
    cavs: int = Field(2, ge=1)  # [paper Sec. IV] CAVs per layout (2 of 7: about 30 % penetration)
    # [ours] layout groups, each a batched env (the one Python loop of a step is over them)
    groups: int = Field(4, ge=1, le=64)

    @model_validator(mode="after")
    def _check(self) -> LayoutsConfig:
        if self.cavs > self.n:
            raise ValueError(f"cavs: {self.cavs} CAVs in a platoon of n={self.n}; allowed: 1..{self.n}")
        most = math.comb(self.n, self.cavs)
        if self.groups > most:
            raise ValueError(
                f"groups: {self.groups} distinct layouts of {self.cavs} CAVs in {self.n} vehicles do not "
                f"exist; allowed: 1..{min(most, 64)}")
        return self
