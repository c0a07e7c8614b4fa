"""Training over platoon layouts (``mappo.layouts``, :mod:`safeplatoon.config.layouts`) [ours].

:func:`draw_layouts` draws ``groups`` distinct layouts (``n`` uniform in ``n..n_max``, the CAV
positions uniform over ``1..n``, from the run's seed); :class:`LayoutMixEnv` runs one batched
:class:`~safeplatoon.rl.env.PlatoonVecEnv` per placement, ``mappo.envs / groups`` environments
each, and presents them to the trainer as one environment of ``mappo.envs``: every tensor is the
groups' tensors concatenated along the batch, in group order. The one Python loop of a step is
over the (few) groups; inside a group everything is batched. The simulator holds one CAV set per
batch, which is why a layout belongs to a group and not to each environment.

The views of the groups are concatenated too, each padded with zero slots to the window of the
largest ``n`` (the ego in the same column), under the layout of a platoon of that size: no layer
reads them as they are; the layer of a layered any-layout method
(:class:`~safeplatoon.marl.safety_head.AnyLayoutSafetyHead`) crops each group's rows back to its own
window and CAVs (the trainer refuses a layered paper method with ``mappo.layouts``). Group ``g``'s
environment is seeded ``derive_seed(seed, "layouts", g)``.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..config import Config, ObservationKind
from ..config.layouts import LayoutsConfig
from ..loop.view import CAVView, Layout
from ..platoon.population import derive_seed
from ..platoon.simulator import PlatoonState
from .env import EnvStep, PlatoonVecEnv
from .neighbours import STATE_FEATURES

_MAX_TRIES = 10_000  # draws of a placement before giving up on finding a new distinct one


def draw_layouts(lc: LayoutsConfig, seed: int) -> list[tuple[int, list[int]]]:
    """``lc.groups`` distinct layouts ``(n, sorted CAV positions)``: ``n`` uniform in
    ``lc.n..lc.largest``, a count uniform in ``lc.cavs..lc.most_cavs``, positions uniform in
    ``1..n``."""
    gen = torch.Generator().manual_seed(derive_seed(seed, "layouts"))
    out: list[tuple[int, list[int]]] = []
    for _ in range(_MAX_TRIES):
        n = lc.n if lc.n_max is None else int(torch.randint(lc.n, lc.n_max + 1, (1,), generator=gen))
        m = (lc.cavs if lc.cavs_max is None
             else int(torch.randint(lc.cavs, lc.cavs_max + 1, (1,), generator=gen)))
        pick = (n, sorted(int(i) + 1 for i in torch.randperm(n, generator=gen)[:m]))
        if pick not in out:
            out.append(pick)
            if len(out) == lc.groups:
                return out
    raise RuntimeError(f"found {len(out)} of {lc.groups} distinct layouts")  # the config forbids this


class _Generators:
    """The groups' generators as one: ``get_state`` stacks their states, ``set_state`` splits."""

    def __init__(self, envs: list[PlatoonVecEnv]) -> None:
        self._envs = envs

    def get_state(self) -> Tensor:
        return torch.stack([e.sim.generator.get_state() for e in self._envs])

    def set_state(self, state: Tensor) -> None:
        for e, s in zip(self._envs, state, strict=True):
            e.sim.generator.set_state(s.clone())


class _Sims:
    """What the trainer reads of ``env.sim``: the concatenated state (each group's vehicles padded
    with zero columns to the largest ``n``), the generators, the dtype."""

    def __init__(self, envs: list[PlatoonVecEnv]) -> None:
        self._envs = envs
        self.generator = _Generators(envs)
        self.dtype = envs[0].sim.dtype

    @property
    def state(self) -> PlatoonState:
        sts = [e.sim.state for e in self._envs]
        n = max(s.s.shape[1] for s in sts)

        def cat(xs: list[Tensor], width: int) -> Tensor:
            return torch.cat([torch.nn.functional.pad(x, (0, width - x.shape[1])) for x in xs])

        return PlatoonState(cat([s.s for s in sts], n), cat([s.v for s in sts], n + 1),
                            cat([s.a for s in sts], n + 1), sts[0].k)

    @state.setter
    def state(self, st: PlatoonState) -> None:
        for e, lo, hi in _spans(self._envs):
            e.sim.state = _rows(st, lo, hi, e.pc.n).clone()


def _rows(st: PlatoonState, lo: int, hi: int, n: int) -> PlatoonState:
    """Environments ``lo..hi-1`` of a padded state, cropped to their ``n`` vehicles."""
    return PlatoonState(st.s[lo:hi, :n], st.v[lo:hi, : n + 1], st.a[lo:hi, : n + 1], st.k)


def _spans(envs: list[PlatoonVecEnv]) -> list[tuple[PlatoonVecEnv, int, int]]:
    out, lo = [], 0
    for e in envs:
        out.append((e, lo, lo + e.E))
        lo += e.E
    return out


def _pad_agents(x: Tensor, m: int) -> Tensor:
    """``x (B, m_g, ...)`` with zero agents appended up to ``m``."""
    if x.shape[1] == m:
        return x
    return torch.cat([x, x.new_zeros(x.shape[0], m - x.shape[1], *x.shape[2:])], dim=1)


