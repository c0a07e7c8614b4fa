"""One documented configuration for the whole package (highway-env style).

Every field that the paper leaves open carries a comment saying where its default comes from:
``[paper ...]`` for a value printed in the paper, ``[SPEC default]`` / ``[SPEC correction]``
for a choice fixed by SPEC.md, ``[ours]`` for a choice of this package.

Configs are read from YAML or TOML files (:func:`load_config`); command-line flags override
file values (:func:`merge_overrides`). Validation errors are turned into one line naming the
field and what is allowed (:class:`ConfigError`).
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from .baselines import LinearConfig
from .drivers import DriversConfig, V2VConfig
from .train_mix import TrainMixConfig

ModelName = Literal["fvd", "ovm", "idm"]
ScenarioName = Literal["training", "brake", "hdv-accel", "sine", "replay"]
SCENARIOS: tuple[str, ...] = ("training", "brake", "hdv-accel", "sine", "replay")
# The paper's benchmarks M1-M5 (Sec. IV; SPEC section 4)
CONTROLLERS: tuple[str, ...] = ("m1", "m2", "m3", "m4", "m5")


class ConfigError(ValueError):
    """A configuration value is not allowed. ``str(err)`` is one line for the user."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False)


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
    dt: float = Field(0.1, gt=0, le=1.0)  # [paper Sec. IV-A] step length, forward Euler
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
    magnitude: float | None = Field(None, ge=0)  # m/s^2 (brake, hdv-accel, sine amplitude)
    duration: float | None = Field(None, ge=0)  # s
    start: float | None = Field(None, ge=0)  # s
    vehicle: int | None = Field(None, ge=0)  # disturbed vehicle (brake: 0 = head)
    period: float | None = Field(None, gt=0)  # s (sine)
    trace: str | None = None  # CSV of a recorded head-vehicle velocity (replay)
    # sine reading [SPEC section 2 note]: "sin" a_0 = A sin(2 pi t / T) (today's, raises the head's
    # mean speed by A T / (2 pi)); "cos" a_0 = A cos(2 pi t / T), v_0 oscillates around v*
    sine_phase: Literal["sin", "cos"] = "sin"
    head_noise_std: float = Field(0.2, ge=0)  # [paper Sec. IV-A] training: std of v_0 noise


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


class Config(_Strict):
    """Top-level configuration; later modules add their own sections."""

    platoon: PlatoonConfig = PlatoonConfig()
    scenario: ScenarioConfig = ScenarioConfig()
    reward: RewardConfig = RewardConfig()
    seed: int = Field(0, ge=0)
    drivers: DriversConfig = DriversConfig()  # HDV driver population (safeplatoon.drivers)
    v2v: V2VConfig = V2VConfig()  # V2V / sensing imperfections of the CAVs' view (safeplatoon.drivers)
    linear: LinearConfig = LinearConfig()  # classical CTH-ACC baseline (safeplatoon.baselines)
    train_mix: TrainMixConfig = TrainMixConfig()  # RL training disturbances (safeplatoon.train_mix)
    # Extension sections (safety, conformal, mappo, ...) are free-form here and validated by
    # the module that owns them, so this file never needs to know their fields.
    safety: dict[str, Any] = {}
    conformal: dict[str, Any] = {}
    mappo: dict[str, Any] = {}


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


def scenario_value(cfg: ScenarioConfig, field: str) -> float | None:
    """The scenario's value for ``field``: the user's, else the scenario default."""
    val = getattr(cfg, field)
    if val is not None:
        return val
    return SCENARIO_DEFAULTS.get(cfg.name, {}).get(field)
