"""One documented configuration for the whole package (highway-env style).

Every field that the paper leaves open carries a comment saying where its default comes from:
``[paper ...]`` for a value printed in the paper, ``[SPEC default]`` / ``[SPEC correction]``
for a choice fixed by SPEC.md, ``[ours]`` for a choice of this package.

Configs are read from YAML or TOML files (:func:`load_config`); command-line flags override
file values (:func:`merge_overrides`). Validation errors are turned into one line naming the
field and what is allowed (:class:`ConfigError`).
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from .drivers import DriversConfig, V2VConfig
from .layouts import LayoutsConfig
from .linear import LinearConfig
from .sumo import SumoConfig
from .train_mix import TrainMixConfig

ModelName = Literal["fvd", "ovm", "idm"]
ScenarioName = Literal[
    "training", "brake", "hdv-accel", "sine", "replay", "cruise-up", "cruise-down", "stop-and-go", "urban",
    "highway",
]
SCENARIOS: tuple[str, ...] = (
    "training", "brake", "hdv-accel", "sine", "replay", "cruise-up", "cruise-down", "stop-and-go", "urban",
    "highway",
)
# the head-velocity profiles among them (safeplatoon.platoon.scenarios: the head tracks a
# piecewise-linear velocity table at a bounded acceleration)
PROFILES: tuple[str, ...] = ("cruise-up", "cruise-down", "stop-and-go", "urban", "highway")
# [paper Sec. IV-A, Figs. 3-6] the two safety-critical scenarios of the safety-guaranteed regions
# and the case studies (1: the head brakes, 2: an HDV accelerates): the scenario set every region
# grid, case study and randomized rate runs over
REGION_SCENARIOS: tuple[str, ...] = ("brake", "hdv-accel")
SafetyMode = Literal["none", "noncoop", "coop", "coop-cp"]
SAFETY_MODES: tuple[str, ...] = ("none", "noncoop", "coop", "coop-cp")


class ConfigError(ValueError):
    """A configuration value is not allowed. ``str(err)`` is one line for the user."""


class _Strict(BaseModel):
    # Every section: unknown fields refused, assignments validated, and no NaN or +-inf in any
    # float field ("Input should be a finite number", one line naming the field).
    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False, allow_inf_nan=False)


# A seed: a strict int (``true`` is refused, not read as 1) in 0..2**32 - 1, the range numpy's
# and every other generator's seeding accepts [ours].
Seed = Annotated[int, Field(ge=0, le=2**32 - 1, strict=True)]


class HDVParams(_Strict):
    """Car-following parameters of one HDV (any field left ``None`` takes the model default).

    FVD / OVM use ``alpha, beta, s_st, s_go, v_max``; IDM uses ``v0, T, s0, a, b, delta``.
    """

    alpha: float | None = Field(None, gt=0)
    beta: float | None = Field(None, ge=0)
    s_st: float | None = Field(None, ge=0)
    s_go: float | None = Field(None, gt=0)
    v_max: float | None = Field(None, gt=0)
    v0: float | None = Field(None, gt=0)
    T: float | None = Field(None, gt=0)
    s0: float | None = Field(None, ge=0)
    a: float | None = Field(None, gt=0)
    b: float | None = Field(None, gt=0)
    delta: float | None = Field(None, gt=0)
    a_lo: float | None = Field(None, lt=0)  # OVM's own acceleration saturation (DeeP-LCC)
    a_hi: float | None = Field(None, gt=0)
    emergency_braking: bool | None = None  # OVM's kinematic emergency-braking rule
    noise_std: float | None = Field(None, ge=0)
    model: ModelName | None = None


class PlatoonConfig(_Strict):
    """The platoon and its physics (SPEC.md section 1)."""

    n: int = Field(7, ge=2, le=200)  # [paper Sec. IV] vehicles behind the head vehicle 0
    # [paper Sec. IV] CAV positions in 1..n. The simulator also runs an all-HDV platoon (empty
    # list, e.g. to check it against recorded HDV data); controllers need at least one CAV.
    cavs: list[int] = [2, 4]
    dt: float = Field(0.1, gt=0, le=1.0)  # [paper Sec. IV-A] step length
    # [SPEC default] forward Euler; "semi-implicit" = SUMO's default update (safeplatoon.platoon.simulator)
    integrator: Literal["euler", "semi-implicit"] = "euler"
    steps: int = Field(1000, ge=1)  # [paper Sec. IV-A] episode length (100 s)
    s_star: float = Field(20.0, gt=0)  # [paper Sec. IV-A] equilibrium spacing (m)
    v_star: float = Field(15.0, gt=0)  # [paper Sec. IV-A] equilibrium velocity (m/s)
    a_min: float = Field(-5.0, lt=0)  # [paper Sec. IV-A, SPEC default] accel bound, all vehicles
    a_max: float = Field(5.0, gt=0)  # [paper Sec. IV-A, SPEC default]
    hdv_model: ModelName = "fvd"  # [paper Sec. IV-A] car-following model of the HDVs
    # Per-HDV overrides keyed by vehicle index (heterogeneous platoons) [ours].
    hdv_params: dict[int, HDVParams] = {}
    hdv_noise_std: float = Field(0.0, ge=0)  # [ours] Gaussian accel noise of HDVs (m/s^2)
    # Communication range in vehicles ahead / behind each CAV; None = whole platoon
    # [SPEC default, section 5].
    comm_ahead: int | None = Field(None, ge=0)
    comm_behind: int | None = Field(None, ge=0)
    # Model used by M1 CAVs ("CAVs drive the HDV model", paper M1) [paper Sec. IV].
    m1_model: ModelName = "fvd"
    tau: float = Field(0.3, gt=0)  # [paper Sec. IV-A] time headway of h_i = s_i - tau v_i
    th_v_min: float = Field(0.1, gt=0)  # [ours] velocity floor in TH = s / v (avoids 1/0)
    dtype: Literal["float64", "float32"] = "float64"  # [ours] simulator precision

    @field_validator("cavs")
    @classmethod
    def _cavs_unique(cls, v: list[int]) -> list[int]:
        if len(set(v)) != len(v):
            raise ValueError("CAV positions must be distinct")
        return sorted(v)

    @model_validator(mode="after")
    def _check_layout(self) -> PlatoonConfig:
        bad = [c for c in self.cavs if not 1 <= c <= self.n]
        if bad:
            raise ValueError(
                f"cavs: position(s) {bad} outside 1..n (n={self.n}); allowed values are 1..{self.n}"
            )
        badh = [i for i in self.hdv_params if not 1 <= i <= self.n or i in self.cavs]
        if badh:
            raise ValueError(f"hdv_params: keys {badh} are not HDV positions in 1..{self.n}")
        if self.a_min >= self.a_max:
            raise ValueError("a_min must be below a_max")
        return self

    @property
    def first_cav(self) -> int:
        """``i_first``, the foremost CAV (1 for an all-HDV platoon: every vehicle counts)."""
        return min(self.cavs) if self.cavs else 1

    @property
    def hdvs(self) -> list[int]:
        return [i for i in range(1, self.n + 1) if i not in self.cavs]


class ScenarioConfig(_Strict):
    """Disturbance scenario (SPEC.md section 2). ``None`` fields take the scenario default."""

    name: ScenarioName = "training"
    # m/s^2 (brake, hdv-accel, sine amplitude; profiles: the head's acceleration bound)
    magnitude: float | None = Field(None, ge=0)
    duration: float | None = Field(None, ge=0)  # s (stop-and-go: time held at the low speed)
    start: float | None = Field(None, ge=0)  # s
    vehicle: int | None = Field(None, ge=0)  # disturbed vehicle (brake: 0 = head)
    period: float | None = Field(None, gt=0)  # s (sine)
    # m/s (cruise-up/-down: the change of cruise speed; stop-and-go: the low speed; urban,
    # highway: the speed a standstill of the cycle maps to); platoon.scenarios.PROFILES
    speed: float | None = Field(None, ge=0)
    trace: str | None = None  # CSV of a recorded head-vehicle velocity (replay)
    # sine reading [SPEC section 2 note]: "sin" a_0 = A sin(2 pi t / T) (today's, raises the head's
    # mean speed by A T / (2 pi)); "cos" a_0 = A cos(2 pi t / T), v_0 oscillates around v*
    sine_phase: Literal["sin", "cos"] = "sin"
    head_noise_std: float = Field(0.2, ge=0)  # [paper Sec. IV-A] training: std of v_0 noise

    @model_validator(mode="after")
    def _trace_only_for_replay(self) -> ScenarioConfig:
        if self.trace is not None and self.name != "replay":
            raise ValueError(
                f"trace: only the replay scenario reads a trace, got scenario {self.name!r}; allowed: "
                "--scenario replay with --trace, or no --trace"
            )
        return self


# Scenario defaults: [paper Sec. IV-B case studies] and [SPEC default] where noted.
SCENARIO_DEFAULTS: dict[str, dict[str, float]] = {
    "training": {},
    # [paper Sec. IV-B] a = 3, d = 4; vehicle 0 brakes [SPEC default]; start 1 s [ours, as sc. 2]
    "brake": {"magnitude": 3.0, "duration": 4.0, "start": 1.0, "vehicle": 0},
    # [paper Sec. IV-B] HDV 5 at +2.5 m/s^2 from t = 1 s for 4.5 s
    "hdv-accel": {"magnitude": 2.5, "duration": 4.5, "start": 1.0, "vehicle": 5},
    # [paper Sec. IV-C] A = 2; [SPEC default] T = 10 s; start 0 [ours]
    "sine": {"magnitude": 2.0, "period": 10.0, "start": 0.0},
    "replay": {"start": 0.0},
    # Head-velocity profiles [ours] (safeplatoon.platoon.scenarios): the head ramps at about
    # 1 m/s^2, the rate of the cruise-speed changes the learned controllers were measured on; the
    # cruise speed changes by 5 m/s (a third of v*, "a few m/s"), from t = 10 s.
    "cruise-up": {"magnitude": 1.0, "speed": 5.0, "start": 10.0},
    "cruise-down": {"magnitude": 1.0, "speed": 5.0, "start": 10.0},
    # slows to 5 m/s (a third of v*: a crawl, where TH = s / v still means something; speed 0
    # stops), holds it 10 s, back to v* [ours]
    "stop-and-go": {"magnitude": 1.0, "speed": 5.0, "duration": 10.0, "start": 10.0},
    # the normalised ECE-15 / EUDC tables (scenarios.URBAN_CYCLE, HIGHWAY_CYCLE): standstills at
    # 5 m/s as stop-and-go's; the bound 1.5 m/s^2 is above both tables' steepest slope at any
    # speed >= 0 (1.125 m/s^2: the urban cycle with its standstills kept, speed 0), so the head
    # follows the table exactly [ours]
    "urban": {"magnitude": 1.5, "speed": 5.0},
    "highway": {"magnitude": 1.5, "speed": 5.0},
}


class RewardConfig(_Strict):
    """Reward of SPEC.md section 5 (paper Eqs. global reward, local reward, reward_safety)."""

    w_global: float = 0.1  # [paper Sec. IV-A]
    w_local: float = 0.9  # [paper Sec. IV-A]
    w_efficiency: float = 1.0  # [paper Sec. IV-A]
    w_safety: float = 1.0  # [paper Sec. IV-A]
    th_threshold: float = 2.5  # [paper Sec. III-A] r_eff = -1 when TH >= 2.5 s
    ttc_threshold: float = 4.0  # [paper Sec. III-A] r_safe = log(TTC/4) when 0 <= TTC <= 4
    ttc_floor: float = Field(1e-3, gt=0)  # [SPEC default] TTC clamped below so log is finite


# ---------------------------------------------------------------------------- safety (SPEC 6)
# Every field says where its default comes from. ``tau``, ``a_min`` and ``a_max`` are *not*
# repeated here: the layer reads them from ``platoon.tau`` / ``platoon.a_min`` / ``platoon.a_max``.
class SafetyConfig(_Strict):
    """Cooperative CBF safety layer (paper Sec. III-B, III-D; SPEC.md section 6)."""

    # [SPEC 4] none = no layer (M1/M2); noncoop = M3 (each CAV protects itself and the HDVs up to
    # the next CAV with its own input only); coop = M4 (E_con = 0); coop-cp = M5 (conformal margin
    # E_con on the HDV constraints, paper Eq. represent error bound).
    mode: SafetyMode = "none"
    # [paper Sec. IV-A] k_{i,j,CBF} of h_suf = h_i - sum_j k h_j (Eq. cbf_reduced).
    k: float = Field(0.4, ge=0)
    # [SPEC default] initial value of every trainable CAV gain gamma_{j,CAV} (Eq. cbf_CAV_expand).
    gamma_cav_init: float = Field(1.0, gt=0)
    # [SPEC default] initial value of every trainable HDV gain gamma_{i,HDV} (Eq. cbf_HDV).
    gamma_hdv_init: float = Field(1.0, gt=0)
    # [SPEC default] b_i, weight of sigma_i^2 in the objective (Eq. optimization objective).
    slack_weight: float = Field(100.0, gt=0)
    # [ours] How a CAV constraint that the actuator bounds make infeasible (hard braking ahead) is
    # relaxed (SPEC 6 asks for a documented relaxation):
    #  "exact"   (default): delta_j = max(0, tau a_min - (v_{j-1} - v_j) - gamma_j h_j), the
    #            smallest shift that makes "full braking" admissible, is added to the constraint's
    #            right-hand side in closed form. The CAV constraint stays hard otherwise, so h_j >= 0
    #            is kept exactly whenever delta_j = 0.
    #  "penalty": delta_j is a QP variable with cost relax_weight delta_j^2. Always feasible too,
    #            but the constraint becomes soft: whenever it is active (even when it could be
    #            met) delta_j = lambda_j / (2 relax_weight) > 0 leaks through, and HDV slack
    #            pressure can push a CAV slightly into its own unsafe set.
    relaxation: Literal["exact", "penalty"] = "exact"
    # [ours] weight of delta_j^2 for relaxation = "penalty": 1e4 = 100 x b, so a CAV constraint
    # yields about 100 times less than an HDV constraint (|delta| ~ |u_safe| / (tau 1e4) ~ 1e-3).
    relax_weight: float = Field(1e4, gt=0)
    # [ours] a step counts as relaxed for a CAV when the largest delta_j of its QP exceeds this.
    relax_tol: float = Field(1e-6, ge=0)
    # [SPEC 6] what to do when k |S_i| >= 1 for some HDV constraint (h_suf starts unsafe at
    # equilibrium, h_suf* = h*(1 - k |S_i|)): "refuse" raises an error naming the layout; "scale"
    # uses k_i = min(k, k_cap / |S_i|) for every constraint (rule applied uniformly).
    k_rule: Literal["refuse", "scale"] = "refuse"
    # [ours] cap on k_i |S_i| under k_rule = "scale": 0.8 = the paper's own largest value
    # (k = 0.4, two CAVs ahead of HDVs 5-7), keeping h_suf* = 0.2 h* > 0.
    k_cap: float = Field(0.8, gt=0, lt=1)
    # [SPEC correction] The paper prints L_g h_suf u = - sum tau k u_j; the derivative of -k h_j with
    # dh_j/dt = v_{j-1} - v_j - tau u_j is + tau k u_j. True reproduces the printed (wrong) sign,
    # for the ablation only.
    printed_sign: bool = False
    # [ours] |u_safe| (m/s^2) of a CAV above which its step counts as an intervention: one value for
    # the layer's counters (SafeController, PolicyController) and training's log.csv, so the counts
    # compare. 1e-3 m/s^2 changes a velocity by 0.1 mm/s per 0.1 s step (no visible effect on the
    # motion) and lies far above the solver's rounding (QPs with an inactive constraint return
    # exactly 0). It is the value the shipped policies' logs and evaluation counters were made with
    # (formerly mappo.intervention_tol; the layer's own counters used 1e-6).
    intervention_tol: float = Field(1e-3, ge=0)
    # [ours] CAV slots of the prediction are replaced by the other CAVs' current nominal actions
    # (V2V intention sharing). Off by default: the paper predicts other CAVs (Sec. III-C).
    share_nominal: bool = False
    # [ours] CAV barrier of the layer's CAV rows (safety/barriers.py, layer.CAV_BARRIERS): "paper" =
    # h_j = s_j - tau v_j (paper Eq. cbf_CAV, SPEC 6; the default, every paper number); "braking" =
    # the braking-aware discrete-time barrier h_B = min over the worst-case braking continuation of
    # (s - tau v) (the braking-distance barrier of Ames et al., IEEE TAC 2017, ACC example, built for
    # forward Euler with clip and velocity floor): its row is feasible with u >= a_min at every
    # state of its set, so the layer never relaxes it while the vehicle ahead brakes no harder than
    # lead_brake, and h_B >= 0 implies the paper's h >= 0. The HDV rows keep the paper's h_suf.
    # "informed" = the braking barrier's continuation with the vehicle ahead braking no harder than
    # what is known of it this step (an HDV ahead in range: its prediction minus the conformal
    # bound; otherwise lead_brake), between the two (h_B <= h_I <= h); no policy is trained with it
    # (m4-informed / m5-informed run m4.pt / m5.pt).
    # "jerk" = the braking continuation with the deceleration of an HDV ahead in range growing from
    # its last observed value by at most lead_jerk (otherwise lead_brake from the start).
    cav_barrier: Literal["paper", "braking", "informed", "jerk"] = "paper"
    # [ours] worst-case deceleration (m/s^2, > 0) of the vehicle ahead assumed by the braking
    # barrier (Ames et al. 2017 assume the lead car's braking bound likewise); None = |platoon.a_min|,
    # the simulator's own bound on every vehicle. Unused by the paper barrier.
    lead_brake: float | None = Field(None, gt=0)
    # [ours] bound (m/s^3, >= 0) on how fast the deceleration of an HDV ahead grows, assumed by the
    # "jerk" barrier (0: it never brakes harder than last observed). Chosen by measurement (stress,
    # 1000 episodes, M5's policy, paper drivers, the same episodes): the largest of 0, 1, 2, 3, 5,
    # 10 whose hdv-accel collision rate stays within 0.01 of the paper-barrier M5's 0.211 (j = 0:
    # 0.213; 1: 0.215; 2: 0.218; 3: 0.224; 5: 0.259; 10: 0.311), brake 0.000 for all (M5 0.292).
    # The paper drivers exceed it: behind a head braking at 5 m/s^2 their acceleration falls by up
    # to 0.45 m/s^2 per 0.1 s step (4.5 m/s^3), so there the barrier's invariance proof does not
    # apply (safety/barriers.py, section 5).
    lead_jerk: float = Field(2.0, ge=0)
    # [ours] "jerk" barrier only (ignored by the others): under V2V imperfections write its CAV row
    # for the worst current state consistent with the readings (safety/barriers.py, section 6): the
    # ego's own current spacing and velocity (its own sensors: no V2V delay, never lost), the
    # vehicle ahead propagated from its stale sample along the jerk-bounded continuation over the
    # sample's age (delay + steps since its last received packet); the layer's other terms (HDV
    # rows) read its estimate of the current state (loop/observation.py Readings, layer
    # _current_view). Off by default: every result stays the plain jerk barrier's; with perfect
    # communication both are the same bit for bit. Read where a rollout hands the layer the V2V
    # filter's readings (simulate, stress, regions, evaluation, either backend); the training
    # environment's views carry none, so there the row is the plain jerk row.
    v2v_aware: bool = False
    # [ours] noise margin of the v2v_aware row of a QP's own CAV, in stds: its spacing s - z
    # v2v.noise_std_s, its vehicle ahead's velocity v_hat - z v_sd (the filter's fused estimate and
    # its std; its own speed is exact). 3: each is on the safe side of the truth with probability
    # Phi(3) = 0.99865 (one-sided), i.e. one estimate in about 740 beyond it; 0 disables the margin.
    v2v_noise_z: float = Field(3.0, ge=0)
    # [ours] "jerk" barrier only (ignored by the others): the escape headway tau_e (s), 0 < tau_e <=
    # platoon.tau (safety/barriers.py, section 7). None (default) = off, every result the plain jerk
    # barrier's. Set, each QP CAV's jerk row takes the headway tau_e where the HDV directly behind it
    # is inside its own headway (s_f < tau v_f) or a CAV behind it in the QP is, and elsewhere the
    # largest headway in [tau_e, tau] its state allows; {h_J(tau_e) >= 0} stays forward invariant
    # under the jerk bound. 0.05 measured (regions --grid-of reference, hdv-accel, M5's policy): 72
    # of 144 cells for 0.01 and 0.05, 71 for 0.1 and 0.15, 70 for 0.3 (= the jerk barrier).
    escape_tau: float | None = Field(None, gt=0)

    @property
    def enabled(self) -> bool:
        return self.mode != "none"

    def lead_brake_for(self, a_min: float) -> float:
        """``lead_brake`` with its default ``|a_min|`` (``a_min`` = ``platoon.a_min``) resolved."""
        return float(self.lead_brake) if self.lead_brake is not None else abs(float(a_min))


# ---------------------------------------------------------------------------- conformal (SPEC 8)
# Predictor networks, their training, the data they are trained on and the conformal step.
# ``[paper ...]`` printed in the paper, ``[SPEC default]`` fixed by SPEC.md, ``[ours]`` ours.
class ConformalConfig(_Strict):
    """Predictor networks, their training, the data they are trained on and the conformal step."""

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
    seed: Seed | None = None  # [ours] None = the top-level ``seed``
    # [ours] torch (and numba QP-pool) threads while collecting and training, applied by
    # safeplatoon.runtime.threads.limited and restored afterwards; part of the calibration's recorded
    # settings. These tensors are tiny: on a loaded machine 2 threads made an Adam step 25x slower.
    threads: int = Field(1, ge=1, le=64)
    # ---- online adaptive conformal inference (Gibbs & Candes 2021), off by default [ours]
    adaptive: bool = False
    aci_gamma: float = Field(0.005, gt=0, lt=1)  # [Gibbs & Candes 2021, Sec. 4] step size
    # [ours] largest adaptive bound (m/s^2); None = a_max - a_min, the trivial bound that covers
    # every outcome (Gibbs & Candes' "whole space" when alpha_t <= 0).
    aci_max_bound: float | None = Field(None, gt=0)
    # ---- any layout [ours]: calibrate one type-shared predictor (share: type) on the pooled data of
    # these drawn layouts (safeplatoon.rl.layouts.draw_layouts, from ``seed``; ``envs`` rollouts
    # each) instead of the platoon's one layout; None = the platoon's layout only
    layouts: LayoutsConfig | None = None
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
        if self.layouts is not None and self.share != "type":
            raise ValueError(
                f"layouts: a predictor for several layouts shares its nets by type; got share "
                f"{self.share!r}; allowed: share: type (or no layouts)")
        return self


# ---------------------------------------------------------------------------- mappo (SPEC 5)
# Every field says where its default comes from: ``[paper IV-A]`` (the paper's MARL training
# settings), ``[SPEC default]`` (SPEC.md section 5), ``[MAPPO]`` (Yu et al. 2022, "The Surprising
# Effectiveness of PPO in Cooperative Multi-Agent Games", for what the paper does not say) or
# ``[ours]``.
#
# Budget and episode counting: an *episode* is ``platoon.steps`` (1000) steps of one environment.
# ``episodes`` counts episodes over **all** parallel environments together, so the budget is
# ``episodes * platoon.steps`` environment transitions (450 x 1000 = 450,000 for the paper),
# whatever ``envs`` is. Each PPO update consumes ``batch_size`` transitions (``batch_size / envs``
# steps of each environment), so a run makes ``ceil(episodes * steps / batch_size)`` updates
# (220 for the paper's budget). A collision ends an episode early; the freed steps go to the next
# episode (the budget is in transitions, not in finished episodes).
# Named MAPPO presets: the fields each sets when the user did not set them explicitly (a field
# given in the file or by a flag wins; MAPPOConfig._apply_preset). "paper" sets nothing: the
# defaults below are the paper's settings (Section IV reproduction, every shipped policy).
# "candidate" [ours, measured]: the recipe proposed as the next default, from the project's
# ablation (data/policies/ablation.json: 32 minibatches of 64, SB3's minibatch size, 320 gradient
# steps per 2048-transition update, closes the gap to a standard PPO) and the observation that does
# not depend on the cruise speed (observation "relative", safeplatoon.rl.env). Recommendations of
# the MAPPO paper (Yu et al. 2022) and "The 37 implementation details of PPO" (Huang et al. 2022)
# already in the defaults: value and input normalisation, advantage normalisation, orthogonal init,
# Adam eps 1e-5, lr annealing, state-independent log-std; not adopted, as not measured here: reward
# scaling by the return's running std, grad-norm 0.5, no value clipping, entropy 0.
MAPPO_PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "candidate": {"minibatches": 32, "observation": "relative"},
}
MAPPOPreset = Literal["paper", "candidate"]
# What the actor and the critic see (safeplatoon.rl.env.observation / global_state): "paper" =
# deviations from the fixed equilibrium (s*, v*) [SPEC 5 default]; "relative" [ours] = deviations
# from the current traffic state (the window's mean velocity and the spacing the CAV's own CTH rule
# wants at it), the same at every cruise speed; "neighbours" [ours] = a fixed window of relative
# slots around the CAV, the same input for any platoon layout (safeplatoon.rl.neighbours).
ObservationKind = Literal["paper", "relative", "predecessor", "neighbours"]
OBSERVATION_KINDS: tuple[str, ...] = ("paper", "relative", "predecessor", "neighbours")


class MAPPOConfig(_Strict):
    """MAPPO hyper-parameters (paper Sec. III-A, IV-A; SPEC.md section 5)."""

    # [ours] named preset (MAPPO_PRESETS above): fills the fields not set explicitly
    preset: MAPPOPreset = "paper"
    # ---- observation (what the actor and the critic see; safeplatoon.rl.env)
    observation: ObservationKind = "paper"  # [SPEC 5 default] "paper"; "relative", "predecessor" [ours]
    # [ours] T_h (s) of the CAV's own constant-time-headway spacing rule that "relative" measures
    # spacings against: s_eq(v) = s* + T_h (v - v*), the CTH line through the paper's (s*, v*)
    # with the linear baseline's time gap (section linear, Milanes & Shladover 2014: 1.1 s,
    # standstill 3.5 m); the CAV never reads the HDV model (paper Sec. II-A)
    relative_headway: float = Field(1.1, gt=0)
    # [ours] "neighbours": slots ahead and behind the CAV (r each side, 2 + 8 r actor inputs);
    # 3 covers the predecessor's predecessor and the CAV's platoon segment in the paper layout
    # (CAVs 2 and 4 of 7 see each other and the vehicles between)
    neighbours: int = Field(3, ge=1, le=199)
    # [ours] platoon layouts training draws (safeplatoon.config.layouts); None = platoon.cavs only
    layouts: LayoutsConfig | None = None
    # ---- action (safeplatoon.marl.residual)
    # "absolute" [paper Sec. III-D]: the actor's output is the nominal action u_RL itself;
    # "residual" [ours; residual RL: Silver et al. 2018, Johannink et al. 2019]: it is a correction
    # added to a car-following prior, u_RL = u_nom + u_res, u_nom the CTH-ACC law of `nominal` on
    # the CAV's own observed (s, v, v_prev); the safety layer and the action distribution see the sum
    action: Literal["absolute", "residual"] = "absolute"
    # [ours] the prior of action "residual": the linear baseline's law (section linear; gains of
    # Milanes & Shladover 2014, k_s 0.23 s^-2, k_v 0.07 s^-1, T_h 1.1 s, s_0 = s* - T_h v*), before
    # its clip (the simulator clips the sum). Read only under "residual".
    nominal: LinearConfig = Field(default_factory=LinearConfig)
    # [ours] bound (m/s^2) of the residual's mean under action "residual": u_res = b tanh(net / b)
    # (about the net's output while |net| << b). Behind a predecessor at constant speed the prior
    # then settles at most b / k_s from its spacing rule, whatever the actor extrapolates to (measured
    # without it: the actor cancels the prior's spacing feedback and a CAV held 1.5 m at 5 m/s).
    # None = unbounded. Read only under "residual".
    residual_bound: float | None = Field(None, gt=0)
    # ---- budget and data collection
    episodes: int = Field(450, ge=1)  # [paper IV-A] episodes over all envs (see above)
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
    # [ours] the rows adv_norm normalises together: "batch" [MAPPO] the whole batch; "component"
    # each robust-mix component's transitions apart (marl.mappo.normalize_advantages; the same as
    # "batch" under the paper mix, where every transition is one component)
    adv_norm_groups: Literal["batch", "component"] = "batch"
    entropy_coef: float = Field(0.01, ge=0)  # [MAPPO] entropy bonus
    value_coef: float = Field(1.0, gt=0)  # [MAPPO] value_loss_coef
    value_clip: float | None = Field(0.2, gt=0)  # [MAPPO] value clipping (= clip); None = off
    max_grad_norm: float | None = Field(10.0, gt=0)  # [MAPPO] grad-norm clipping; None = off
    adam_eps: float = Field(1e-5, gt=0)  # [MAPPO] opti_eps
    # [ours, measured: benchmarks/train_speed.py --presets --fused-adam] torch's fused CPU Adam (one
    # kernel per parameter; the optimiser step ~3x faster than the multi-tensor loop); its rounding
    # differs from the loop's (weights ~1e-7 apart after a few updates), so off by default: the
    # paper's weights and every shipped policy stay bit for bit what the loop gives
    adam_fused: bool = False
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
    # [ours] policy file per learned policy id (e.g. {m2-any: runs/any/policy.pt}): what every command
    # that takes --controller (simulate, regions, stress, ...) runs instead of the shipped
    # data/policies/<id>.pt; simulate's --checkpoint still wins. Empty = the shipped files.
    policy_files: dict[str, str] = {}
    # ---- bookkeeping
    checkpoint_every: int = Field(10, ge=1)  # [ours] updates between checkpoints
    # [ours] torch and numba QP-pool threads of the training loop (safeplatoon.runtime.threads.limited):
    # part of the reproducibility (the shipped weights were trained with 1, bit for bit).
    threads: int = Field(1, ge=1, le=64)
    tensorboard: bool = True  # [ours] also write TensorBoard events

    @model_validator(mode="before")
    @classmethod
    def _apply_preset(cls, data: Any) -> Any:
        """The preset's fields where ``data`` does not set them (explicit fields win)."""
        if not isinstance(data, dict):
            return data
        name = data.get("preset", "paper")
        fill = MAPPO_PRESETS.get(name) if isinstance(name, str) else None  # unknown: the field refuses it
        if not fill:
            return data
        return {**fill, **data}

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
        if self.action == "absolute":
            unset = {"nominal": self.nominal == LinearConfig(), "residual_bound": self.residual_bound is None}
            for name, is_unset in unset.items():
                if not is_unset:
                    raise ValueError(
                        f"{name}: a setting of action 'residual'; with action 'absolute' it is not read; "
                        f"allowed: action: residual, or no {name}")
        if self.layouts is not None:
            # (the observation is checked by the trainer: an any-layout method sets it itself)
            if self.envs % self.layouts.groups:
                raise ValueError(
                    f"layouts: {self.layouts.groups} groups do not divide envs {self.envs}; allowed: "
                    "layouts.groups a divisor of envs")
            if self.layouts.adv_norm == "group" and self.adv_norm_groups == "component":
                raise ValueError(
                    "adv_norm_groups: 'component' and layouts.adv_norm 'group' both split the "
                    "advantages; allowed: one of them")
        return self

    @property
    def rollout_steps(self) -> int:
        """Steps of each environment per update (``batch_size / envs``)."""
        return self.batch_size // self.envs

    def num_updates(self, episode_steps: int) -> int:
        """PPO updates of the whole run: ``ceil(episodes * episode_steps / batch_size)``."""
        return math.ceil(self.episodes * episode_steps / self.batch_size)

    @classmethod
    def from_checkpoint(cls, data: dict[str, Any]) -> MAPPOConfig:
        """The ``mappo`` section stored in a checkpoint. Checkpoints written before the one
        ``safety.intervention_tol`` still hold ``intervention_tol`` (1e-3, today's default there)."""
        return cls.model_validate({k: v for k, v in data.items() if k != "intervention_tol"})


