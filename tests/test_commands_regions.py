"""``safeplatoon regions`` (:mod:`safeplatoon.commands.regions`) as a user runs it: the schema of
``regions.json``, its refusals, ``--cav-barrier`` (the rows of the braking variants) and
``--grid-of reference`` (the reference's 12 x 12 grid, each controller set against the shipped
reference; bad values refused with one line before any work)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cli_helpers import assert_refused, safeplatoon
from conftest import Runner
from safeplatoon.evaluation.reference_regions import load_reference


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


@pytest.mark.slow
def test_grid_of_reference_writes_the_comparison(cli: Runner, tmp_path: Path) -> None:
    out = tmp_path / "ref"
    res = cli("regions", "--scenario", "hdv-accel", "--controllers", "m1", "--grid-of", "reference",
              "--out", str(out))
    assert res.returncode == 0, res.stderr
    line = "m1: 38/144 saved (reference 85), 47 missed, 0 beyond the reference, 0 outside the necessary bound"
    assert line in res.stdout
    d = json.loads((out / "regions.json").read_text())
    ref = load_reference()
    assert list(d) == ["m1"]
    m1 = d["m1"]
    assert m1["magnitudes"] == m1["durations"] == ref.magnitudes.tolist()  # exactly the file's grid
    assert m1["safe_cells"] == 38 and m1["cells"] == 144
    c = m1["reference"]
    assert (c["saved"], c["cells"], c["reference_saved"], c["necessary_allowed"]) == (38, 144, 85, 95)
    assert c["beyond"] == [] and c["outside_bound"] == []
    # missed: exactly the cells the reference saves and M1's safe matrix does not
    oracle = ref.saved["hdv-accel"]
    want = [[i, j] for i in range(12) for j in range(12) if oracle[i, j] and not m1["safe"][i][j]]
    assert c["missed"] == want and len(want) == 47
    assert (out / "regions.png").stat().st_size > 1000


@pytest.mark.parametrize(
    ("extra", "needles"),
    [
        (["--grid-of", "exact"], ("--grid-of", "'exact' is not 'reference'")),
        (["--grid-of", "reference", "--grid", "12"], ("field 'grid_of'", "without --grid")),
        (["--grid-of", "reference", "--magnitudes", "1:8"], ("field 'grid_of'", "without --magnitudes")),
        (["--grid-of", "reference", "--durations", "1:8", "--grid", "3"],
         ("field 'grid_of'", "without --grid, --durations")),
        (["--grid-of", "reference", "--steps", "300"], ("field 'platoon.steps'", "1000 only")),
        (["--grid-of", "reference", "--drivers", "noisy"], ("field 'drivers.population'", "paper drivers")),
        (["--grid-of", "reference", "--backend", "sumo"], ("field 'backend'", "native only")),
    ],
)
def test_grid_of_reference_refuses_bad_values(
    cli: Runner, tmp_path: Path, extra: list[str], needles: tuple[str, ...]
) -> None:
    out = tmp_path / "ref"
    res = cli("regions", "--scenario", "brake", "--controllers", "m1", *extra, "--out", str(out))
    assert_refused(res, *needles)
    assert not out.exists()


def test_grid_of_reference_refuses_a_damaged_shipped_file(
    cli: Runner, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import safeplatoon.evaluation.reference_regions as rr

    bad = tmp_path / "regions.json"
    bad.write_text('{"grid": []}')
    monkeypatch.setattr(rr, "REFERENCE_FILE", bad)
    out = tmp_path / "ref"
    args = ("--scenario", "brake", "--controllers", "m1", "--grid-of", "reference", "--out", str(out))
    res = cli("regions", *args)
    assert_refused(res, "reference regions", "missing key(s) rows, cols, cell_area, brake, hdv-accel")
    assert not out.exists()


def test_plain_regions_keeps_its_default_grid(cli: Runner, tmp_path: Path) -> None:
    out = tmp_path / "plain"
    res = cli("regions", "--scenario", "brake", "--controllers", "m1", "--steps", "5", "--out", str(out))
    assert res.returncode == 0, res.stderr
    d = json.loads((out / "regions.json").read_text())
    assert "reference" not in d["m1"] and d["m1"]["cells"] == 625  # 25 x 25 without --grid


def test_regions_and_stress_run_an_any_layout_policy_on_another_platoon(cli: Runner, tmp_path: Path) -> None:
    """m2-any (its file from ``mappo.policy_files``) on 12 vehicles with CAVs 3, 7, 10 in both
    commands, beside M1; the paper's m2 on that platoon is refused before any output."""
    from test_evaluation_controllers import _any_layout_policy

    pol = _any_layout_policy(tmp_path / "any.pt")
    yml = tmp_path / "c.yaml"
    yml.write_text(f"platoon:\n  n: 12\n  cavs: [3, 7, 10]\nmappo:\n  policy_files: {{m2-any: {pol}}}\n")
    res = cli("regions", "--scenario", "brake", "--controllers", "m1,m2-any", "--grid", "2", "--steps", "100",
              "--config", str(yml), "--out", str(tmp_path / "r"))
    assert res.returncode == 0, res.stderr
    d = json.loads((tmp_path / "r" / "regions.json").read_text())
    assert set(d) == {"m1", "m2-any"} and len(d["m2-any"]["safe"]) == 2
    res = cli("stress", "--controllers", "m2-any", "--episodes", "4", "--config", str(yml),
              "--out", str(tmp_path / "s"))
    assert res.returncode == 0, res.stderr
    assert set(json.loads((tmp_path / "s" / "stress.json").read_text())) == {"m2-any"}
    assert_refused(cli("regions", "--scenario", "brake", "--controllers", "m2", "--grid", "2", "--config",
                       str(yml), "--out", str(tmp_path / "r2")), "policy was trained with platoon.n=7")
    assert not (tmp_path / "r2").exists()