def _cat_view(views: list[CAVView], layout: Layout) -> CAVView:
    """The views concatenated along the batch, each padded with zero slots to ``layout``'s window
    (the ego slot in one column) and with zero agents to its ``m``."""

    def pad(x: Tensor, lay: Layout) -> Tensor:
        left, right = layout.ahead - lay.ahead, layout.behind - lay.behind
        x = torch.nn.functional.pad(x, (left, right)) if left or right else x
        return _pad_agents(x, layout.m)

    fields = ("s", "v", "v_prev", "a_last")
    s, v, vp, a = (torch.cat([pad(getattr(x, f), x.layout) for x in views]) for f in fields)
    return CAVView(layout, s, v, vp, a, views[0].k, views[0].dt)


class LayoutMixEnv:
    """``num_envs`` platoons in ``groups`` layout groups (module docstring)."""

    def __init__(
        self, cfg: Config, num_envs: int, seed: int = 0, layouts: LayoutsConfig | None = None,
        observation: ObservationKind | None = None, headway: float | None = None,
    ) -> None:
        """``layouts`` / ``observation`` / ``headway``: default the config's ``mappo`` fields."""
        lc = cfg.mappo.layouts if layouts is None else layouts
        if lc is None:
            raise ValueError("LayoutMixEnv needs mappo.layouts")
        self.layouts = draw_layouts(lc, seed)
        per = num_envs // lc.groups
        self.envs: list[PlatoonVecEnv] = []
        for g, (n, cavs) in enumerate(self.layouts):
            pc = cfg.platoon.model_copy(update={"n": n, "cavs": cavs, "hdv_params": {}})
            gcfg = cfg.model_copy(update={"platoon": pc})
            env = PlatoonVecEnv(gcfg, per, seed=derive_seed(seed, "layouts", g), observation=observation,
                                headway=headway)
            env.state_pad = lc.largest  # every group's critic rows padded to the largest n
            env.state_dim = STATE_FEATURES * lc.largest
            self.envs.append(env)
        e0 = self.envs[0]
        self.cfg, self.E, self.pc = cfg, num_envs, e0.pc
        self.obs_kind = e0.obs_kind
        self.m = max(e.m for e in self.envs)  # agents padded to the largest count
        # which agents of each environment are CAVs (the rest is padding), (E, m)
        self.agent_mask = torch.cat([(torch.arange(self.m) < e.m).expand(e.E, self.m) for e in self.envs])
        # the window of the largest platoon and the largest count: the views' common shape
        self.layout = Layout.from_config(
            cfg.platoon.model_copy(update={"n": lc.largest, "cavs": list(range(1, self.m + 1))}))
        self.obs_dim, self.state_dim = e0.obs_dim, e0.state_dim
        self.sim = _Sims(self.envs)

    @property
    def t(self) -> Tensor:
        return torch.cat([e.t for e in self.envs])

    @t.setter
    def t(self, t: Tensor) -> None:
        for e, lo, hi in _spans(self.envs):
            e.t = t[lo:hi].clone()

    def _join(self, parts: list[tuple[Tensor, Tensor, CAVView]]) -> tuple[Tensor, Tensor, CAVView]:
        return (torch.cat([_pad_agents(p[0], self.m) for p in parts]), torch.cat([p[1] for p in parts]),
                _cat_view([p[2] for p in parts], self.layout))

    def _obs(self, st: PlatoonState) -> tuple[Tensor, Tensor, CAVView]:
        parts = []
        for e, lo, hi in _spans(self.envs):
            parts.append(e._obs(_rows(st, lo, hi, e.pc.n)))
        return self._join(parts)

    def reset(self) -> tuple[Tensor, Tensor, CAVView]:
        return self._join([e.reset() for e in self.envs])

    def step(self, u: Tensor) -> EnvStep:
        steps = [e.step(u[lo:hi, : e.m]) for e, lo, hi in _spans(self.envs)]
        fields = [f for f in EnvStep.__dataclass_fields__ if f != "view"]
        padded = ("obs", "final_obs")
        cat = {f: torch.cat([_pad_agents(getattr(s, f), self.m) if f in padded else getattr(s, f)
                             for s in steps]) for f in fields}
        return EnvStep(view=_cat_view([s.view for s in steps], self.layout), **cat)

    def component(self) -> Tensor:
        """``(E,)`` long: :meth:`PlatoonVecEnv.component` of every group's environments, in order."""
        return torch.cat([e.component() for e in self.envs])

    def extra_state(self) -> dict[str, object]:
        """The groups' :meth:`PlatoonVecEnv.extra_state` under ``drivers.groups`` when any holds
        something (the trainer stores ``extra`` only then), else the empty default."""
        per = [e.extra_state() for e in self.envs]
        if any(x.get("drivers") or x.get("v2v") is not None or "train_mix" in x for x in per):
            return {"drivers": {"groups": {str(g): x for g, x in enumerate(per)}}, "v2v": None}
        return {"drivers": {}, "v2v": None}

    def load_extra_state(self, sd: dict[str, object]) -> None:
        groups = (sd.get("drivers") or {}).get("groups")  # type: ignore[union-attr]
        if groups:
            for g, e in enumerate(self.envs):
                e.load_extra_state(groups[str(g)])
