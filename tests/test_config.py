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
    read_config_file,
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


@pytest.mark.parametrize(
    ("text", "key", "line"),
    [
        ("seed: 1\nseed: 2\n", "'seed'", 2),
        ("platoon:\n  steps: 5\n  n: 7\n  steps: 6\n", "'platoon.steps'", 4),
        ("platoon: {cavs: [2, 4], tau: 1.0, tau: 1.5}\n", "'platoon.tau'", 1),
        ("platoon:\n  hdv_params:\n    1: {alpha: 0.6, alpha: 0.7}\n", "'platoon.hdv_params.1.alpha'", 3),
        ("scenario: {name: brake}\nplatoon: {steps: 5}\nscenario: {name: sine}\n", "'scenario'", 3),
    ],
)
def test_yaml_key_given_twice_is_refused(tmp_path: Path, cli: Runner, text: str, key: str, line: int) -> None:
    """PyYAML keeps the last of two equal keys silently; the config refuses them at any depth,
    naming the key's place and line (TOML parsers refuse them already)."""
    f = tmp_path / "c.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError) as exc:
        read_config_file(f)
    assert str(exc.value) == (f"field 'config': {str(f)!r} gives the key {key} (line {line}) twice; "
                              "allowed: each key once")
    out = tmp_path / "never"
    assert_refused(cli("simulate", "--config", str(f), "--out", str(out)), "field 'config'", key, "twice")
    assert not out.exists()


def test_toml_key_given_twice_and_yaml_merge_keys(tmp_path: Path, cli_subprocess: Runner) -> None:
    """The console script refuses a key given twice in YAML as in TOML; merge keys, aliases and
    keys of different types are no duplicates."""
    y = tmp_path / "d.yaml"
    y.write_text("platoon: {steps: 5}\nplatoon: {steps: 6}\n")
    out = tmp_path / "never"
    assert_refused(cli_subprocess("simulate", "--config", str(y), "--out", str(out)), "field 'config'",
                   "'platoon' (line 2) twice")
    t = tmp_path / "c.toml"
    t.write_text("[platoon]\nsteps = 5\nsteps = 6\n")
    out = tmp_path / "never"
    assert_refused(cli_subprocess("simulate", "--config", str(t), "--out", str(out)), "field 'config'",
                   "malformed file")
    assert not out.exists()
    y = tmp_path / "m.yaml"  # a merge key is no duplicate: the mapping's own key overrides it
    y.write_text("platoon:\n  <<: {steps: 5, tau: 1.5}\n  steps: 7\n")
    assert read_config_file(y) == {"platoon": {"steps": 7, "tau": 1.5}}
    y.write_text("a: &x {steps: 5}\nb: *x\n")  # an alias is no duplicate either
    assert read_config_file(y) == {"a": {"steps": 5}, "b": {"steps": 5}}
    y.write_text("platoon: {1: 2, '1': 3}\n")  # the int 1 and the string '1' are two keys
    assert read_config_file(y) == {"platoon": {1: 2, "1": 3}}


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


# ---------------------------------------------------------------------------- mappo presets
def test_paper_preset_is_the_default_and_sets_nothing() -> None:
    """``mappo.preset: paper`` gives exactly the defaults (the paper's settings)."""
    default = MAPPOConfig()
    assert default.preset == "paper" and default.observation == "paper"
    assert MAPPOConfig(preset="paper") == default
    assert MAPPOConfig(preset="paper").minibatches == 4


def test_candidate_preset_fills_the_fields_not_given() -> None:
    from safeplatoon.config import MAPPO_PRESETS

    m = build_config({"mappo": {"preset": "candidate"}}).mappo
    assert MAPPO_PRESETS["candidate"]  # the candidate sets something
    for k, v in MAPPO_PRESETS["candidate"].items():
        assert getattr(m, k) == v, k
    assert (m.minibatches, m.observation) == (32, "relative")
    # fields the preset does not name keep their defaults
    assert (m.epochs, m.batch_size, m.actor_lr) == (10, 2048, 3e-4)


@pytest.mark.parametrize("source", ["file", "flag"])
def test_explicit_fields_win_over_the_preset(tmp_path: Path, source: str) -> None:
    """A field given explicitly (in the file, or as a flag override) is kept; the rest of the
    preset still applies."""
    from safeplatoon.config import load_config

    f = tmp_path / "c.yaml"
    if source == "file":
        f.write_text("mappo: {preset: candidate, minibatches: 8}\n")
        m = load_config(f).mappo
    else:
        f.write_text("mappo: {preset: candidate}\n")
        m = load_config(f, {"mappo": {"observation": "paper"}}).mappo
    if source == "file":
        assert (m.minibatches, m.observation) == (8, "relative")
    else:
        assert (m.minibatches, m.observation) == (32, "paper")


def test_a_preset_survives_a_dump_and_reload() -> None:
    """Configs are rebuilt from their dumps (methods, sweeps, checkpoints): the same settings."""
    cfg = build_config({"mappo": {"preset": "candidate", "minibatches": 16}})
    again = build_config(cfg.model_dump(mode="json"))
    assert again == cfg and again.mappo.minibatches == 16 and again.mappo.observation == "relative"


@pytest.mark.parametrize(("yaml_line", "field", "allowed"), [
    ("mappo: {preset: fast}", "mappo.preset", "'paper' or 'candidate'"),
    ("mappo: {preset: [candidate]}", "mappo.preset", "'paper' or 'candidate'"),
    ("mappo: {observation: absolute}", "mappo.observation",
     "'paper', 'relative', 'predecessor' or 'neighbours'"),
    ("mappo: {relative_headway: 0}", "mappo.relative_headway", "greater than 0"),
])
def test_bad_preset_or_observation_refused(
    tmp_path: Path, cli: Runner, yaml_line: str, field: str, allowed: str
) -> None:
    f = tmp_path / "c.yaml"
    f.write_text(yaml_line + "\n")
    out = tmp_path / "never"
    assert_refused(cli("simulate", "--config", str(f), "--out", str(out)), f"field '{field}'", allowed)
    assert not out.exists()
