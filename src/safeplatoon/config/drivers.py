"""Config sections ``drivers`` (HDV driver populations) and ``v2v`` (what the CAVs observe).

This module holds only the pydantic models, so that :mod:`safeplatoon.config` can import it.
The code that uses them lives in :mod:`safeplatoon.platoon.population` (per-episode, per-vehicle HDV
parameter draws; :func:`~safeplatoon.platoon.population.build_hdv_params`) and
:mod:`safeplatoon.loop.observation` (the batched V2V / sensing filter,
:class:`~safeplatoon.loop.observation.ObservationFilter`).

Populations (``drivers.population``)
------------------------------------
``paper``          the paper's deterministic FVD (Sec. IV-A), parameters from ``platoon`` exactly
                   as before: no random number is drawn, no code path changes.
``noisy``          ``paper`` plus zero-mean Gaussian acceleration noise of std ``noise_std`` on
                   every HDV, through the simulator's own noise path (``platoon.hdv_noise_std``
                   with ``noise_std`` in its place; a per-HDV ``hdv_params.<i>.noise_std`` wins).
``heterogeneous``  every HDV of every environment draws its parameters of model
                   ``heterogeneous_model`` uniformly from the ranges below, at every episode.
``mixed``          every HDV of every environment also draws its model, uniformly from
                   ``mixed_models``, then that model's parameters.
``holdout``        IDM drivers from ``holdout_idm``, ranges disjoint from ``idm`` in at least one
                   parameter (checked): a population no predictor calibrated on ``paper``,
                   ``noisy``, ``heterogeneous`` or ``mixed`` has seen (distribution-shift test).

Drawn populations start every episode at the equilibrium of the drawn parameters at ``v*``
(see :mod:`safeplatoon.platoon.population`). Ranges are ``[lo, hi]`` pairs; a draw is
``lo + (hi - lo) U`` with ``U ~ U[0, 1)``; ``lo == hi`` fixes the value.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

DriverModel = Literal["fvd", "ovm", "idm"]  # = config.ModelName (kept here: config imports us)
PopulationName = Literal["paper", "noisy", "heterogeneous", "mixed", "holdout"]
POPULATIONS: tuple[str, ...] = ("paper", "noisy", "heterogeneous", "mixed", "holdout")
Range = tuple[float, float]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)


# (lower limit, strict?) of every ranged parameter; "a_hi" etc. as in safeplatoon.platoon.models
_LIMITS: dict[str, tuple[float, bool]] = {
    "alpha": (0.0, True),
    "beta": (0.0, False),
    "s_st": (0.0, False),
    "s_go": (0.0, True),
    "v_max": (0.0, True),
    "a_hi": (0.0, True),
    "v0": (0.0, True),
    "T": (0.0, True),
    "s0": (0.0, False),
    "a": (0.0, True),
    "b": (0.0, True),
    "delta": (0.0, True),
}


class _Ranges(_Section):
    """Common checks: ``lo <= hi`` and each bound inside the parameter's domain."""

    @model_validator(mode="after")
    def _check_ranges(self) -> _Ranges:
        for name in type(self).model_fields:
            val = getattr(self, name)
            if not isinstance(val, tuple):
                continue
            lo, hi = val
            if lo > hi:
                raise ValueError(f"{name}: lower bound {lo} exceeds upper bound {hi}")
            if name == "a_lo":
                if hi >= 0:
                    raise ValueError(f"{name}: bounds must be < 0, got [{lo}, {hi}]")
                continue
            lim, strict = _LIMITS[name]
            if lo < lim or (strict and lo <= lim):
                op = ">" if strict else ">="
                raise ValueError(f"{name}: bounds must be {op} {lim}, got [{lo}, {hi}]")
        s_st, s_go = getattr(self, "s_st", None), getattr(self, "s_go", None)
        if s_st is not None and s_go is not None and s_go[0] <= s_st[1]:
            raise ValueError(f"s_go: lower bound {s_go[0]} must exceed s_st's upper bound {s_st[1]}")
        return self


