"""``safeplatoon cocalibrate`` end to end (tiny budget) and its refusal of bad input."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from cli_helpers import assert_refused
from conftest import Runner
from safeplatoon.conformal import default_predictor_path, load_predictor
from safeplatoon.evaluation.cocalibration import FORMAT, ROUNDS_FILE
from safeplatoon.marl import shipped_policy_path
from safeplatoon.methods import get_method

TINY = ("platoon:\n  steps: 8\nmappo:\n  batch_size: 16\n  minibatches: 1\n  epochs: 1\n  hidden: [8]\n"
        "  tensorboard: false\n")
M5_POLICY = str(shipped_policy_path(get_method("m5")))


def _base(root: Path) -> list[str]:
    (root / "tiny.yaml").write_text(TINY)
    return ["cocalibrate", "--method", "m5", "--episodes", "4", "--envs", "2",
            "--config", str(root / "tiny.yaml"), "--quick", "--coverage-envs", "2"]


def _listing(r: Path) -> list[str]:
    return sorted(str(p.relative_to(r)) for p in r.rglob("*"))


@pytest.mark.slow
def test_cocalibrate_end_to_end(tmp_path: Path, cli: Runner) -> None:
    """One round from the shipped M5: C from a refit on M5's own rollouts, the retrained policy,
    its coverage; then one more round on --resume."""
    out = tmp_path / "run"
    res = cli(*_base(tmp_path), "--rounds", "1", "--checkpoint", M5_POLICY, "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert "round 0: C = 0.001502; own coverage" in res.stdout
    assert "m5: max_rounds after round 1" in res.stdout
    rec = json.loads((out / ROUNDS_FILE).read_text())
    r0, r1 = rec["rounds"]
    assert r0["predictor"]["path"] == str(default_predictor_path()) and r1["C"] > 10 * r0["C"]
    assert r1["predictor"]["calibration"]["refit"] is True
    assert r1["predictor"]["calibration"]["n_cal"] == 2 * 200 * 2  # --quick: 2 cal rollouts x 200 steps
    assert {p.name for p in (out / "round-1").iterdir()} == {"calibration.json", "predictor.pt", "policy"}
    res = cli(*_base(tmp_path), "--rounds", "2", "--checkpoint", M5_POLICY, "--resume", "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert "round 0" not in res.stdout and "round 2: C = " in res.stdout
    rec2 = json.loads((out / ROUNDS_FILE).read_text())
    assert rec2["rounds"][:2] == rec["rounds"] and len(rec2["rounds"]) == 3


@pytest.mark.slow
def test_cocalibrate_recalibrate_only_keeps_the_nets(tmp_path: Path, cli: Runner) -> None:
    out = tmp_path / "run"
    res = cli(*_base(tmp_path), "--rounds", "1", "--recalibrate-only", "--checkpoint", M5_POLICY,
              "--out", str(out))
    assert res.returncode == 0, res.stderr
    r1 = json.loads((out / ROUNDS_FILE).read_text())["rounds"][1]
    assert r1["predictor"]["calibration"]["refit"] is False
    assert r1["predictor"]["calibration"]["n_cal"] == 7 * 200 * 2  # all 8 rollouts but the test one
    new, old = load_predictor(out / "round-1" / "predictor.pt"), load_predictor(default_predictor_path())
    assert new.threshold > 10 * old.threshold
    for kind in ("hdv_net", "cav_net"):
        sn, so = getattr(new, kind).state_dict(), getattr(old, kind).state_dict()
        assert sn.keys() == so.keys() and all(torch.equal(sn[k], so[k]) for k in so)


@pytest.mark.parametrize(
    ("args", "config", "needle"),
    [
        (["--method", "m2"], None, "--method"),
        (["--method", "m1"], None, "--method"),
        (["--rounds", "0"], None, "--rounds"),
        (["--rounds", "21"], None, "--rounds"),
        (["--rel-tol", "0"], None, "--rel-tol"),
        (["--rel-tol", "1"], None, "--rel-tol"),
        (["--rel-tol", "nan"], None, "--rel-tol"),
        (["--coverage-envs", "0"], None, "--coverage-envs"),
        (["--update", "damped"], None, "--update"),
        (["--checkpoint", str(shipped_policy_path(get_method("m4")))], None, "field 'checkpoint'"),
        (["--checkpoint", "nope.pt"], None, "field 'checkpoint'"),
        (["--checkpoint", ""], None, "field 'checkpoint'"),
        # the shipped M5 was trained with default.pt, not with the config's predictor
        (["--checkpoint", M5_POLICY], "mappo:\n  predictor_file: {paper_m5}\n", "trained with predictor"),
        ([], "mappo:\n  predictor_file: nope.pt\n", "predictor"),
        ([], "backend: sumo\n", "field 'backend'"),
        ([], "conformal:\n  eps: 2\n", "conformal.eps"),
    ],
)
def test_cocalibrate_bad_input_exit_2_one_line_no_folder(
    tmp_path: Path, cli: Runner, args: list[str], config: str | None, needle: str
) -> None:
    out = tmp_path / "out"
    flags = ["cocalibrate", "--method", "m5", "--out", str(out)]
    if config is not None:
        paper_m5 = default_predictor_path().with_name("paper-m5.pt")
        (tmp_path / "c.yaml").write_text(config.format(paper_m5=paper_m5))
        flags += ["--config", str(tmp_path / "c.yaml")]
    before = _listing(tmp_path)
    res = cli(*flags, *args)
    assert_refused(res, "safeplatoon: error:", needle)
    assert not out.exists() and _listing(tmp_path) == before


def test_cocalibrate_refuses_a_foreign_folder_a_run_without_resume_and_a_resume_with_other_settings(
    tmp_path: Path, cli: Runner
) -> None:
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep")
    run = tmp_path / "run"
    run.mkdir()
    (run / ROUNDS_FILE).write_text(json.dumps({"format": FORMAT, "identity": {"method": "m4"}, "rounds": []}))
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / ROUNDS_FILE).write_text("{not json")
    base = _base(tmp_path)
    before = _listing(tmp_path)
    for out, extra, needle in [
        (foreign, [], "is not empty and holds no cocalibration run"),
        (run, [], "already holds a cocalibration run (rounds.json); use --resume"),
        (run, ["--resume"], "field 'method': differs from the cocalibration run"),
        (bad, ["--resume"], "is not readable"),
        (tmp_path / "tiny.yaml", [], "field 'out'"),
        (Path(""), [], "field 'out'"),
    ]:
        res = cli(*base, *extra, "--out", str(out) if str(out) != "." else "")
        assert_refused(res, "safeplatoon: error:", needle)
        assert _listing(tmp_path) == before
