"""Config section ``linear``: the classical CAV baseline
(:class:`~safeplatoon.loop.controllers.LinearController`).

Only the pydantic model lives here, so that :mod:`safeplatoon.config` can import it.

The controller is the constant-time-headway (CTH) ACC feedback of the LCC / CACC literature,
in the form Milanés & Shladover use for their production-like ACC ("Modeling cooperative and
autonomous adaptive cruise control dynamic responses using experimental data", Transp. Res. C 48
(2014) 285-300, their ACC gap-control law ``a = k1 e + k2 (v_{i-1} - v_i)``, ``e`` the spacing
error to a constant-time-gap spacing)::

    u_i = clip( k_s (s_i - s_des(v_i)) + k_v (v_{i-1} - v_i), a_min, a_max ),
    s_des(v) = s_0 + T_h v.

Spacing rule [ours]: ``s_0 = s* - T_h v*`` by default (``standstill = None``), i.e. the CTH line
through the paper's equilibrium ``(s*, v*) = (20 m, 15 m/s)``: every episode starts at that
equilibrium, and with it ``(s*, v*)`` is a fixed point of the controller (zero error, zero
relative speed -> ``u = 0``), as it is for the HDVs' FVD. A CTH rule through the origin
(Milanés & Shladover's ``e = gap - t_hw v``) at ``T_h = 1.1 s`` would want 16.5 m at 15 m/s and
put a transient into the first seconds of every episode that no scenario asked for; set
``standstill = 0`` to get it. The rule ``s_des`` is the CAV's own: it reads only its own
``(s, v, v_prev)``, never the HDV model (paper Sec. II-A).

Behind a predecessor at constant speed ``v_p``, with ``x = s - s_des(v_p)`` and ``y = v - v_p``
(no clipping): ``dx/dt = -y``, ``dy/dt = k_s x - (k_s T_h + k_v) y``, characteristic polynomial
``lambda^2 + (k_s T_h + k_v) lambda + k_s``: at the defaults ``lambda = -0.1615 +- 0.4516 i``
(damping ratio 0.34, period 13.9 s). Under the simulator's forward Euler the error evolves as
``(x, y)_{k+1} = [[1, -dt], [dt k_s, 1 - dt (k_s T_h + k_v)]] (x, y)_k``, which
``tests/test_loop_controllers_linear.py`` checks the closed loop against.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class LinearConfig(BaseModel):
    """Section ``linear``: gains and spacing rule of the CTH-ACC baseline (module docstring)."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)

    # [Milanés & Shladover 2014, Transp. Res. C 48, ACC gap-control gains k1 = 0.23 s^-2,
    # k2 = 0.07 s^-1; the same numbers are SUMO's ACC model defaults (gc_gain_space 0.23,
    # gc_gain_speed 0.07), which SUMO documents as based on that paper]
    k_s: float = Field(0.23, gt=0)  # 1/s^2, gain on the spacing error s - s_des(v)
    k_v: float = Field(0.07, ge=0)  # 1/s, gain on the relative speed v_prev - v
    # [Milanés & Shladover 2014] time gap of their ACC experiments: 1.1 s is my recollection of
    # the setting they used (the shortest of the production ACC's gaps); I cannot check the page,
    # so treat the digit as unsure. s*/v* = 1.33 s would be the rule through the origin and
    # (s*, v*) together.
    time_headway: float = Field(1.1, gt=0)  # T_h (s)
    # s_0 (m); None = s* - T_h v* [ours]: the CTH line through the paper's equilibrium (3.5 m at
    # the defaults); 0 = Milanés & Shladover's rule e = gap - t_hw v
    standstill: float | None = Field(None, ge=0)
