"""Replay traces (scenarios.read_velocity_trace): every bad trace is refused with one line naming the
file, the row (with its line in the file) and the column; good traces load exactly."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cli_helpers import assert_refused, safeplatoon
from safeplatoon.config import ConfigError, PlatoonConfig, ScenarioConfig, build_config
from safeplatoon.platoon.scenarios import TRACE_T_MAX, TRACE_V_MAX, make_scenario, read_velocity_trace


def _refusal(tmp_path: Path, text: str) -> str:
    p = tmp_path / "trace.csv"
    p.write_text(text)
    with pytest.raises(ConfigError) as exc:
        read_velocity_trace(p)
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith("field 'scenario.trace': ") and str(p) in msg, msg
    return msg


@pytest.mark.parametrize(
    ("text", "row", "line", "col", "what"),
    [
        ("t,v\n0,15\n1\n", 2, 3, "v", "missing value"),  # the TypeError case
        ("t,v\n0,15\n1,\n", 2, 3, "v", "missing value"),
        ("t,v\n0,15\n,14\n", 2, 3, "t", "missing value"),
        ("t,v\n0,15\n1,fast\n", 2, 3, "v", "not a number"),
        ("t,v\n0,15\n1,nan\n", 2, 3, "v", "not finite"),
        ("t,v\n0,15\n1,inf\n", 2, 3, "v", "not finite"),
        ("t,v\n0,15\n1,-inf\n", 2, 3, "v", "not finite"),
        ("t,v\n0,15\ninf,14\n", 2, 3, "t", "not finite"),
        ("t,v\n0,15\n1,1e308\n", 2, 3, "v", "allowed: 0..150 m/s"),  # the v = 1e308
        ("t,v\n0,15\n1,150.001\n", 2, 3, "v", "allowed: 0..150 m/s"),
        ("t,v\n0,-0.5\n1,15\n", 1, 2, "v", "allowed: 0..150 m/s"),
        ("t,v\n0,15\n1e7,15\n", 2, 3, "t", "allowed: |t| <= 1e+06 s"),
        ("t,v\n0,15\n2,14\n1,13\n", 3, 4, "t", "strictly increasing"),
        ("t,v\n0,15\n0,14\n", 2, 3, "t", "strictly increasing"),
        ("t,vehicle,velocity\n0,0,15\n0,1,14\n1,0,nan\n", 3, 4, "velocity", "not finite"),
        ("t,vehicle,velocity\n0,0,15\n0,,14\n", 2, 3, "vehicle", "missing value"),
    ],
)
def test_bad_value_names_file_row_line_and_column(
    tmp_path: Path, text: str, row: int, line: int, col: str, what: str
) -> None:
    msg = _refusal(tmp_path, text)
    assert f"row {row} (line {line}), column {col!r}" in msg and what in msg, msg


@pytest.mark.parametrize(
    ("text", "n"), [("t,v\n", 0), ("t,v\n0,15\n", 1), ("t,vehicle,v\n0,0,15\n1,1,3\n", 1)]
)
def test_fewer_than_two_rows(tmp_path: Path, text: str, n: int) -> None:
    assert f"has {n} row(s) (of vehicle 0); allowed: at least 2" in _refusal(tmp_path, text)


def test_missing_column_and_missing_file(tmp_path: Path) -> None:
    assert "needs columns 't' and 'v'" in _refusal(tmp_path, "time,v\n0,1\n1,2\n")
    with pytest.raises(ConfigError, match="cannot read file"):
        read_velocity_trace(tmp_path / "absent.csv")


def test_good_traces_load_exactly_at_the_limits(tmp_path: Path) -> None:
    p = tmp_path / "ok.csv"
    p.write_text(f"t,v\n{-TRACE_T_MAX:g},0\n0,{TRACE_V_MAX:g}\n0.5, 12.25 \n{TRACE_T_MAX:g},3\n")
    t, v = read_velocity_trace(p)
    np.testing.assert_array_equal(t, [-1e6, 0.0, 0.5, 1e6])
    np.testing.assert_array_equal(v, [0.0, 150.0, 12.25, 3.0])
    # a platoon recording: only vehicle 0's rows, other vehicles' values are not read
    p.write_text("t,vehicle,velocity\n0,0,15\n0,1,999\n0.1,0,14.5\n0.1,1,-3\n")
    t, v = read_velocity_trace(p)
    np.testing.assert_array_equal(t, [0.0, 0.1])
    np.testing.assert_array_equal(v, [15.0, 14.5])
    pc = PlatoonConfig(steps=1)  # 0.1 s: the span of this trace (a run must stay within it)
    scen = make_scenario(ScenarioConfig(name="replay", trace=str(p)), pc, 2)
    assert scen.initial_head_velocity().tolist() == [15.0, 15.0]


def test_cli_replay_refuses_a_trace_row_without_value(tmp_path: Path) -> None:
    trace = tmp_path / "lead.csv"
    trace.write_text("t,v\n0,15\n1\n")
    out = tmp_path / "o"
    res = safeplatoon("simulate", "--scenario", "replay", "--trace", str(trace), "--steps", "20",
                      "--out", str(out))
    assert_refused(res, "scenario.trace", "row 2 (line 3), column 'v'", "missing value")
    assert not out.exists()


def test_a_trace_must_cover_the_runs_time_span(tmp_path: Path) -> None:
    """Outside its span a trace would be held at its first or last value (np.interp), so the
    recorded disturbance would silently be missing: the run's grid start + k dt, k = 0..steps,
    must lie within it. A grid that ends at the trace's last time in floating point (3 x 0.1 =
    0.30000000000000004 against 0.3) is covered."""
    p = tmp_path / "lead.csv"
    p.write_text("t,v\n0,15\n0.3,14\n")
    make_scenario(ScenarioConfig(name="replay", trace=str(p)), PlatoonConfig(steps=3), 1)  # exactly
    for steps, start, needs in ((4, None, "0..0.4"), (3, 0.1, "0.1..0.4")):
        with pytest.raises(ConfigError) as exc:
            sc = ScenarioConfig(name="replay", trace=str(p), start=start)
            make_scenario(sc, PlatoonConfig(steps=steps), 1)
        assert str(exc.value) == (
            f"field 'scenario.trace': {str(p)!r} spans t = 0..0.3 s; the run needs t = {needs} s (start "
            f"{needs.split('..')[0]} s + {steps} steps x 0.1 s); allowed: a trace that covers the run's time "
            "span (or fewer --steps, another --start)")
    p.write_text("t,v\n1,15\n5,14\n")  # starts after the run
    with pytest.raises(ConfigError, match=r"spans t = 1\.\.5 s; the run needs t = 0\.\.0\.3 s"):
        make_scenario(ScenarioConfig(name="replay", trace=str(p)), PlatoonConfig(steps=3), 1)


def test_a_trace_is_only_for_replay() -> None:
    for name in ("training", "brake", "hdv-accel", "sine"):
        with pytest.raises(ConfigError, match=rf"^field 'scenario.trace': only the replay scenario reads a "
                                              rf"trace, got scenario '{name}'"):
            build_config({"scenario": {"name": name, "trace": "lead.csv"}})
    assert build_config({"scenario": {"name": "replay", "trace": "lead.csv"}}).scenario.trace == "lead.csv"
