"""Config section ``sumo``: how the SUMO backend (:mod:`safeplatoon.backends.sumo`) builds its
vehicles. Pure pydantic, no SUMO import, so :mod:`safeplatoon.config` can hold it.

Parameter mapping (our HDV fields -> SUMO ``vType`` attributes, one type per HDV)
--------------------------------------------------------------------------------
==============  =====================  ==================================================
ours            SUMO                   note
==============  =====================  ==================================================
``v0``          ``maxSpeed``,          desired speed; SUMO's IDM uses
                ``desiredMaxSpeed``    ``min(maxSpeed, laneSpeed * speedFactor)``: the lane
                                       allows 100 m/s and ``speedFactor = 1``,
                                       ``speedDev = 0``, so it is ``v0``
``T``           ``tau``                time headway (Krauss: reaction time ``tau``)
``s0``          ``minGap``             jam distance; SUMO's gap excludes ``minGap`` and its
                                       IDM adds it back, so ``s*`` = ours
``a``           ``accel``              maximum acceleration
``b``           ``decel``,             comfortable deceleration (``2 sqrt(a b)`` in ``s*``);
                ``apparentDecel``      ``apparentDecel`` = ``decel`` (what followers assume)
``delta``       ``delta``              acceleration exponent (IDM, EIDM)
(``a_min``)     ``emergencyDecel``     ``max(b, -platoon.a_min)`` unless set here: SUMO then
                                       clamps braking where ours clips at ``a_min``
(``dt``)        ``stepping``           IDM/EIDM internal step = ``platoon.dt``: one IDM
                                       update per step, as ours
(length)        ``length``             ``vehicle_length`` below; spacing stays bumper to
                                       bumper: ``s_i = x_{i-1} - length - x_i``
--              ``sigma``              ``sigma`` below for Krauss, 0 for IDM/EIDM
==============  =====================  ==================================================

HDVs are driven by ``hdv_model`` whatever their model in ``platoon`` (SUMO has no FVD/OVM):
an HDV takes the IDM fields of its own parameters, which for an FVD/OVM driver are the IDM
defaults of :mod:`safeplatoon.platoon.models` (equilibrium ``s = 20`` m at ``v = 15`` m/s, the paper's
``s*, v*``). The head and the CAVs are of types ``length = vehicle_length``, ``minGap = 0``,
``accel = decel = apparentDecel = emergencyDecel = max(a_max, -a_min)``, ``maxSpeed`` = the
lane's; they are commanded every step in speed mode 0 (see the backend).
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

SumoModel = Literal["idm", "eidm", "krauss"]
# SUMO's carFollowModel names
SUMO_MODEL_NAMES: dict[str, str] = {"idm": "IDM", "eidm": "EIDM", "krauss": "Krauss"}


class SumoConfig(BaseModel):
    """Section ``sumo`` (module docstring for the parameter mapping)."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)

    hdv_model: SumoModel = "idm"  # [ours] SUMO car-following model of every HDV
    # [SUMO default] Krauss driver imperfection (dawdling) sigma in [0, 1]; only used by krauss
    sigma: float = Field(0.5, ge=0.0, le=1.0)
    vehicle_length: float = Field(5.0, gt=0)  # [SUMO default, passenger car] m, every vehicle
    # [ours] HDV emergencyDecel (m/s^2); None = max(b, -platoon.a_min), SUMO's hardest braking
    emergency_decel: float | None = Field(None, gt=0)
    # [ours] lane length before the last vehicle's rear bumper at the start (m)
    start_margin: float = Field(10.0, ge=0)
    # [ours] network file; None = the committed single straight lane (data/sumo/net.xml)
    net_file: str | None = None
    # [ours] extra vType attributes of every HDV, written as given (e.g. EIDM's "sigmaleader");
    # the mapped attributes of the module docstring cannot be overridden here
    hdv_type_params: dict[str, float] = {}
    # [ours] Ray tasks a batch of SUMO episodes is split into (libsumo: one simulation per process);
    # 1 = every episode in this process. Results do not depend on it (episode b depends only on
    # (cfg, seed, b)); safeplatoon.backends.dispatch
    workers: int = Field(1, ge=1, le=256)

    @field_validator("hdv_type_params")
    @classmethod
    def _names(cls, v: dict[str, float]) -> dict[str, float]:
        bad = [k for k in v if not k.isidentifier() or k in MAPPED_ATTRIBUTES]
        if bad:
            raise ValueError(
                f"{bad} not allowed (names must be SUMO vType attributes other than the mapped "
                f"{', '.join(MAPPED_ATTRIBUTES)})"
            )
        return v


MAPPED_ATTRIBUTES: tuple[str, ...] = (
    "id", "carFollowModel", "length", "minGap", "maxSpeed", "desiredMaxSpeed", "speedFactor", "speedDev",
    "accel", "decel", "apparentDecel", "emergencyDecel", "tau", "delta", "stepping", "sigma",
)
