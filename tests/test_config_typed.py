"""Typed configuration: every section a pydantic model, validated once; finite values only; a
strict seed; one intervention tolerance. Refusals go through the CLI (exit 2, one line)."""

from __future__ import annotations

import math
import typing
from pathlib import Path
from typing import Any

import pytest
from pydantic import BaseModel

from cli_helpers import assert_refused
from conftest import Runner
from safeplatoon.config import (
    Config,
    ConfigError,
    ConformalConfig,
    MAPPOConfig,
    PlatoonConfig,
    SafetyConfig,
    build_config,
)


def test_sections_are_typed_models() -> None:
    cfg = build_config({"safety": {"mode": "coop"}, "mappo": {"envs": 8}, "conformal": {"eps": 0.05}})
    assert isinstance(cfg.safety, SafetyConfig) and cfg.safety.mode == "coop"
    assert isinstance(cfg.mappo, MAPPOConfig) and cfg.mappo.envs == 8 and cfg.mappo.rollout_steps == 256
    assert isinstance(cfg.conformal, ConformalConfig) and cfg.conformal.eps == 0.05
    # the model-level checks of a section name the section's field
    with pytest.raises(ConfigError, match=r"^field 'mappo.envs': 3 does not divide"):
        build_config({"mappo": {"envs": 3}})


def _float_paths(model: type[BaseModel], prefix: str = "") -> list[str]:
    """Every float field of the config tree (walked from the models' annotations)."""
    out = []
    for name, f in model.model_fields.items():
        ann = f.annotation
        if typing.get_origin(ann) in (dict, list):  # hdv_params: checked below, keyed by vehicle
            continue
        args = typing.get_args(ann) or (ann,)
        path = f"{prefix}{name}"
        if typing.get_origin(ann) is tuple and float in args:  # a (lo, hi) range: its first bound
            out.append(path + ".0")
        elif float in args:
            out.append(path)
        for a in args:
            if isinstance(a, type) and issubclass(a, BaseModel):
                out += _float_paths(a, path + ".")
    return out


def _nest(path: str, value: Any) -> dict[str, Any]:
    d: Any = value
    if path.endswith(".0"):  # a (lo, hi) range with a bad lower bound
        path, d = path[:-2], [value, 1.0]
    for k in reversed(path.split(".")):
        d = {k: d}
    return d


FLOAT_PATHS = _float_paths(Config)


def test_the_walk_found_the_float_fields() -> None:
    assert {"platoon.tau", "reward.w_global", "safety.intervention_tol", "mappo.actor_lr",
            "conformal.scenario.magnitude"} <= set(FLOAT_PATHS)
    assert len(FLOAT_PATHS) > 50


@pytest.mark.parametrize("value", [math.inf, -math.inf, math.nan])
def test_every_float_field_refuses_non_finite(value: float) -> None:
    for path in FLOAT_PATHS:
        with pytest.raises(ConfigError) as ei:
            build_config(_nest(path, value))
        msg = str(ei.value)
        assert msg.startswith(f"field '{path}'") and "finite" in msg and "\n" not in msg, msg
    for key in (1, 3):  # per-HDV parameters too
        with pytest.raises(ConfigError, match=rf"^field 'platoon.hdv_params.{key}.alpha': .*finite"):
            build_config({"platoon": {"hdv_params": {key: {"alpha": value}}}})


@pytest.mark.parametrize(
    ("yaml_line", "field"),
    [
        ("platoon: {tau: .inf}", "platoon.tau"),
        ("platoon: {v_star: .inf}", "platoon.v_star"),
        ("reward: {w_global: .nan}", "reward.w_global"),
        ("scenario: {head_noise_std: .inf}", "scenario.head_noise_std"),
        ("platoon: {a_min: -.inf}", "platoon.a_min"),
        ("platoon: {hdv_params: {1: {alpha: .inf}}}", "platoon.hdv_params.1.alpha"),
        ("platoon: {th_v_min: .inf}", "platoon.th_v_min"),
        ("seed: true", "seed"),
        ("seed: 4294967296", "seed"),
        ("seed: -1", "seed"),
        ("safety: {intervention_tol: .nan}", "safety.intervention_tol"),
        ("mappo: {actor_lr: .inf}", "mappo.actor_lr"),
        ("conformal: {eps: .nan}", "conformal.eps"),
    ],
)
def test_yaml_config_refused_through_the_cli(tmp_path: Path, cli: Runner, yaml_line: str, field: str) -> None:
    f = tmp_path / "c.yaml"
    f.write_text(yaml_line + "\n")
    out = tmp_path / "never"
    assert_refused(cli("simulate", "--config", str(f), "--out", str(out)), f"field '{field}'")
    assert not out.exists()


def test_seed_true_refused_by_the_console_script(tmp_path: Path, cli_subprocess: Runner) -> None:
    f = tmp_path / "c.yaml"
    f.write_text("seed: true\n")
    assert_refused(cli_subprocess("simulate", "--config", str(f), "--out", str(tmp_path / "o")),
                   "field 'seed'", "valid integer")


def test_seed_range_is_the_documented_one() -> None:
    assert build_config({"seed": 2**32 - 1}).seed == 2**32 - 1
    assert build_config({"conformal": {"seed": 0}}).conformal.seed == 0
    with pytest.raises(ConfigError, match=r"^field 'conformal.seed'"):
        build_config({"conformal": {"seed": True}})


@pytest.mark.parametrize(
    ("args", "field"),
    [
        (["simulate", "--scenario", "brake", "--magnitude", "inf"], "scenario.magnitude"),
        (["simulate", "--scenario", "brake", "--duration", "inf"], "scenario.duration"),
        (["simulate", "--scenario", "brake", "--start", "inf"], "scenario.start"),
        (["simulate", "--scenario", "sine", "--period", "inf"], "scenario.period"),
        (["simulate", "--scenario", "brake", "--magnitude", "nan"], "scenario.magnitude"),
        (["regions", "--scenario", "brake", "--controllers", "m1", "--magnitudes", "0:inf"], "magnitudes"),
        (["regions", "--scenario", "brake", "--controllers", "m1", "--durations", "1:inf"], "durations"),
    ],
)
def test_float_flags_refuse_non_finite(tmp_path: Path, cli: Runner, args: list[str], field: str) -> None:
    out = tmp_path / "never"
    assert_refused(cli(*args, "--out", str(out)), f"field '{field}'", "finite")
    assert not out.exists()


def test_one_intervention_tolerance() -> None:
    assert "intervention_tol" in SafetyConfig.model_fields
    assert "intervention_tol" not in MAPPOConfig.model_fields
    with pytest.raises(ConfigError, match=r"^field 'mappo.intervention_tol': unknown field"):
        build_config({"mappo": {"intervention_tol": 1e-3}})
    # checkpoints written before the move still load (they hold the value that is now the default)
    old = {**MAPPOConfig().model_dump(), "intervention_tol": 1e-3}
    assert MAPPOConfig.from_checkpoint(old) == MAPPOConfig()
    assert SafetyConfig().intervention_tol == 1e-3


def test_layout_fixture_builds_each_layout(layout: PlatoonConfig) -> None:
    assert all(1 <= c <= layout.n for c in layout.cavs) and layout.hdvs