# ---------------------------------------------------------------------------- stress
STRESS_MAX_EPISODES = 100_000  # [ours] episodes per controller of one stress run (memory: ~1 kB each)
StressKind = Literal["brake", "hdv-accel", "mixed"]
STRESS_SCENARIOS: tuple[str, ...] = ("brake", "hdv-accel", "mixed")
Interval = tuple[float, float]


class StressConfig(_Strict):
    """Randomized safety-critical episodes of ``safeplatoon stress``
    (:mod:`safeplatoon.evaluation.stress`). Every episode draws its disturbance uniformly from the
    ranges below (``lo == hi`` fixes a value); the same draws serve every controller."""

    # "brake": the braking of paper scenario 1; "hdv-accel": the irrational HDV of scenario 2;
    # "mixed": each episode picks one of the two with probability 1/2 [ours].
    scenario: StressKind = "mixed"
    episodes: int = Field(1000, ge=1, le=STRESS_MAX_EPISODES)  # [ours] episodes per controller
    # [ours] 20 s: the latest onset (5 s) plus the longest brake (2 x 6 s) leaves 3 s of recovery;
    # collisions happen while the disturbance acts (the paper's case studies: within 10 s).
    steps: int = Field(200, ge=10, le=10_000)
    onset: Interval = (1.0, 5.0)  # [ours] s; the paper's case studies start at 1 s
    # [ours] brake magnitude (m/s^2): the paper's case 3 inside; 5 = |a_min|, every vehicle's limit
    brake_magnitude: Interval = (1.0, 5.0)
    brake_duration: Interval = (1.0, 6.0)  # [ours] s (then as long again back to v*, scenario 1)
    # [SPEC 2] who brakes: 0 = the head vehicle (SPEC default) or 1 (the other reading of "HDV 0,
    # the preceding vehicle of CAV 1"); one drawn uniformly per episode
    brake_vehicles: list[int] = [0, 1]
    accel_magnitude: Interval = (1.0, 4.0)  # [ours: stress experiment] m/s^2 of the irrational HDV
    accel_duration: Interval = (1.0, 6.0)  # [ours: stress experiment] s
    # [ours] the irrational HDV, drawn uniformly per episode; None = every HDV behind the first CAV
    # (the vehicles the cooperative layer protects; the paper's scenario 2 uses HDV 5)
    accel_vehicles: list[int] | None = None
    confidence: float = Field(0.95, gt=0, lt=1)  # [ours] level of every interval
    bootstrap: int = Field(1000, ge=100, le=100_000)  # [ours] bootstrap resamples of the mean CIs
    seed: Seed | None = None  # [ours] None = the top-level ``seed``

    @model_validator(mode="after")
    def _check(self) -> StressConfig:
        for name in ("onset", "brake_magnitude", "brake_duration", "accel_magnitude", "accel_duration"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"{name}: lower bound {lo} exceeds upper bound {hi}")
            if lo < 0 or (name != "onset" and lo <= 0):
                op = ">= 0" if name == "onset" else "> 0"
                raise ValueError(f"{name}: bounds must be {op}, got [{lo}, {hi}]")
        for name in ("brake_vehicles", "accel_vehicles"):
            vals = getattr(self, name)
            if vals is not None and (not vals or len(set(vals)) != len(vals)):
                raise ValueError(f"{name}: a non-empty list of distinct vehicle indices, got {vals}")
        return self


