"""``safeplatoon regions`` (:mod:`safeplatoon.commands.regions`) as a user runs it: the schema of
``regions.json``, its refusals, and ``--cav-barrier`` (the rows of the braking variants)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cli_helpers import assert_refused, safeplatoon
from conftest import Runner


@pytest.mark.slow
def test_regions_cli_schema(tmp_path: Path) -> None:
    out = tmp_path / "reg"
    res = safeplatoon(
        "regions",
        "--scenario",
        "brake",
        "--controllers",
        "m1",
        "--grid",
        "3",
        "--steps",
        "150",
        "--out",
        str(out),
    )
    assert res.returncode == 0, res.stderr
    d = json.loads((out / "regions.json").read_text())
    assert set(d) == {"m1"}
    r = d["m1"]
    assert r["magnitudes"] == [1.0, 4.5, 8.0] and r["durations"] == [1.0, 4.5, 8.0]
    assert len(r["safe"]) == 3 and all(len(row) == 3 for row in r["safe"])
    assert r["area"] == sum(map(sum, r["safe"])) * 3.5 * 3.5
    assert (out / "regions.png").stat().st_size > 1000


def test_regions_cli_bad_input(tmp_path: Path, cli: Runner) -> None:
    out = tmp_path / "never"
    assert_refused(
        cli("regions", "--scenario", "brake", "--controllers", "m1,m9", "--out", str(out)),
        "controllers",
        "m1, m2",
    )
    assert_refused(
        cli("regions", "--scenario", "sine", "--controllers", "m1", "--out", str(out)), "--scenario"
    )
    assert_refused(
        cli(
            "regions", "--scenario", "brake", "--controllers", "m1", "--durations", "5", "--out", str(out)
        ),
        "durations",
        "LO:HI",
    )
    assert not out.exists()


def test_regions_and_train_flags(cli: Runner, tmp_path: Path) -> None:
    res = cli("regions", "--scenario", "brake", "--controllers", "m1,m5", "--grid", "2", "--steps", "150",
              "--cav-barrier", "braking", "--out", str(tmp_path / "r"))
    assert res.returncode == 0, res.stderr
    assert set(json.loads((tmp_path / "r" / "regions.json").read_text())) == {"m1", "m5-braking"}
    assert_refused(cli("regions", "--scenario", "brake", "--controllers", "m5,m5-braking", "--cav-barrier",
                       "braking", "--out", str(tmp_path / "r2")), "field 'controllers'", "distinct")
    assert_refused(cli("train", "--method", "m3", "--cav-barrier", "braking", "--out", str(tmp_path / "t")),
                   "field 'safety.cav_barrier'")
    assert not (tmp_path / "t").exists()