class FVDRanges(_Ranges):
    """FVD ranges. [Wang et al. 2023, DeeP-LCC, IEEE T-ITS; public code
    ``data_generation/data_hdvParameter.m`` (soc-ucsd/DeeP-LCC), its random heterogeneous case]:
    ``alpha = 0.4 + 0.4 U``, ``beta = 0.7 + 0.4 U``, ``s_go = 30 + 10 U``, ``s_st = 5``,
    ``v_max = 30``. (Their model is the OVM/FVD law of the paper; the paper's 0.6 / 0.9 / 35 are
    the centres.)"""

    alpha: Range = (0.4, 0.8)  # [DeeP-LCC code, see class docstring] 1/s
    beta: Range = (0.7, 1.1)  # [DeeP-LCC code] 1/s
    s_st: Range = (5.0, 5.0)  # [DeeP-LCC code, paper Sec. IV-A] m
    s_go: Range = (30.0, 40.0)  # [DeeP-LCC code] m; equilibrium spacing at v* = 15: 17.5-22.5 m
    v_max: Range = (30.0, 30.0)  # [DeeP-LCC code; SPEC default v_max = 30] m/s


class OVMRanges(FVDRanges):
    """OVM ranges: the FVD law's ranges [DeeP-LCC code, as :class:`FVDRanges`] plus the driver's
    acceleration saturation, fixed at DeeP-LCC's ``[-5, 2]`` m/s^2 (``acel_max = 2``,
    ``dcel_max = -5`` in their simulations). Jin & Orosz (2014, Transp. Res. C 46) use the same
    cosine ``V`` (``h_st = 5``, ``h_go = 35``, ``v_max = 30``); I do not recall a sampled
    (alpha, beta) range of theirs with confidence, so none is taken from them."""

    a_lo: Range = (-5.0, -5.0)  # [DeeP-LCC code] m/s^2
    a_hi: Range = (2.0, 2.0)  # [DeeP-LCC code] m/s^2
    emergency_braking: bool = True  # [DeeP-LCC] kinematic emergency-braking rule on


class IDMRanges(_Ranges):
    """IDM ranges, centred on the typical values of Treiber & Kesting, "Traffic Flow Dynamics"
    (Springer 2013), Table 11.2 (highway: ``v0 = 120 km/h``, ``T = 1.0 s`` (1.5 s in the original
    IDM paper, Treiber et al. 2000), ``s0 = 2 m``, ``a = 1.0``, ``b = 1.5 m/s^2``, ``delta = 4``).
    The spreads are [ours]: I am not certain of calibrated bounds (e.g. Kesting & Treiber 2008,
    TRR 2088; Punzo et al. 2021, Transp. Res. C) to the digit, so none is cited as their
    source. Equilibrium spacing at ``v* = 15``: about 16.8-26.1 m."""

    v0: Range = (28.0, 34.0)  # [ours, around 120 km/h = 33.3 m/s] m/s (must exceed v*)
    T: Range = (1.0, 1.5)  # [Treiber & Kesting 2013 / Treiber et al. 2000 values as bounds] s
    s0: Range = (1.5, 2.5)  # [ours, around 2 m] m
    a: Range = (0.8, 1.5)  # [ours, around 1.0] m/s^2
    b: Range = (1.2, 2.0)  # [ours, around 1.5] m/s^2
    delta: Range = (4.0, 4.0)  # [Treiber & Kesting 2013]


def _holdout_default() -> IDMRanges:
    # [ours] aggressive drivers: short headways and strong accelerations, disjoint from
    # IDMRanges() in T, a and b (equilibrium spacing at v* = 15: about 10.2-15.7 m)
    return IDMRanges(v0=(28.0, 34.0), T=(0.6, 0.9), s0=(1.0, 1.5), a=(1.6, 2.5), b=(2.1, 3.0))