class Config(_Strict):
    """Top-level configuration: every section is a typed model, validated once by
    :func:`build_config` (there are no free-form sections to check later)."""

    platoon: PlatoonConfig = PlatoonConfig()
    scenario: ScenarioConfig = ScenarioConfig()
    reward: RewardConfig = RewardConfig()
    seed: Seed = 0  # [ours] 0..2**32 - 1, a strict int
    # [ours] what moves the platoon: the native batched simulator or SUMO (HDVs driven by
    # SUMO's own models, section sumo; optional extra); safeplatoon.backends.dispatch.run_backend
    backend: Literal["native", "sumo"] = "native"
    drivers: DriversConfig = DriversConfig()  # HDV driver population (safeplatoon.config.drivers)
    v2v: V2VConfig = V2VConfig()  # V2V / sensing imperfections of the CAVs' view (safeplatoon.config.drivers)
    sumo: SumoConfig = SumoConfig()  # SUMO backend (safeplatoon.config.sumo)
    linear: LinearConfig = LinearConfig()  # classical CTH-ACC baseline (safeplatoon.config.linear)
    train_mix: TrainMixConfig = TrainMixConfig()  # RL training disturbances (safeplatoon.config.train_mix)
    safety: SafetyConfig = SafetyConfig()  # [SPEC 6] the CBF safety layer
    conformal: ConformalConfig = ConformalConfig()  # [SPEC 8] the conformal predictor
    mappo: MAPPOConfig = MAPPOConfig()  # [SPEC 5] MAPPO training
    stress: StressConfig = StressConfig()  # [ours] randomized safety-critical episodes


