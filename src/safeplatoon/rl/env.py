"""Batched multi-agent environment over the simulator (Dec-POMDP of paper Sec. III-A).

:class:`PlatoonVecEnv` steps ``num_envs`` platoons at once; the agents are the CAVs. It is the
fast path used for training; :mod:`safeplatoon.rl.pettingzoo_env` wraps one platoon in the
PettingZoo ``ParallelEnv`` API for other tools.

Observation of CAV ``j`` (``mappo.observation``), for every slot of its communication window
``(s - s_ref, v - v_ref)`` masked to 0 on padded slots, the slot mask, the ego's preceding-vehicle
velocity ``v_{j-1} - v_ref``, and a one-hot agent id. The centralised critic's state is
``(s - s_ref, v - v_ref)`` of every follower and ``v_0 - v_ref``. The reference:

- ``paper`` [SPEC default, section 5]: the fixed equilibrium, ``(s_ref, v_ref) = (s*, v*)``. A
  platoon cruising at another speed is out of the training distribution.
- ``relative`` [ours]: the current traffic state. The actor's ``v_ref`` is the mean velocity of
  the vehicles in its window (what it observes; the head vehicle 0 is never a slot, its velocity
  enters as the predecessor velocity of vehicle 1 when that is the ego), and ``s_ref =
  s_eq(v_ref) = s* + T_h (v_ref - v*)``, the spacing of the CAV's *own* constant-time-headway rule
  through ``(s*, v*)`` (``mappo.relative_headway`` = ``T_h``): the CAV does not know the HDV model
  (paper Sec. II-A), so the equilibrium spacing at another speed cannot be the HDVs' own. The
  critic (CTDE: it may use the truth) takes ``v_ref`` = the mean velocity of the whole platoon,
  head included, and the same ``s_eq``. Shifting every vehicle by ``(T_h dv, dv)`` (e.g. from
  ``(s*, v*)`` to another point ``(s_eq(v'), v')`` of the rule) leaves both unchanged. The paper's
  reward needs no counterpart: it references no ``v*`` (relative velocities to the predecessor, time
  headway, TTC; :func:`safeplatoon.loop.metrics.reward`).
- ``predecessor`` [ours]: as ``relative``, but the actor's ``v_ref`` is the velocity of the
  vehicle the CAV follows, ``v_{j-1}`` (always observed), and the critic's the head's ``v_0``: the
  speed the platoon is asked to follow. Under ``relative`` the window mean also holds the CAV's own
  followers, so on a slow-down the reference lags behind the predecessor by the followers' speed
  (measured: the candidate M2 settled about 1 m/s above its predecessor on a 3 m/s ramp down and
  closed in on it); the predecessor's velocity has no such feedback.
- ``neighbours`` [ours]: the reference of ``predecessor``, but a fixed window of ``r`` relative
  slots ahead and behind (present, CAV/HDV, spacing and velocity deviations) instead of the whole
  window, and no agent id; the critic reads one row per vehicle through a masked pooling. The same
  input exists for any ``n`` and any CAV positions (:mod:`safeplatoon.rl.neighbours`).

Driver populations (``cfg.drivers``) are redrawn by the simulator at every episode reset; with
``cfg.v2v`` on, the actors' observations and the views (safety layer, predictors) come from the
:class:`~safeplatoon.loop.observation.ObservationFilter`'s observed state, reset with each episode,
while the reward, the collision check and the critic's state use the truth.

Training mix (``cfg.train_mix``, :mod:`safeplatoon.config.train_mix`): ``paper`` (default) builds the
scenario of ``cfg.scenario`` as before; ``robust`` (when no ``scenario`` is passed) builds a
:class:`~safeplatoon.rl.mixture.MixtureScenario` and feeds the simulator the mix's driver
populations; both are redrawn per environment at every episode reset
(:meth:`Scenario.begin_episodes`, a no-op for the other scenarios).

Episodes last ``platoon.steps`` steps; a collision of a vehicle at or behind the first CAV
*terminates* the episode, reaching the step limit *truncates* it. Finished environments reset
automatically; the observation and state they finished in are returned in ``final_obs`` /
``final_state`` so that a truncated episode can be bootstrapped from its last state.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..config import OBSERVATION_KINDS, Config, ConfigError, ObservationKind
from ..loop.metrics import reward
from ..loop.observation import make_observation_filter
from ..loop.view import CAVView, Layout, make_view
from ..platoon.scenarios import Scenario, make_scenario
from ..platoon.simulator import DTYPES, PlatoonSimulator, PlatoonState
from .mixture import MixtureScenario, build_training_mix
from .neighbours import STATE_FEATURES, neighbour_observation, neighbour_state
from .neighbours import obs_dim as neighbour_obs_dim


@dataclass
class EnvStep:
    obs: Tensor  # (E, m, obs_dim) float32, after auto-reset
    state: Tensor  # (E, state_dim) float32, after auto-reset
    view: CAVView  # what the CAVs see now (after auto-reset)
    reward: Tensor  # (E,) shared team reward of the transition
    reward_global: Tensor
    reward_local: Tensor
    terminated: Tensor  # (E,) bool: collision
    truncated: Tensor  # (E,) bool: step limit
    final_obs: Tensor  # (E, m, obs_dim): observation reached by the transition (pre-reset)
    final_state: Tensor  # (E, state_dim)
    collision: Tensor  # (E,) bool


def equilibrium_spacing(v: Tensor, s_star: float, v_star: float, headway: float) -> Tensor:
    """``s_eq(v) = s* + T_h (v - v*)``: the CAV's constant-time-headway spacing rule through the
    paper's equilibrium (module docstring, ``relative``)."""
    return s_star + headway * (v - v_star)


