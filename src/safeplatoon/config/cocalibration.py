"""Settings of closed-loop calibration (``safeplatoon cocalibrate``): calibrate the conformal
predictor on the deployed policy, retrain the policy with it, repeat
(:mod:`safeplatoon.evaluation.cocalibration`).

A model of its own, not a section of :class:`~safeplatoon.config.Config`: every config is recorded
in full by the checkpoints, predictors and results the library writes, so a new section would
change every one of them. The command records these settings in its ``rounds.json``.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

# [ours] the most rounds one run may plan (each trains a policy: about 90 s of CPU at the paper
# budget on the 2-core machine)
MAX_ROUNDS = 20


class CocalibrationConfig(BaseModel):
    """How closed-loop calibration iterates and measures (module docstring)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    # [ours] rounds after round 0 (each: calibrate on the last policy, retrain, measure)
    rounds: int = Field(3, ge=1, le=MAX_ROUNDS)
    # [issue: "until C changes by less than 5 % between rounds"] stop once |C_r - C_{r-1}| <
    # rel_tol * C_{r-1}
    rel_tol: float = Field(0.05, gt=0, lt=1)
    # [ours] True: refit the predictor nets each round (warm-started from the last round's) and
    # calibrate C on held-out rollouts of the same data; False: keep the nets, recalibrate only C
    # on the new rollouts (all but the test split). Refitting is the default: the nets of a
    # predictor fitted on M1 CAVs predict a learned policy's CAVs badly, so C stays large without
    # it (the shipped default.pt's CAV nets on M5: measured in data/predictors/README.md).
    refit: bool = True
    # [ours] how a round's C follows from its calibration: "replace" (C_r = the quantile on
    # pi_{r-1}'s rollouts, plain iteration) or "ratchet" (C_r = max(C_{r-1}, that quantile): C never
    # falls, so the sequence is monotone and bounded by a_max - a_min and stops once it rises by
    # less than rel_tol). "replace" stays the default: measured on M5 at the paper budget it
    # oscillated (C 0.556, 0.473, 0.563, 0.528, 0.562) and the policies trained after a fall were
    # under-covered (0.970, 0.984), while every round whose C had risen covered >= 0.99
    update: Literal["replace", "ratchet"] = "replace"
    # [ours] fresh rollouts the coverage of each round is measured on: the measurement of
    # data/predictors/README.md ("coverage on M5": 40 x 1000 steps of the training disturbance)
    coverage_envs: int = Field(40, ge=1, le=10_000)
    # None = platoon.steps; at most 100 x the paper's 1000 steps [ours, as regions' MAX_REGION_STEPS]
    coverage_steps: int | None = Field(None, ge=2, le=100_000)
    # [ours] their seed: evaluation.uncertainty.COVERAGE_SEED, never a calibration seed
    coverage_seed: int = Field(777, ge=0, le=2**63 - 1)
