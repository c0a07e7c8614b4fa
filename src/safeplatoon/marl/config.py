"""The ``mappo`` config section (:class:`MAPPOConfig`); the trained methods are in
:mod:`safeplatoon.methods`.

Every field says where its default comes from: ``[paper IV-A]`` (the paper's MARL training
settings), ``[SPEC default]`` (SPEC.md section 5), ``[MAPPO]`` (Yu et al. 2022, "The Surprising
Effectiveness of PPO in Cooperative Multi-Agent Games", for what the paper does not say) or
``[ours]``.

Budget and episode counting: an *episode* is ``platoon.steps`` (1000) steps of one environment.
``episodes`` counts episodes over **all** parallel environments together, so the budget is
``episodes * platoon.steps`` environment transitions (450 x 1000 = 450,000 for the paper),
whatever ``envs`` is. Each PPO update consumes ``batch_size`` transitions (``batch_size / envs``
steps of each environment), so a run makes ``ceil(episodes * steps / batch_size)`` updates
(220 for the paper's budget). A collision ends an episode early; the freed steps go to the next
episode (the budget is in transitions, not in finished episodes).
"""

from __future__ import annotations

import math
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from ..config import Config, ConfigError, format_validation_error


class MAPPOConfig(BaseModel):
    """MAPPO hyper-parameters (paper Sec. III-A, IV-A; SPEC.md section 5)."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    # ---- budget and data collection
    episodes: int = Field(450, ge=1)  # [paper IV-A] episodes over all envs (see module docstring)
    envs: int = Field(16, ge=1, le=4096)  # [ours] parallel environments; must divide batch_size
    batch_size: int = Field(2048, ge=2)  # [paper IV-A] transitions (env steps) per PPO update
    # ---- PPO
    actor_lr: float = Field(3e-4, gt=0)  # [paper IV-A]
    critic_lr: float = Field(3e-4, gt=0)  # [paper IV-A]
    lr_decay: Literal["linear", "none"] = "linear"  # [paper IV-A] linear decay to 0 over the run
    # CBF gains' learning rate; they are their own param group in the actor's Adam and decay with
    # it. None = actor_lr [ours].
    cbf_lr: float | None = Field(None, gt=0)
    gamma: float = Field(0.99, gt=0, le=1)  # [SPEC default] discount (paper silent)
    gae_lambda: float = Field(0.95, ge=0, le=1)  # [paper IV-A] "decay factor for the advantage"
    clip: float = Field(0.2, gt=0)  # [paper IV-A] PPO ratio clip epsilon
    epochs: int = Field(10, ge=1)  # [SPEC default] paper's "experience replay buffer size 10"
    minibatches: int = Field(4, ge=1)  # [ours; MAPPO uses 1-4] minibatches per epoch
    value_norm: bool = True  # [MAPPO] ValueNorm (running mean/std of returns, debiased EMA)
    value_norm_beta: float = Field(0.99999, gt=0, lt=1)  # [MAPPO] ValueNorm EMA factor
    adv_norm: bool = True  # [MAPPO] advantage normalisation over the batch
    entropy_coef: float = Field(0.01, ge=0)  # [MAPPO] entropy bonus
    value_coef: float = Field(1.0, gt=0)  # [MAPPO] value_loss_coef
    value_clip: float | None = Field(0.2, gt=0)  # [MAPPO] value clipping (= clip); None = off
    max_grad_norm: float | None = Field(10.0, gt=0)  # [MAPPO] grad-norm clipping; None = off
    adam_eps: float = Field(1e-5, gt=0)  # [MAPPO] opti_eps
    # ---- networks
    hidden: list[int] = Field(default_factory=lambda: [64, 64])  # [MAPPO] hidden_size 64
    activation: Literal["tanh", "relu"] = "tanh"  # [ours] (MAPPO: ReLU; CleanRL: tanh)
    init_log_std: float = 0.0  # [MAPPO] state-independent log-std, std = 1 m/s^2 at start
    obs_norm: bool = True  # [ours/MAPPO feature norm] running mean/std of obs and critic state
    obs_clip: float = Field(10.0, gt=0)  # [ours, CleanRL] clip of normalised inputs
    # ---- predictor
    # conformal predictor file for M3-M5; None = the shipped default (data/predictors/default.pt)
    # [ours: `reproduce --retrain` trains its own and points here]
    predictor_file: str | None = None
    # ---- bookkeeping
    checkpoint_every: int = Field(10, ge=1)  # [ours] updates between checkpoints
    threads: int = Field(1, ge=1, le=64)  # [ours] torch threads (part of the reproducibility)
    intervention_tol: float = Field(1e-3, ge=0)  # [ours] |u_safe| above which a CAV step counts
    tensorboard: bool = True  # [ours] also write TensorBoard events

    @model_validator(mode="after")
    def _check(self) -> MAPPOConfig:
        if self.batch_size % self.envs:
            raise ValueError(
                f"envs: {self.envs} does not divide batch_size {self.batch_size}; "
                "allowed: a divisor of batch_size, e.g. 1, 2, 4, 8, 16"
            )
        if (self.batch_size // self.envs) < 1:
            raise ValueError("envs: more environments than batch_size")
        if self.minibatches > self.batch_size:
            raise ValueError(f"minibatches: at most batch_size ({self.batch_size})")
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ValueError("hidden: a non-empty list of positive layer widths")
        return self

    @property
    def rollout_steps(self) -> int:
        """Steps of each environment per update (``batch_size / envs``)."""
        return self.batch_size // self.envs

    def num_updates(self, episode_steps: int) -> int:
        """PPO updates of the whole run: ``ceil(episodes * episode_steps / batch_size)``."""
        return math.ceil(self.episodes * episode_steps / self.batch_size)


def mappo_config(cfg: Config, overrides: dict[str, Any] | None = None) -> MAPPOConfig:
    """Validate ``cfg.mappo`` (merged with ``overrides``, e.g. CLI flags); one-line errors."""
    data = dict(cfg.mappo)
    data.update({k: v for k, v in (overrides or {}).items() if v is not None})
    try:
        return MAPPOConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, prefix="mappo")) from None