def observation(
    layout: Layout, view: CAVView, s_star: float, v_star: float, kind: ObservationKind = "paper",
    headway: float = 1.1, neighbours: int = 3,
) -> Tensor:
    """Actor observations ``(B, m, 2W + W + 1 + m)`` of ``kind`` (see module docstring);
    ``(B, m, 2 + 8 neighbours)`` for ``neighbours``
    (:func:`~safeplatoon.rl.neighbours.neighbour_observation`)."""
    if kind == "neighbours":
        return neighbour_observation(layout, view, s_star, v_star, headway, neighbours)
    mask = layout.mask.to(view.s.dtype).expand_as(view.s)
    e = layout.ego_slot
    if kind == "paper":
        ds = (view.s - s_star) * mask
        dv = (view.v - v_star) * mask
        vp = view.v_prev[..., e : e + 1] - v_star
    elif kind in ("relative", "predecessor"):
        if kind == "relative":
            v_ref = (view.v * mask).sum(-1, keepdim=True) / mask.sum(-1, keepdim=True)  # (B, m, 1)
        else:
            v_ref = view.v_prev[..., e : e + 1]  # v_{j-1}, (B, m, 1)
        s_ref = equilibrium_spacing(v_ref, s_star, v_star, headway)
        ds = (view.s - s_ref) * mask
        dv = (view.v - v_ref) * mask
        vp = view.v_prev[..., e : e + 1] - v_ref
    else:
        raise ConfigError(f"field 'mappo.observation': got {kind!r}; allowed: {', '.join(OBSERVATION_KINDS)}")
    B = view.s.shape[0]
    agent = torch.eye(layout.m, dtype=view.s.dtype).expand(B, layout.m, layout.m)
    return torch.cat([ds, dv, mask, vp, agent], dim=-1).float()


def global_state(
    st: PlatoonState, s_star: float, v_star: float, kind: ObservationKind = "paper", headway: float = 1.1,
    is_cav: Tensor | None = None, pad: int | None = None,
) -> Tensor:
    """The critic's state ``(B, 2n + 1)`` of ``kind`` (see module docstring); for ``neighbours``
    ``(B, 5 pad)`` rows of the vehicles ``is_cav (n,)`` describes, padded to ``pad`` (default n)
    (:func:`~safeplatoon.rl.neighbours.neighbour_state`)."""
    if kind == "neighbours":
        if is_cav is None:
            raise ValueError("the neighbours state needs is_cav")
        return neighbour_state(st, is_cav, s_star, v_star, headway, st.s.shape[1] if pad is None else pad)
    if kind == "paper":
        return torch.cat([st.s - s_star, st.v - v_star], dim=1).float()
    if kind not in ("relative", "predecessor"):
        raise ConfigError(f"field 'mappo.observation': got {kind!r}; allowed: {', '.join(OBSERVATION_KINDS)}")
    v_ref = st.v.mean(dim=1, keepdim=True) if kind == "relative" else st.v[:, :1]
    s_ref = equilibrium_spacing(v_ref, s_star, v_star, headway)
    return torch.cat([st.s - s_ref, st.v - v_ref], dim=1).float()


