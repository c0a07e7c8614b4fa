"""The ``safety`` config section (SPEC.md section 6), validated here because ``Config.safety`` is
a free-form dict owned by this package.

Every field says where its default comes from: ``[paper ...]``, ``[SPEC default]`` /
``[SPEC correction]`` or ``[ours]``. ``tau``, ``a_min`` and ``a_max`` are *not* repeated here: the
layer reads them from ``platoon.tau`` / ``platoon.a_min`` / ``platoon.a_max``.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from ..config import SAFETY_MODES, Config, ConfigError, SafetyMode, format_validation_error

__all__ = ["SAFETY_MODES", "SafetyConfig", "SafetyMode", "safety_config"]


class SafetyConfig(BaseModel):
    """Cooperative CBF safety layer (paper Sec. III-B, III-D; SPEC.md section 6)."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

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
    # [ours] |u_safe| of a CAV above which its step counts as an intervention.
    intervention_tol: float = Field(1e-6, ge=0)
    # [ours] CAV slots of the prediction are replaced by the other CAVs' current nominal actions
    # (V2V intention sharing). Off by default: the paper predicts other CAVs (Sec. III-C).
    share_nominal: bool = False

    @property
    def enabled(self) -> bool:
        return self.mode != "none"


def safety_config(source: Config | dict[str, Any] | SafetyConfig | None) -> SafetyConfig:
    """Validate the ``safety`` section (of a :class:`Config`, or a plain dict) into a
    :class:`SafetyConfig`; a bad value raises :class:`ConfigError` with one line."""
    if isinstance(source, SafetyConfig):
        return source
    data = source.safety if isinstance(source, Config) else (source or {})
    try:
        return SafetyConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, prefix="safety")) from None
