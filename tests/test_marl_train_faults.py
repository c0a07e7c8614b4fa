"""Training faults and run folders (safeplatoon.marl.mappo): divergence stops training with one line and
keeps the last good checkpoint, a checkpoint after the first update, byte-identical files for the same
seed (also across a resume), the completion marker, and what prepare_run_dir allows."""

from __future__ import annotations

import csv
import hashlib
import json
import math
from pathlib import Path
from typing import Any

import pytest
import torch

from safeplatoon.config import ConfigError, build_config
from safeplatoon.marl import MAPPOTrainer, train
from safeplatoon.marl.checkpoint import load_checkpoint
from safeplatoon.marl.mappo import (
    RUN_COMPLETE,
    TIMING_COLUMNS,
    PPOLoss,
    TrainingDivergedError,
    prepare_run_dir,
)
from safeplatoon.methods import get_method
from safeplatoon.runtime.io import find_nonfinite

# 5 updates of 64 transitions (6 episodes of 50 steps); checkpoints after updates 1, 2, 4 and 5
TINY: dict[str, Any] = {
    "episodes": 6, "envs": 4, "batch_size": 64, "minibatches": 2, "epochs": 2, "hidden": [16, 16],
    "tensorboard": False, "checkpoint_every": 2,
}


def tiny(**mappo: Any):
    cfg = build_config({"platoon": {"steps": 50}, "mappo": {**TINY, **mappo}})
    return cfg, cfg.mappo


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def timings(path: Path) -> list[tuple[str, ...]]:
    with path.open(newline="") as fh:
        return [tuple(r[c] for c in TIMING_COLUMNS) for r in csv.DictReader(fh)]