class DriversConfig(_Section):
    """Section ``drivers``: which HDV population the simulator drives (module docstring)."""

    population: PopulationName = "paper"  # [paper Sec. IV-A] deterministic FVD by default
    # [ours] std of the Gaussian acceleration noise of `noisy` drivers (m/s^2). Stochastic
    # car-following studies put human acceleration noise at 0.1-0.5 m/s^2; 0.3 is the
    # middle of that band, not a number I can attribute to one paper. For scale: DeeP-LCC adds
    # U(-0.1, 0.1) m/s^2 white noise (std 0.058) to its HDVs (code: acel_noise = 0.1).
    noise_std: float = Field(0.3, ge=0)
    heterogeneous_model: DriverModel = "fvd"  # [ours] model of `heterogeneous` drivers
    mixed_models: list[DriverModel] = ["fvd", "ovm", "idm"]  # [ours] models drawn in `mixed`
    fvd: FVDRanges = FVDRanges()
    ovm: OVMRanges = OVMRanges()
    idm: IDMRanges = IDMRanges()
    holdout_idm: IDMRanges = Field(default_factory=_holdout_default)

    @model_validator(mode="after")
    def _check(self) -> DriversConfig:
        if len(set(self.mixed_models)) < 2 or len(set(self.mixed_models)) != len(self.mixed_models):
            raise ValueError(
                f"mixed_models: needs at least two distinct models of fvd, ovm, idm, got {self.mixed_models}"
            )
        disjoint = [
            k for k in IDMRanges.model_fields
            if getattr(self.holdout_idm, k)[1] < getattr(self.idm, k)[0]
            or getattr(self.holdout_idm, k)[0] > getattr(self.idm, k)[1]
        ]
        if not disjoint:
            raise ValueError(
                "holdout_idm: its ranges must be disjoint from drivers.idm in at least one parameter"
            )
        return self

    @property
    def drawn(self) -> bool:
        """True for the populations whose parameters are drawn per episode and vehicle."""
        return self.population in ("heterogeneous", "mixed", "holdout")


NOISE_STD_S_MAX = 20.0  # m: v2v.noise_std_s at most the paper's s* (V2VConfig)
NOISE_STD_V_MAX = 15.0  # m/s: v2v.noise_std_v at most the paper's v* (V2VConfig)


class V2VConfig(_Section):
    """Section ``v2v``: imperfections of what the CAVs observe (policy input and the safety
    layer's state), never of the simulator's truth. All off by default [ours]: then no filter is
    built and every run is bit-for-bit as before. Applied per observed vehicle ``0..n`` (the
    packet of vehicle ``i``: ``s_i``, ``v_i`` and its last acceleration ``a_i``), in the order
    delay -> sensor noise (a velocity reading below 0 is read as 0) -> packet loss (see
    :class:`safeplatoon.loop.observation.ObservationFilter`)."""

    delay_steps: int = Field(0, ge=0, le=50)  # [ours] observation delay k (steps of platoon.dt)
    loss_prob: float = Field(0.0, ge=0.0, lt=1.0)  # [ours] packet loss p per (env, vehicle, step)
    # [ours] Gaussian sensor noise on s (m) and v (m/s), at most the paper's equilibrium spacing
    # s* = 20 m and velocity v* = 15 m/s (Sec. IV-A): a larger error std leaves a reading no
    # information, the braking barrier's worst-case continuation grows with the readings (past
    # its horizon near 1e4 m/s) and near 1e308 they overflow to inf. A noisy v below 0 reads as 0.
    noise_std_s: float = Field(0.0, ge=0.0, le=NOISE_STD_S_MAX)
    noise_std_v: float = Field(0.0, ge=0.0, le=NOISE_STD_V_MAX)

    @property
    def active(self) -> bool:
        return (
            self.delay_steps > 0 or self.loss_prob > 0 or self.noise_std_s > 0 or self.noise_std_v > 0
        )