def format_validation_error(err: ValidationError, prefix: str = "") -> str:
    """One line: ``field 'a.b': message``, for the first error."""
    first = err.errors()[0]
    loc = ".".join(str(p) for p in first["loc"])
    if prefix:
        loc = f"{prefix}.{loc}" if loc else prefix
    msg = first["msg"].removeprefix("Value error, ")
    head, sep, rest = msg.partition(": ")
    if sep and head.isidentifier():  # model-level check naming its own field
        loc = f"{loc}.{head}" if loc else head
        msg = rest
    if first["type"] == "literal_error":
        ctx = first.get("ctx") or {}
        msg = f"got {first.get('input')!r}; allowed values: {ctx.get('expected', '')}"
    elif first["type"] == "extra_forbidden":
        msg = "unknown field"
    return f"field '{loc}': {msg}" if loc else msg


def _duplicate_key(node: yaml.Node | None, where: str = "", seen: set[int] | None = None) -> str | None:
    """The dotted place (and line) of the first key that a YAML mapping of the composed document
    ``node`` holds twice, at any depth; ``None`` if there is none. Plain PyYAML keeps the last
    one silently (TOML parsers refuse it already). A merge key (``<<:``) is no duplicate: the keys
    it brings in are overridden by the mapping's own, as YAML says."""
    seen = set() if seen is None else seen
    if node is None or id(node) in seen:  # an alias: its node was checked where it was defined
        return None
    seen.add(id(node))
    if isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            found = _duplicate_key(item, f"{where}[{i}]", seen)
            if found:
                return found
    elif isinstance(node, yaml.MappingNode):
        keys: set[tuple[str, str]] = set()  # (tag, text): 1 and "1" are two keys
        for key, value in node.value:
            if key.tag == "tag:yaml.org,2002:merge":
                continue
            name = str(key.value) if isinstance(key, yaml.ScalarNode) else None
            here = f"{where}.{name}" if where else str(name)
            if name is not None:
                if (key.tag, name) in keys:
                    return f"{here!r} (line {key.start_mark.line + 1})"
                keys.add((key.tag, name))
            found = _duplicate_key(value, here, seen)
            if found:
                return found
    return None


