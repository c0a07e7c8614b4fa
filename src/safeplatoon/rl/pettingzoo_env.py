"""PettingZoo ``ParallelEnv`` over one platoon (agents = CAVs), for tools that expect that API.

A thin wrapper over :class:`~safeplatoon.rl.env.PlatoonVecEnv` with one environment; the batched
env stays the fast path. Observations are float32 vectors (see :mod:`safeplatoon.rl.env`), actions
are one acceleration per CAV in ``[a_min, a_max]``; the reward of every agent is the team reward
of paper Eq. (global reward); ``state()`` is the centralised critic's state.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv

from ..config import Config
from .env import PlatoonVecEnv


class PlatoonParallelEnv(ParallelEnv):
    metadata: ClassVar[dict[str, Any]] = {"name": "safeplatoon_v0", "render_modes": []}

    def __init__(self, cfg: Config | None = None) -> None:
        self.cfg = cfg or Config()
        self._vec = PlatoonVecEnv(self.cfg, 1, seed=self.cfg.seed)
        self.possible_agents = [f"cav_{j}" for j in self.cfg.platoon.cavs]
        self.agents: list[str] = []
        pc = self.cfg.platoon
        self._obs_space = spaces.Box(-np.inf, np.inf, shape=(self._vec.obs_dim,), dtype=np.float32)
        self._act_space = spaces.Box(pc.a_min, pc.a_max, shape=(1,), dtype=np.float32)
        self.state_space = spaces.Box(-np.inf, np.inf, shape=(self._vec.state_dim,), dtype=np.float32)
        self._state = np.zeros(self._vec.state_dim, dtype=np.float32)

    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Box:
        return self._act_space

    def _split(self, obs: torch.Tensor) -> dict[str, np.ndarray]:
        o = obs[0].numpy().astype(np.float32)
        return {a: o[j] for j, a in enumerate(self.possible_agents)}

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        if seed is not None:
            self._vec = PlatoonVecEnv(self.cfg, 1, seed=seed)
        obs, state, _ = self._vec.reset()
        self.agents = list(self.possible_agents)
        self._state = state[0].numpy()
        return self._split(obs), {a: {} for a in self.agents}

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        u = torch.tensor(
            [[float(np.asarray(actions[a]).reshape(-1)[0]) for a in self.possible_agents]],
            dtype=torch.float64,
        )
        r = self._vec.step(u)
        done_term, done_trunc = bool(r.terminated[0]), bool(r.truncated[0])
        obs = self._split(r.final_obs)
        self._state = r.final_state[0].numpy()
        rew = {a: float(r.reward[0]) for a in self.agents}
        term = {a: done_term for a in self.agents}
        trunc = {a: done_trunc for a in self.agents}
        infos = {a: {"collision": bool(r.collision[0])} for a in self.agents}
        if done_term or done_trunc:
            self.agents = []
        return obs, rew, term, trunc, infos

    def state(self) -> np.ndarray:
        return self._state.copy()