class PlatoonVecEnv:
    """``num_envs`` independent platoons under one scenario (default: training disturbance)."""

    def __init__(
        self, cfg: Config, num_envs: int, seed: int = 0, scenario: Scenario | None = None,
        observation: ObservationKind | None = None, headway: float | None = None,
    ):
        """``observation`` / ``headway``: the observation kind and its ``T_h`` (default: the config's
        ``mappo.observation`` / ``mappo.relative_headway``)."""
        self.cfg = cfg
        self.obs_kind: ObservationKind = cfg.mappo.observation if observation is None else observation
        self.headway = cfg.mappo.relative_headway if headway is None else headway
        self.pc = cfg.platoon
        self.E = num_envs
        mix = None if scenario is not None else build_training_mix(cfg, num_envs, seed, DTYPES[self.pc.dtype])
        self.sim = PlatoonSimulator(
            self.pc, num_envs, seed=seed, drivers=cfg.drivers,
            hdv_source=None if mix is None else mix.population,
        )
        self.obs_filter = make_observation_filter(
            cfg.v2v, num_envs, self.pc.n, seed=seed, dtype=self.sim.dtype
        )
        if scenario is not None:
            self.scenario = scenario
        elif mix is not None:
            self.scenario = mix.scenario(self.sim.generator, self.sim.dtype)
        else:
            self.scenario = make_scenario(
                cfg.scenario, self.pc, num_envs, generator=self.sim.generator, dtype=self.sim.dtype
            )
        self._mix = mix
        self.layout = Layout.from_config(self.pc)
        self.m = self.layout.m
        self.neighbours = cfg.mappo.neighbours
        # the critic's padding (neighbours): a layout group pads to the largest n of its training run
        self.state_pad = self.pc.n
        if self.obs_kind == "neighbours":
            self.obs_dim = neighbour_obs_dim(self.neighbours)
            self.state_dim = STATE_FEATURES * self.state_pad
        else:
            self.obs_dim = 3 * self.layout.W + 1 + self.m
            self.state_dim = 2 * self.pc.n + 1
        self.t = torch.zeros(num_envs, dtype=torch.long)
        self.first = self.pc.first_cav

    def _obs(self, st: PlatoonState) -> tuple[Tensor, Tensor, CAVView]:
        """Observations, critic state and view at the true state ``st``: the view comes from
        ``st`` itself, or (V2V on) from the filter's current observed state of it."""
        seen = st if self.obs_filter is None or self.obs_filter.observed is None else self.obs_filter.observed
        view = make_view(self.layout, seen, self.pc.dt)
        pc, kind, h = self.pc, self.obs_kind, self.headway
        return (
            observation(self.layout, view, pc.s_star, pc.v_star, kind, h, self.neighbours),
            global_state(st, pc.s_star, pc.v_star, kind, h, self.sim.is_cav, self.state_pad),
            view,
        )

    def component(self) -> Tensor:
        """``(E,)`` long: the training-mix component of each environment's current episode
        (:data:`safeplatoon.rl.mixture.PAPER`, ``BRAKE``, ...; all 0 = ``PAPER`` without a robust mix)."""
        if isinstance(self.scenario, MixtureScenario):
            return self.scenario.params["component"].clone()
        return torch.zeros(self.E, dtype=torch.long)

    def extra_state(self) -> dict[str, object]:
        """What a resume needs beyond the simulator's state and generator: the drawn drivers and
        the observation filter (both empty / None by default)."""
        out: dict[str, object] = {
            "drivers": self.sim.drivers_state(),
            "v2v": None if self.obs_filter is None else self.obs_filter.state_dict(),
        }
        if isinstance(self.scenario, MixtureScenario):  # robust training mix only
            out["train_mix"] = self.scenario.state_dict()
        return out

    def load_extra_state(self, sd: dict[str, object]) -> None:
        self.sim.load_drivers_state(sd.get("drivers") or {})  # type: ignore[arg-type]
        if self.obs_filter is not None and sd.get("v2v") is not None:
            self.obs_filter.load_state_dict(sd["v2v"])  # type: ignore[arg-type]
        if isinstance(self.scenario, MixtureScenario) and sd.get("train_mix") is not None:
            self.scenario.load_state_dict(sd["train_mix"])  # type: ignore[arg-type]

    def reset(self) -> tuple[Tensor, Tensor, CAVView]:
        st = self.sim.reset(v0=self.scenario.initial_head_velocity())
        self.scenario.begin_episodes(None, st.k)
        if isinstance(self.scenario, MixtureScenario):
            self.scenario.start_episodes(st, None)  # off-equilibrium starts (train_mix.start_prob)
        if self.obs_filter is not None:
            self.obs_filter.reset(st)
        self.t.zero_()
        return self._obs(st)

    def step(self, u: Tensor) -> EnvStep:
        """Apply CAV accelerations ``u (E, m)`` (clipped to the physical bounds by the simulator)."""
        st = self.sim.step(u.detach().to(self.sim.dtype), self.scenario)
        self.t += 1
        r, rg, rl = reward(st, self.pc, self.cfg.reward)
        collision = (st.s[:, self.first - 1 :] <= 0).any(dim=1)
        truncated = (self.t >= self.pc.steps) & ~collision
        done = collision | truncated
        if self.obs_filter is not None:
            self.obs_filter.observe(st)
        final_obs, final_state, view = self._obs(st)
        obs, state = final_obs, final_state  # no environment reset: the next observation is this one
        if bool(done.any()):
            self.sim.reset(mask=done, v0=self.scenario.initial_head_velocity())
            self.scenario.begin_episodes(done, self.sim.state.k)
            if isinstance(self.scenario, MixtureScenario):
                self.scenario.start_episodes(self.sim.state, done)
            if self.obs_filter is not None:
                self.obs_filter.reset(self.sim.state, mask=done)
            self.t = torch.where(done, torch.zeros_like(self.t), self.t)
            obs, state, view = self._obs(self.sim.state)
        return EnvStep(
            obs,
            state,
            view,
            r.float(),
            rg.float(),
            rl.float(),
            collision,
            truncated,
            final_obs,
            final_state,
            collision,
        )
