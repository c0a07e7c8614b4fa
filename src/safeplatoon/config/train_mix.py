"""Config section ``train_mix``: which disturbances the RL environment trains on.

Only the pydantic model lives here, so that :mod:`safeplatoon.config` can import it; the
per-episode draws are in :mod:`safeplatoon.rl.mixture` (:class:`~safeplatoon.rl.mixture.MixtureScenario`,
:class:`~safeplatoon.rl.mixture.PopulationMix`), used by :class:`~safeplatoon.rl.env.PlatoonVecEnv`.

``paper`` (default)  the paper's training disturbance (Sec. IV-A): ``v_0 = v* + w_t``,
                     ``w_t ~ N(0, scenario.head_noise_std^2)``. Nothing below is read, no random
                     number is drawn: training is bit-for-bit what it was.
``robust``           every episode of every environment draws ONE disturbance component with
                     probability ``w_<component> / sum(w)``, its parameters uniformly from the
                     ranges below, and (independently) one driver population with probability
                     ``population_weights[p] / sum``:

==========  ==================================================================================
paper       the paper's random disturbance, as ``paper`` above
brake       head brakes at ``-a`` for ``d`` s from ``t_on``, then ``+a`` for ``d`` s capped at
            ``v*`` (scenario 1's profile); ``a ~ brake_magnitude``, ``d ~ brake_duration``
sine        head acceleration ``A sin(2 pi (t - t_on) / T)`` or, with probability
            ``sine_cos_prob``, ``A cos(...)`` (the zero-mean reading); ``A ~ sine_amplitude``,
            ``T ~ sine_period``
hdv_accel   a uniformly drawn HDV ignores its model and accelerates at ``+a`` for ``d`` s from
            ``t_on`` (scenario 2's event); ``a ~ hdv_magnitude``, ``d ~ hdv_duration``
cruise      the platoon's cruise speed changes: from ``t_on`` the head ramps at ``r`` m/s^2 to
            ``v* + dv`` and holds it; ``dv ~ cruise_delta``, ``r ~ cruise_rate``
==========  ==================================================================================

Off-equilibrium starts (independent of the component): with probability ``start_prob`` an
episode starts with every follower's spacing ``s* + U(-start_spacing, start_spacing)`` and speed
``v_0 + U(-start_velocity, start_velocity)`` instead of the equilibrium, so that the CAVs meet
steady gap errors and closing speeds, which the paper's disturbance (zero-mean white noise on the
head's speed) never holds for long. ``start_prob = 0`` (default) draws nothing.

``t_on ~ onset`` for every event component. Held out (so that evaluation stays unseen): draws
never fall within the open boxes ``|a - 3| < holdout_magnitude_radius and |d - 4| < holdout_duration_radius``
(brake; scenario 1's case study), ``|a - 2.5| < ... and |d - 4.5| < ...`` (hdv_accel, any HDV;
scenario 2's case study) and ``|A - 2| < holdout_amplitude_radius and |T - 10| < holdout_period_radius``
(sine, both phases; the Table I test). The centres are the scenario defaults of
:data:`safeplatoon.config.SCENARIO_DEFAULTS`; the exclusion is exact (inverse CDF on the range
minus the box), not by rejection.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

Range = tuple[float, float]
TrainMixName = Literal["paper", "robust"]
TRAIN_MIXES: tuple[str, ...] = ("paper", "robust")
COMPONENTS: tuple[str, ...] = ("paper", "brake", "sine", "hdv_accel", "cruise")
# populations a training mix may draw; holdout is the distribution-shift test population
MIX_POPULATIONS: tuple[str, ...] = ("paper", "noisy", "heterogeneous", "mixed")


class TrainMixConfig(BaseModel):
    """Section ``train_mix`` (module docstring). Every default is [ours] unless noted."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)

    name: TrainMixName = "paper"  # [paper Sec. IV-A] the paper's training disturbance
    # ---- component weights (normalised; equal: no component is preferred) [ours]
    w_paper: float = Field(0.2, ge=0)
    w_brake: float = Field(0.2, ge=0)
    w_sine: float = Field(0.2, ge=0)
    w_hdv_accel: float = Field(0.2, ge=0)
    w_cruise: float = Field(0.2, ge=0)
    # ---- event onset (s after the episode start): early enough for the platoon to recover
    # within the 100 s episode [ours]
    onset: Range = (0.0, 30.0)
    # ---- head braking [ours]: up to the physical bound a_min = -5 (the simulator clips beyond);
    # durations as the paper's Fig. 3 grid (1-8 s)
    brake_magnitude: Range = (1.0, 5.0)  # m/s^2
    brake_duration: Range = (1.0, 8.0)  # s
    # ---- sine [ours]: peak head speed v* + A T / pi <= 15 + 3 * 15 / pi = 29.3 m/s < v_max = 30
    sine_amplitude: Range = (0.5, 3.0)  # m/s^2
    sine_period: Range = (5.0, 15.0)  # s
    sine_cos_prob: float = Field(0.5, ge=0, le=1)  # P(zero-mean cos reading) [ours]
    # ---- HDV acceleration event [ours]: the paper's Fig. 3 grid for scenario 2 (0.5-4, 1-8)
    hdv_magnitude: Range = (0.5, 4.0)  # m/s^2
    hdv_duration: Range = (1.0, 8.0)  # s
    # ---- cruise-speed change [ours]: v* + U(-4, +5) m/s covers the Table I sine's +3.2 m/s mean
    # shift (A T / 2 pi) with margin; ramps of 0.5-2 m/s^2 (comfortable to firm)
    cruise_delta: Range = (-4.0, 5.0)  # m/s
    cruise_rate: Range = (0.5, 2.0)  # m/s^2
    # ---- off-equilibrium starts (module docstring) [ours]: 0 = every episode starts at the
    # equilibrium, as the paper's. +-8 m keeps every initial spacing >= 12 m at s* = 20; +-2 m/s
    # covers the ~1 m/s steady closing speed at which the predecessor-observation M2 rear-ended its
    # predecessor on the cruise-speed ramp down (experiments/README.md)
    start_prob: float = Field(0.0, ge=0, le=1)
    start_spacing: float = Field(8.0, ge=0)  # m
    start_velocity: float = Field(2.0, ge=0)  # m/s
    # ---- held-out neighbourhoods of the evaluation tuples (open boxes, module docstring) [ours]
    holdout_magnitude_radius: float = Field(0.25, gt=0)  # m/s^2 (brake, hdv_accel)
    holdout_duration_radius: float = Field(0.25, gt=0)  # s (brake, hdv_accel)
    holdout_amplitude_radius: float = Field(0.25, gt=0)  # m/s^2 (sine)
    holdout_period_radius: float = Field(1.0, gt=0)  # s (sine)
    # ---- driver populations drawn per episode (the `drivers` section gives their ranges and
    # noise) [ours]: the paper's FVD most often, the three others equally
    population_weights: dict[str, float] = Field(
        default_factory=lambda: {"paper": 0.4, "noisy": 0.2, "heterogeneous": 0.2, "mixed": 0.2}
    )

    @model_validator(mode="after")
    def _check(self) -> TrainMixConfig:
        if sum(self.weights) <= 0:
            raise ValueError("w_paper: the component weights must not all be 0")
        for f in ("onset", "brake_magnitude", "brake_duration", "sine_amplitude", "sine_period",
                  "hdv_magnitude", "hdv_duration", "cruise_delta", "cruise_rate"):
            lo, hi = getattr(self, f)
            if lo > hi:
                raise ValueError(f"{f}: lower bound {lo} exceeds upper bound {hi}")
            if f != "cruise_delta" and (lo < 0 or (f != "onset" and lo <= 0)):
                raise ValueError(f"{f}: bounds must be {'>=' if f == 'onset' else '>'} 0, got [{lo}, {hi}]")
        bad = [p for p in self.population_weights if p not in MIX_POPULATIONS]
        if bad:
            raise ValueError(
                f"population_weights: unknown or held-out population(s) {bad}; allowed: "
                + ", ".join(MIX_POPULATIONS)
            )
        w = self.population_weights.values()
        if any(x < 0 for x in w) or sum(w) <= 0:
            raise ValueError("population_weights: weights must be >= 0 and not all 0")
        return self

    @property
    def weights(self) -> list[float]:
        """Component weights in the order of :data:`COMPONENTS`."""
        return [self.w_paper, self.w_brake, self.w_sine, self.w_hdv_accel, self.w_cruise]
