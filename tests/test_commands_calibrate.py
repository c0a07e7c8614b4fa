"""``safeplatoon calibrate`` end to end (--quick) and its refusal of bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from safeplatoon.cli import main
from safeplatoon.config import PlatoonConfig
from safeplatoon.conformal import load_predictor


@pytest.mark.slow
def test_calibrate_quick_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cal"
    main(["calibrate", "--quick", "--out", str(out), "--seed", "4"])
    assert "C = " in capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == [".safeplatoon-output", "conformal.png", "coverage.json",
                                                     "predictor.pt"]
    assert (out / "conformal.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    cov = json.loads((out / "coverage.json").read_text())
    assert cov["eps"] == 0.01 and cov["n_cal"] > 0 and cov["rank_p"] >= 1
    n_test = cov["test"]["n"]
    k_test = cov["test"]["coverage"] * n_test  # a count of covered rows out of n
    assert n_test > 0 and k_test == pytest.approx(round(k_test), abs=1e-6) and 0 <= round(k_test) <= n_test
    assert set(cov["per_type"]) == {"hdv", "cav"} and cov["per_type"]["hdv"]["n"] > 0
    assert {"1", "2", "3", "4", "5", "6", "7"} == set(cov["per_vehicle"])
    assert set(cov["by_eps"]) >= {"0.01", "0.1"}
    assert cov["provenance"]["controller"] == "m1" and cov["provenance"]["seed"] == 4
    pred = load_predictor(out / "predictor.pt", PlatoonConfig())
    assert pred.threshold == pytest.approx(cov["threshold"])
    assert pred.provenance["config"]["conformal"]["envs"] == 8  # --quick data size recorded


@pytest.mark.parametrize(
    ("args", "config", "needle"),
    [
        (["--seed", "-1"], None, "--seed"),
        (["--controller", "m9"], None, "--controller"),
        ([], "conformal:\n  eps: 1.5\n", "conformal.eps"),
        ([], "conformal:\n  unknown_field: 3\n", "conformal.unknown_field"),
        ([], "conformal:\n  plot_vehicle: 12\n", "conformal.plot_vehicle"),
        ([], "conformal:\n  scenario:\n    name: hdv-accel\n    vehicle: 30\n", "scenario.vehicle"),
        ([], "conformal:\n  layouts: {n: 5, groups: 2}\n", "share: type"),
        ([], "conformal:\n  share: type\n  plot_vehicle: 7\n  layouts: {n: 5, groups: 2}\n",
         "conformal.plot_vehicle"),
        (["--controller", "m2"], "conformal:\n  share: type\n  layouts: {n: 5, groups: 2}\n",
         "policy was trained with platoon.n=7"),
    ],
)
def test_calibrate_bad_input_exit_2_one_line_no_folder(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], config: str | None, needle: str
) -> None:
    out = tmp_path / "never"
    extra = []
    if config is not None:
        cf = tmp_path / "c.yaml"
        cf.write_text(config)
        extra = ["--config", str(cf)]
    with pytest.raises(SystemExit) as ei:
        main(["calibrate", "--quick", "--out", str(out), *args, *extra])
    assert ei.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err, err
    assert not out.exists()


def test_calibrate_bad_input_subprocess(tmp_path: Path) -> None:
    out = tmp_path / "never"
    cf = tmp_path / "c.toml"
    cf.write_text("[conformal]\ntrain_frac = 0.9\n")
    r = subprocess.run(
        [sys.executable, "-m", "safeplatoon.cli", "calibrate", "--out", str(out), "--config", str(cf)],
        capture_output=True, text=True, timeout=120,
    )
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "conformal.train_frac" in r.stderr
    assert not out.exists()