def read_config_file(path: str | Path) -> dict[str, Any]:
    """Read a YAML (``.yaml``/``.yml``) or TOML (``.toml``) config file into a dict."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"field 'config': cannot read file {str(p)!r}")
    text = p.read_text(encoding="utf-8", errors="replace")
    try:
        if p.suffix.lower() == ".toml":
            data = tomllib.loads(text)
        elif p.suffix.lower() in (".yaml", ".yml"):
            dup = _duplicate_key(yaml.compose(text, Loader=yaml.SafeLoader))
            if dup is not None:
                raise ConfigError(
                    f"field 'config': {str(p)!r} gives the key {dup} twice; allowed: each key once"
                )
            data = yaml.safe_load(text)
        else:
            raise ConfigError(
                f"field 'config': {str(p)!r} has suffix {p.suffix!r}; allowed: .yaml, .yml, .toml"
            )
    except (yaml.YAMLError, tomllib.TOMLDecodeError) as exc:
        one = str(exc).replace("\n", " ")
        raise ConfigError(f"field 'config': malformed file {str(p)!r}: {one}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"field 'config': {str(p)!r} must hold a mapping of fields")
    return data


def _deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = v
    return out


def build_config(data: dict[str, Any] | None = None, overrides: dict[str, Any] | None = None) -> Config:
    """Validate ``data`` (file contents) merged with ``overrides`` (CLI flags, nested dicts)."""
    merged = _deep_merge(data or {}, overrides or {})
    try:
        return Config.model_validate(merged)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc)) from None


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> Config:
    """Load a config file (optional) and apply overrides."""
    data = read_config_file(path) if path is not None else {}
    return build_config(data, overrides)


def _set(d: dict[str, Any], path: str, value: Any) -> None:
    if value is None:
        return
    keys = path.split(".")
    for k in keys[:-1]:
        d = d.setdefault(k, {})
    d[keys[-1]] = value


def resolve_config(config_file: str | Path | None, **flags: Any) -> Config:
    """Config file (optional) overridden by command-line flags given as ``section.field=value``
    (a flag left ``None`` keeps the file's value)."""
    over: dict[str, Any] = {}
    for path, value in flags.items():
        _set(over, path, value)
    return load_config(config_file, over)


def split_list(text: str, field: str, allowed: str) -> list[str]:
    """The items of a comma-separated flag value (``--cavs``, ``--controllers``, ``--methods``),
    each without the spaces around it: the one parser of such lists. An empty list (``""``,
    ``","``) or an empty item (``m5,``, ``2,,4``) is one :class:`ConfigError` line naming ``field``
    and ``allowed``."""
    items = [x.strip() for x in text.split(",")]
    if not any(items):
        raise ConfigError(f"field '{field}': got {text!r}, an empty list; allowed: {allowed}")
    if "" in items:
        k = items.index("") + 1
        raise ConfigError(
            f"field '{field}': got {text!r}, item {k} of {len(items)} is empty; allowed: {allowed}"
        )
    return items


def parse_cavs(text: str) -> list[int]:
    """``"2,4"`` -> ``[2, 4]`` (the ``--cavs`` flag); the positions are checked by :class:`PlatoonConfig`."""
    allowed = "comma-separated vehicle indices in 1..n, e.g. 2,4"
    items = split_list(text, "cavs", allowed)
    try:
        return [int(x) for x in items]
    except ValueError:
        raise ConfigError(f"field 'cavs': got {text!r}; allowed: {allowed}") from None


def scenario_value(cfg: ScenarioConfig, field: str) -> float | None:
    """The scenario's value for ``field``: the user's, else the scenario default."""
    val = getattr(cfg, field)
    if val is not None:
        return val
    return SCENARIO_DEFAULTS.get(cfg.name, {}).get(field)
