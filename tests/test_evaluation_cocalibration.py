"""Closed-loop calibration: the stopping rule, the rounds it records, the resume after a kill.

The predictor fit is replaced by a stand-in that returns a predictor with a chosen ``C`` (the real
fit is tested in test_conformal*.py and end to end in test_commands_cocalibrate.py); the training
is real, on a tiny budget; round 0's policy is the shipped M5 (trained with default.pt)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, ClassVar

import pytest
import torch

from safeplatoon.config import ConfigError
from safeplatoon.config.cocalibration import CocalibrationConfig
from safeplatoon.conformal import (
    CalibrationResult,
    ConformalPredictor,
    default_predictor_path,
    load_predictor,
)
from safeplatoon.evaluation import cocalibration as cc
from safeplatoon.evaluation.sweep import run_config
from safeplatoon.marl import shipped_policy_path
from safeplatoon.marl.checkpoint import load_checkpoint
from safeplatoon.methods import get_method

TINY = ("platoon:\n  steps: 8\nmappo:\n  batch_size: 16\n  minibatches: 1\n  epochs: 1\n  hidden: [8]\n"
        "  tensorboard: false\n")
M5 = get_method("m5")
SHIPPED = shipped_policy_path(M5)
REAL_TRAIN = cc.train


def test_the_stopping_rule_is_a_relative_change_below_the_tolerance() -> None:
    assert cc.c_converged(1.0, 1.049, 0.05) and cc.c_converged(1.0, 0.951, 0.05)
    assert not cc.c_converged(1.0, 1.05, 0.05)  # "less than 5 %": strict
    assert not cc.c_converged(0.0015, 0.554, 0.05)  # default.pt -> a bound fitted on M5
    assert cc.c_converged(0.0, 0.0, 0.05) and not cc.c_converged(0.0, 1e-9, 0.05)
    assert not cc.c_converged(math.inf, math.inf, 0.05) and not cc.c_converged(1.0, math.inf, 0.05)
    assert cc.relative_change(0.5, 0.52) == pytest.approx(0.04)
    assert cc.relative_change(0.0, 1.0) is None and cc.relative_change(1.0, math.inf) is None


class FakeFit:
    """``fit_predictor`` stand-in: the previous predictor's nets with ``C = Cs[call]``; raises
    KeyboardInterrupt (a kill) at call ``kill_at``."""

    def __init__(self, Cs: list[float], kill_at: int | None = None) -> None:
        self.Cs, self.kill_at, self.calls = Cs, kill_at, 0

    def __call__(self, cfg: Any, ctrl: Any, ccfg: Any = None, *, data: Any = None,
                 init: ConformalPredictor | None = None) -> CalibrationResult:
        assert init is not None and ctrl.name == "m5"
        if self.calls == self.kill_at:
            self.kill_at = None
            raise KeyboardInterrupt
        c = self.Cs[self.calls]
        self.calls += 1
        pred = ConformalPredictor(cfg.platoon, init.hdv_net, init.cav_net, init.share,
                                  torch.full((200,), c, dtype=torch.float64), 0.01)

        class Data:
            provenance: ClassVar[dict[str, int]] = {"collided_envs": 0}

        cov = {"n_cal": 200, "test": {"n": 10, "coverage": 1.0}}
        return CalibrationResult(pred, cov, Data(), {}, {"collect": 0.0})  # type: ignore[arg-type]


class CountTrain:
    def __init__(self) -> None:
        self.dirs: list[str] = []
        self.real = REAL_TRAIN

    def __call__(self, cfg: Any, mcfg: Any, method: Any, seed: int, out: Any, **kw: Any) -> Path:
        self.dirs.append(Path(out).parent.name)
        return self.real(cfg, mcfg, method, seed, out, **kw)


def _plan(tmp_path: Path, out: Path, *, resume: bool = False, **settings: Any) -> cc.CocalPlan:
    (tmp_path / "tiny.yaml").write_text(TINY)
    cfg = run_config(str(tmp_path / "tiny.yaml"), M5, 0, episodes=4, envs=2)
    st = CocalibrationConfig(coverage_envs=2, **settings)
    return cc.plan_cocalibration(cfg, M5, st, str(out), resume=resume, checkpoint=str(SHIPPED))


def _run(plan: cc.CocalPlan, fit: FakeFit, train: CountTrain, mp: pytest.MonkeyPatch) -> dict[str, Any]:
    mp.setattr(cc, "fit_predictor", fit)
    mp.setattr(cc, "train", train)
    return cc.run_cocalibration(plan, log=lambda s: None)


def test_rounds_stop_once_C_settles_and_each_policy_is_trained_with_its_round_predictor(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "run"
    fit, train = FakeFit([0.5, 0.52, 9.0]), CountTrain()
    rec = _run(_plan(tmp_path, out, rounds=3), fit, train, monkeypatch)
    assert rec == json.loads((out / cc.ROUNDS_FILE).read_text())
    rounds = rec["rounds"]
    C0 = load_predictor(default_predictor_path()).threshold
    assert [r["C"] for r in rounds] == [C0, pytest.approx(0.5), pytest.approx(0.52)]
    assert rounds[0]["C_change"] is None and rounds[2]["C_change"] == pytest.approx(0.04)
    assert [r["converged"] for r in rounds] == [False, False, True]
    assert rec["status"] == "converged" and rec["final"]["round"] == 2 and fit.calls == 2
    assert train.dirs == ["round-1", "round-2"] and not (out / "round-3").exists()
    assert rounds[0]["policy"] == {"path": str(SHIPPED), "sha256": cc.sha256_of(SHIPPED), "trained": False,
                                   "train_return": None}
    assert rounds[0]["predictor"]["path"] == str(default_predictor_path())
    for r in rounds:
        pfile = out / r["predictor"]["path"]
        assert r["predictor"]["sha256"] == cc.sha256_of(pfile)
        policy = out / r["policy"]["path"]
        if r["round"]:
            assert r["policy"]["path"] == f"round-{r['round']}/policy/policy.pt"
            assert math.isfinite(r["policy"]["train_return"])
        assert r["policy"]["sha256"] == cc.sha256_of(policy)
        # the policy of round r was trained with the predictor of round r
        assert load_checkpoint(policy)["predictor"]["sha256"] == r["predictor"]["sha256"]
        cov = r["coverage"]
        assert cov["threshold_C"] == r["C"] and cov["n"] == 2 * 8 * 2
        assert cov["wilson"][0] <= cov["coverage"] <= cov["wilson"][1]
        assert math.isfinite(cov["mean_return"])
    assert rounds[1]["predictor"]["calibration"]["calibrated_on"] == {
        "policy_sha256": rounds[0]["policy"]["sha256"], "predictor_sha256": rounds[0]["predictor"]["sha256"]}
    assert rec["settings"]["rel_tol"] == 0.05 and rec["settings"]["refit"] is True


def test_the_ratchet_never_lowers_C_and_stops_once_the_quantile_stays_under_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "run"
    # the measured oscillation of the plain iteration (C 0.556, 0.473, ...): here 0.5, then 0.4
    fit, train = FakeFit([0.5, 0.4, 9.0]), CountTrain()
    rec = _run(_plan(tmp_path, out, rounds=3, update="ratchet"), fit, train, monkeypatch)
    rounds = rec["rounds"]
    assert [r["C"] for r in rounds[1:]] == [pytest.approx(0.5), pytest.approx(0.5)]
    cal = rounds[2]["predictor"]["calibration"]
    assert cal["C_calibrated"] == pytest.approx(0.4) and cal["C_floor"] == pytest.approx(0.5)
    assert cal["C"] == pytest.approx(0.5) and rounds[2]["converged"] and rec["status"] == "converged"
    # the floored predictor is what round 2's policy was trained with and is measured with
    p2 = load_predictor(out / rounds[2]["predictor"]["path"])
    assert p2.threshold == pytest.approx(0.5) and p2.threshold_floor == pytest.approx(0.5)
    assert rounds[2]["coverage"]["threshold_C"] == pytest.approx(0.5)
    trained_with = load_checkpoint(out / rounds[2]["policy"]["path"])["predictor"]["sha256"]
    assert trained_with == rounds[2]["predictor"]["sha256"]
    # round 1 (from default.pt's C ~ 0.0015 up to 0.5) is the quantile itself: the floor is below it
    assert rounds[1]["predictor"]["calibration"]["C_calibrated"] == pytest.approx(0.5)
    assert rec["settings"]["update"] == "ratchet"
    # the plain iteration on the same fits goes down to 0.4 and does not stop there
    out2 = tmp_path / "run2"
    rec2 = _run(_plan(tmp_path, out2, rounds=2), FakeFit([0.5, 0.4]), CountTrain(), monkeypatch)
    assert [r["C"] for r in rec2["rounds"][1:]] == [pytest.approx(0.5), pytest.approx(0.4)]
    assert rec2["status"] == "max_rounds"
    assert "C_calibrated" not in rec2["rounds"][2]["predictor"]["calibration"]


def test_at_most_K_rounds_then_a_killed_run_resumes_from_its_last_finished_round(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "run"
    train = CountTrain()
    first = _run(_plan(tmp_path, out, rounds=1), FakeFit([0.5]), train, monkeypatch)
    assert first["status"] == "max_rounds" and len(first["rounds"]) == 2
    assert [r["converged"] for r in first["rounds"]] == [False, False]
    assert first["final"]["C"] == pytest.approx(0.5) and first["final"]["round"] == 1
    with pytest.raises(ConfigError, match=r"already holds a cocalibration run.*--resume"):
        _plan(tmp_path, out, rounds=3)
    with pytest.raises(ConfigError, match="field 'settings': differs"):
        _plan(tmp_path, out, rounds=3, rel_tol=0.1, resume=True)
    with pytest.raises(KeyboardInterrupt):  # more rounds; killed while calibrating round 2
        _run(_plan(tmp_path, out, rounds=3, resume=True), FakeFit([1.0], kill_at=0), train, monkeypatch)
    before = json.loads((out / cc.ROUNDS_FILE).read_text())
    assert before["status"] == "running" and before["rounds"] == first["rounds"]
    assert train.dirs == ["round-1"]
    fit = FakeFit([1.0, 1.01])  # the next fits: round 2, round 3
    rec = _run(_plan(tmp_path, out, rounds=3, resume=True), fit, train, monkeypatch)
    assert rec["rounds"][:2] == first["rounds"]  # the finished rounds are kept as they were
    assert [r["round"] for r in rec["rounds"]] == [0, 1, 2, 3] and rec["status"] == "converged"
    assert train.dirs == ["round-1", "round-2", "round-3"]  # nothing trained twice
    assert rec["rounds"][3]["C_change"] == pytest.approx(0.01) and rec["settings"]["rounds"] == 3
    # a finished run resumed again does nothing
    again = _run(_plan(tmp_path, out, rounds=3, resume=True), FakeFit([]), train, monkeypatch)
    assert again == rec and len(train.dirs) == 3


def test_a_run_killed_in_training_keeps_its_round_calibration(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "run"

    class KillTrain(CountTrain):
        def __call__(self, cfg: Any, mcfg: Any, method: Any, seed: int, o: Any, **kw: Any) -> Path:
            self.dirs.append(Path(o).parent.name)
            raise KeyboardInterrupt

    fit = FakeFit([0.5])
    with pytest.raises(KeyboardInterrupt):
        _run(_plan(tmp_path, out, rounds=1), fit, KillTrain(), monkeypatch)
    saved = cc.sha256_of(out / "round-1" / "predictor.pt")
    assert fit.calls == 1 and json.loads((out / cc.ROUNDS_FILE).read_text())["rounds"][0]["round"] == 0
    fit2, train = FakeFit([]), CountTrain()  # no fit left: the round's calibration must be reused
    rec = _run(_plan(tmp_path, out, rounds=1, resume=True), fit2, train, monkeypatch)
    assert fit2.calls == 0 and train.dirs == ["round-1"]
    assert rec["rounds"][1]["predictor"]["sha256"] == saved and rec["rounds"][1]["C"] == pytest.approx(0.5)