def _assert_one_line(exc: pytest.ExceptionInfo[TrainingDivergedError], *needles: str) -> str:
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith("training diverged"), msg
    for n in needles:
        assert n in msg, (n, msg)
    return msg


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One uninterrupted m2 run with seed 3."""
    out = tmp_path_factory.mktemp("ref") / "run"
    cfg, mc = tiny()
    train(cfg, mc, get_method("m2"), 3, out, progress=False)
    return out


def test_same_seed_gives_byte_identical_files(reference: Path, tmp_path: Path) -> None:
    cfg, mc = tiny()
    train(cfg, mc, get_method("m2"), 3, tmp_path / "b", progress=False)
    for name in ("policy.pt", "checkpoint.pt", RUN_COMPLETE):
        assert sha(reference / name) == sha(tmp_path / "b" / name), name
    ck = load_checkpoint(reference / "checkpoint.pt", kind="train")
    assert all(c not in row for row in ck["log"] for c in TIMING_COLUMNS)  # timings: log.csv only
    assert all(float(t[1]) > 0 for t in timings(reference / "log.csv"))
    done = json.loads((reference / RUN_COMPLETE).read_text())
    assert done["policy_sha256"] == sha(reference / "policy.pt")
    assert done["checkpoint_sha256"] == sha(reference / "checkpoint.pt")
    assert (done["method"], done["seed"], done["updates"]) == ("m2", 3, 5)


@pytest.mark.parametrize(("method", "field", "value", "needles"), [
    ("m2", "init_log_std", math.nan, ("update 1: non-finite action", "std finite: False")),
    ("m4", "init_log_std", math.nan, ("update 1: non-finite action", "policy mean finite: True")),
    ("m2", "actor_lr", math.inf, ("update 1, epoch 1, minibatch 1", "non-finite parameter actor.")),
])
def test_non_finite_setting_stops_with_one_line_and_writes_nothing(
    tmp_path: Path, method: str, field: str, value: float, needles: tuple[str, ...]
) -> None:
    cfg, mc = tiny()
    bad = mc.model_copy(update={field: value})  # no validation: the config may refuse it one day
    out = tmp_path / "run"
    with pytest.raises(TrainingDivergedError) as exc:
        train(cfg, bad, get_method(method), 0, out, progress=False)
    _assert_one_line(exc, *needles, "no checkpoint was written", "can be started again")
    assert isinstance(exc.value, ConfigError)
    assert not any((out / n).exists() for n in ("policy.pt", "checkpoint.pt", RUN_COMPLETE))
    plan = prepare_run_dir(out, resume=False)
    assert plan.resume is False
    # starts again
    train(cfg, mc.model_copy(update={"episodes": 2}), get_method(method), 0, out, progress=False)
    assert (out / RUN_COMPLETE).is_file()


def _fault_at(monkeypatch: pytest.MonkeyPatch, update: int, kind: str) -> None:
    real = MAPPOTrainer.minibatch_loss

    def faulty(self: MAPPOTrainer, *args: Any) -> PPOLoss:
        L = real(self, *args)
        if self.update + 1 == update:
            if kind == "loss":
                L = L._replace(pg=L.pg * math.nan)
            else:  # finite loss, NaN gradient: d/dx sqrt(0 * x) = inf * 0
                L = L._replace(pg=L.pg + torch.sqrt(self.actor.log_std.sum() * 0.0))
        return L

    monkeypatch.setattr(MAPPOTrainer, "minibatch_loss", faulty)


@pytest.mark.parametrize(("kind", "needle"), [
    ("loss", "non-finite loss (policy term)"), ("grad", "non-finite gradient of actor.log_std"),
])
def test_divergence_keeps_last_good_checkpoint_and_resume_matches_uninterrupted(
    reference: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, kind: str, needle: str
) -> None:
    cfg, mc = tiny()
    out = tmp_path / "run"
    _fault_at(monkeypatch, 3, kind)
    with pytest.raises(TrainingDivergedError) as exc:
        train(cfg, mc, get_method("m2"), 3, out, progress=False)
    _assert_one_line(exc, "update 3, epoch 1, minibatch 1", needle,
                     f"kept the last good checkpoint {str(out / 'checkpoint.pt')!r} (update 2)")
    ck = load_checkpoint(out / "checkpoint.pt", kind="train")
    assert ck["progress"]["update"] == 2 and find_nonfinite(ck) is None
    assert not (out / "policy.pt").exists() and not (out / RUN_COMPLETE).exists()
    before = timings(out / "log.csv")
    assert len(before) == 2  # the diverged update left no row
    monkeypatch.undo()
    plan = prepare_run_dir(out, resume=True)
    assert plan.resume is True and plan.note is None
    train(cfg, mc, get_method("m2"), 3, out, resume=plan.resume, progress=False)
    for name in ("policy.pt", "checkpoint.pt", RUN_COMPLETE):
        assert sha(out / name) == sha(reference / name), name
    assert timings(out / "log.csv")[:2] == before  # earlier timings survive the resume


def test_checkpoint_after_first_update(
    reference: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg, mc = tiny(checkpoint_every=10)  # without the first-update rule the only checkpoint is the last
    out = tmp_path / "run"
    real = MAPPOTrainer.iterate

    def killed(self: MAPPOTrainer) -> dict[str, float]:
        if self.update == 1:
            raise KeyboardInterrupt
        return real(self)

    monkeypatch.setattr(MAPPOTrainer, "iterate", killed)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, mc, get_method("m2"), 3, out, progress=False)
    monkeypatch.undo()
    assert load_checkpoint(out / "checkpoint.pt", kind="train")["progress"]["update"] == 1
    assert not (out / RUN_COMPLETE).exists()
    train(cfg, mc, get_method("m2"), 3, out, resume=prepare_run_dir(out, True).resume, progress=False)
    ref = load_checkpoint(reference / "checkpoint.pt", kind="train")
    got = load_checkpoint(out / "checkpoint.pt", kind="train")
    for part in ("actor", "critic", "obs_rms", "state_rms", "value_norm"):
        assert all(torch.equal(ref[part][k], got[part][k]) for k in ref[part]), part


def test_prepare_run_dir_rules(tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert prepare_run_dir(out, False) == type(prepare_run_dir(out, False))(out, False, None)
    note = prepare_run_dir(out, True).note
    assert prepare_run_dir(out, True).resume is False and note and "starting from scratch" in note
    assert not out.exists()  # decides only
    out.mkdir()
    (out / "log.csv").write_text("update\n1\n")
    (out / "tb").mkdir()
    for resume in (False, True):
        plan = prepare_run_dir(out, resume)
        assert plan.resume is False and plan.note is not None
        assert "stopped before its first checkpoint" in plan.note and "\n" not in plan.note
    (out / "checkpoint.pt").write_bytes(b"x")
    with pytest.raises(ConfigError, match=r"already holds an unfinished training run.*--resume"):
        prepare_run_dir(out, False)
    assert prepare_run_dir(out, True).resume is True
    (out / RUN_COMPLETE).write_text("{}")
    with pytest.raises(ConfigError, match="already holds a finished training run"):
        prepare_run_dir(out, False)
    (out / "checkpoint.pt").unlink()
    for resume in (False, True):
        with pytest.raises(ConfigError, match=r"finished training run .* without its checkpoint\.pt"):
            prepare_run_dir(out, resume)
    for bad, needle in (("", "empty path"), (str(out / RUN_COMPLETE), "not a folder")):
        with pytest.raises(ConfigError, match=needle):
            prepare_run_dir(bad, False)


def test_fresh_start_replaces_only_the_earlier_attempts_files(tmp_path: Path) -> None:
    out = tmp_path / "run"
    (out / "tb").mkdir(parents=True)
    (out / "tb" / "events.old").write_text("stale")
    (out / "log.csv").write_text("update\n99\n")
    (out / "notes.txt").write_text("mine")
    cfg, mc = tiny(episodes=2)
    train(cfg, mc, get_method("m2"), 0, out, resume=prepare_run_dir(out, False).resume, progress=False)
    assert (out / "notes.txt").read_text() == "mine" and not (out / "tb").exists()
    rows = list(csv.DictReader((out / "log.csv").open()))
    assert [r["update"] for r in rows] == ["1", "2"]


def test_nonfinite_scan_names_the_tensor_and_ignores_an_overflowing_norm() -> None:
    """The fused norm only decides "all finite"; the per-tensor scan names the culprit, and finite
    values whose squares overflow the norm (1e20 in float32) are not reported."""
    from safeplatoon.marl.mappo import _nonfinite

    a, b = torch.nn.Parameter(torch.ones(3)), torch.nn.Parameter(torch.ones(2, dtype=torch.float64))
    named = [("a", a), ("b", b)]
    assert _nonfinite(named, grad=False) is None
    assert _nonfinite(named, grad=True) is None  # no gradients yet
    with torch.no_grad():
        a[0] = 1e20
    assert not math.isfinite(float(torch.nn.utils.get_total_norm([a]))) and _nonfinite(named, False) is None
    with torch.no_grad():
        b[1] = math.nan
    assert _nonfinite(named, grad=False) == "b"
    a.grad, b.grad = torch.tensor([0.0, -math.inf, 1.0]), torch.zeros(2, dtype=torch.float64)
    assert _nonfinite(named, grad=True) == "a"
