"""Configuration of the conformal behaviour-prediction module (config section ``conformal``).

``Config.conformal`` is a free dict in :mod:`safeplatoon.config`; :func:`conformal_config`
validates it here and turns any problem into one :class:`~safeplatoon.config.ConfigError` line.
Every field says where its default comes from: ``[paper ...]`` (printed in the paper),
``[SPEC default]`` (fixed by SPEC.md), ``[ours]`` (a choice of this package).
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from ..config import Config, ConfigError, ScenarioConfig, format_validation_error


class ConformalConfig(BaseModel):
    """Predictor networks, their training, the data they are trained on and the conformal step."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    # ---- conformal prediction (paper Sec. III-C.2)
    eps: float = Field(0.01, gt=0, lt=1)  # [paper Sec. IV-A] failure probability eps_con
    # ---- predictor networks (paper Sec. III-C.1, IV-A "fully connected neural networks")
    # "vehicle": one net xi_i per vehicle in range [paper Sec. III-C.1 "for each vehicle"];
    # "type": one net shared by all HDVs and one by all CAVs [SPEC 8 allows it].
    share: Literal["vehicle", "type"] = "vehicle"
    hidden: list[int] = [64, 64]  # [ours] hidden layer widths (paper gives none)
    activation: Literal["tanh", "relu", "silu"] = "tanh"  # [ours] smooth, like the FVD law
    lr: float = Field(1e-3, gt=0)  # [paper Sec. IV-A] Adam learning rate
    batch_size: int = Field(512, ge=1)  # [ours]
    max_epochs: int = Field(100, ge=1)  # [ours]
    patience: int = Field(10, ge=1)  # [ours] epochs without validation improvement, per net
    # ---- data (SPEC 8: rollouts under the training disturbance)
    scenario: ScenarioConfig = ScenarioConfig()  # [SPEC 8] training disturbance by default
    envs: int = Field(40, ge=4)  # [ours] rollouts collected (sized for a few CPU minutes)
    steps: int | None = Field(None, ge=2)  # [SPEC 1] steps per rollout; None = platoon.steps
    # Fractions of the rollouts per split; split by rollout, never by time step [ours].
    train_frac: float = Field(0.6, gt=0, lt=1)  # [ours] network training
    val_frac: float = Field(0.1, gt=0, lt=1)  # [ours] early stopping
    cal_frac: float = Field(0.2, gt=0, lt=1)  # [paper Sec. III-C.1] D_cal
    test_frac: float = Field(0.1, gt=0, lt=1)  # [SPEC 8] held-out coverage check
    seed: int | None = Field(None, ge=0)  # [ours] None = the top-level ``seed``
    # [ours] torch intra-op threads while collecting and training (restored afterwards): these
    # tensors are tiny, and on a loaded machine 2 threads made an Adam step 25x slower than 1.
    threads: int = Field(1, ge=1)
    # ---- online adaptive conformal inference (Gibbs & Candes 2021), off by default [ours]
    adaptive: bool = False
    aci_gamma: float = Field(0.005, gt=0, lt=1)  # [Gibbs & Candes 2021, Sec. 4] step size
    # [ours] largest adaptive bound (m/s^2); None = a_max - a_min, the trivial bound that covers
    # every outcome (Gibbs & Candes' "whole space" when alpha_t <= 0).
    aci_max_bound: float | None = Field(None, gt=0)
    # ---- figure (paper Fig. 2)
    plot_vehicle: int = Field(1, ge=1)  # [paper Fig. 2] HDV 1
    plot_seconds: float = Field(30.0, gt=0)  # [ours] time span shown

    @field_validator("hidden")
    @classmethod
    def _hidden_ok(cls, v: list[int]) -> list[int]:
        if not v or any(h < 1 for h in v):
            raise ValueError("needs at least one hidden width, each >= 1")
        return v

    @model_validator(mode="after")
    def _fractions(self) -> ConformalConfig:
        total = self.train_frac + self.val_frac + self.cal_frac + self.test_frac
        if abs(total - 1.0) > 1e-6:
            raise ValueError(f"train_frac: train/val/cal/test fractions sum to {total:g}; they must sum to 1")
        return self


# ``--quick``: seconds instead of minutes (tests, smoke runs) [ours].
QUICK: dict[str, Any] = {"envs": 8, "steps": 200, "max_epochs": 15, "patience": 5, "hidden": [32, 32]}


def conformal_config(cfg: Config, overrides: dict[str, Any] | None = None) -> ConformalConfig:
    """Validate ``cfg.conformal`` (plus ``overrides``) or raise a one-line ConfigError."""
    data = dict(cfg.conformal)
    data.update(overrides or {})
    try:
        return ConformalConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, prefix="conformal")) from None
