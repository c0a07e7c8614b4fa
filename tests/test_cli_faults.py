"""Faults sent to real runs: SIGINT or SIGKILL at a random moment (seeded) of
``simulate``, ``regions`` (small grid), ``train`` (tiny budget) and ``reproduce --quick``, run as a
user runs them (the console script in a subprocess).

After each fault an output folder holds either the earlier complete result, byte for byte, or a
complete new one (the marker and every expected file), never a mix; a SIGINT ends the run with
exit code 130 and the one line ``safeplatoon: interrupted``, no traceback. A training run folder is
live by design: after a fault it is either finished (``complete.json`` naming the sha256 of both
files) or unfinished, and the next plain start (or ``--resume``) finishes it with the bytes of an
uninterrupted run. The moment is drawn after the process has installed its signal handlers
(``SigCgt`` in ``/proc/<pid>/status``; before that Python's own start-up handling applies, see
:mod:`safeplatoon.cli`) and before the run's full duration is over.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from safeplatoon.marl.mappo import RUN_COMPLETE
from safeplatoon.runtime.io import OUTPUT_MARKER

pytestmark = pytest.mark.slow

EXE = Path(sys.executable).with_name("safeplatoon")
TINY_TRAIN = (
    "platoon:\n  steps: 8\nmappo:\n  batch_size: 16\n  minibatches: 1\n  epochs: 1\n  hidden: [8]\n"
    "  tensorboard: false\n  checkpoint_every: 1\n"
)
REPRO_FILES = {"claims.json", "table.csv", "regions.json", "cases.json", "report.md", "figures",
               OUTPUT_MARKER}


def _ready(pid: int) -> bool:
    """The CLI's handlers are in place: SIGTERM is caught (Python itself catches only SIGINT)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return True  # already gone
    caught = int(next(ln.split()[1] for ln in status.splitlines() if ln.startswith("SigCgt:")), 16)
    return bool(caught & (1 << (signal.SIGTERM - 1)))


def _start(args: list[str]) -> tuple[subprocess.Popen[str], float]:
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    p = subprocess.Popen([str(EXE), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=env)
    while p.poll() is None and not _ready(p.pid):
        time.sleep(0.01)
    return p, time.monotonic()


def _full(args: list[str]) -> float:
    """Run to the end; seconds from ready to exit."""
    p, t0 = _start(args)
    _, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    return time.monotonic() - t0


def _fault(args: list[str], sig: int, delay: float) -> subprocess.CompletedProcess[str]:
    p, _ = _start(args)
    time.sleep(delay)
    if p.poll() is None:
        p.send_signal(sig)
    out, err = p.communicate(timeout=300)
    assert "Traceback" not in err, err
    if sig == signal.SIGINT and p.returncode != 0:
        assert p.returncode == 130, (p.returncode, err)
        assert [ln for ln in err.splitlines() if ln.strip()] == ["safeplatoon: interrupted"], err
    if sig == signal.SIGKILL:
        assert p.returncode in (0, -signal.SIGKILL), (p.returncode, err)
    return subprocess.CompletedProcess(args, p.returncode, out, err)


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _check_staged(out: Path, earlier: dict[str, bytes], expected: set[str]) -> str:
    """``out`` holds the earlier result byte for byte or a complete new one; which one."""
    assert out.is_dir(), "the earlier result is gone"
    now = _snapshot(out)
    if now == earlier:
        return "earlier"
    assert {p.name for p in out.iterdir()} == expected, sorted(now)
    return "new"


def _staged_trials(cmd: list[str], out: Path, expected: set[str], rng: random.Random, trials: int,
                   earlier_args: list[str] | None = None, final: bool = True) -> list[str]:
    full = _full([*(earlier_args or cmd), "--out", str(out)])  # the earlier complete result
    seen = []
    for _ in range(trials):
        earlier = _snapshot(out)
        sig = rng.choice([signal.SIGINT, signal.SIGKILL])
        _fault([*cmd, "--out", str(out)], sig, rng.uniform(0, full))
        seen.append(_check_staged(out, earlier, expected))
    if not final:
        return seen
    _full([*cmd, "--out", str(out)])  # the next run cleans what a killed one left beside out
    assert [p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")] == []
    assert {p.name for p in out.iterdir()} == expected
    return seen


def test_simulate_and_regions_under_faults(tmp_path: Path) -> None:
    rng = random.Random(10)
    _staged_trials(["simulate", "--steps", "300", "--plot"], tmp_path / "sim",
                   {OUTPUT_MARKER, "trajectory.csv", "metrics.json", "config.json", "h.png", "spacing.png",
                    "velocity.png"}, rng, 2, earlier_args=["simulate", "--steps", "200", "--plot"])
    regions = ["regions", "--scenario", "brake", "--controllers", "m1,m5", "--grid", "3", "--steps", "100"]
    _staged_trials(regions, tmp_path / "reg", {OUTPUT_MARKER, "regions.json", "regions.png"}, rng, 2,
                   final=False)


def test_reproduce_quick_under_a_fault_keeps_the_earlier_result(tmp_path: Path) -> None:
    rng = random.Random(11)
    out = tmp_path / "rep"
    out.mkdir()  # an earlier result (any folder safeplatoon published: it holds the marker)
    (out / OUTPUT_MARKER).write_text("written by safeplatoon\n")
    (out / "claims.json").write_text("[]\n")
    earlier = _snapshot(out)
    sig = rng.choice([signal.SIGINT, signal.SIGKILL])
    # a moment within its first 10 s (the run takes 40 s or more: Ray's start, then the jobs)
    _fault(["reproduce", "--quick", "--out", str(out)], sig, rng.uniform(0, 10))
    _check_staged(out, earlier, REPRO_FILES)


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def test_train_under_faults_finishes_with_the_uninterrupted_bytes(tmp_path: Path) -> None:
    rng = random.Random(12)
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(TINY_TRAIN)
    args = ["train", "--method", "m2", "--episodes", "8", "--envs", "2", "--config", str(cfg)]
    ref = tmp_path / "ref"
    full = _full([*args, "--out", str(ref)])
    for k in range(2):
        out = tmp_path / f"run{k}"
        sig = rng.choice([signal.SIGINT, signal.SIGKILL])
        _fault([*args, "--out", str(out)], sig, rng.uniform(0, full))
        if out.exists() and (out / RUN_COMPLETE).is_file():
            marker = json.loads((out / RUN_COMPLETE).read_text())
            assert marker["policy_sha256"] == _sha(out / "policy.pt")
            assert marker["checkpoint_sha256"] == _sha(out / "checkpoint.pt")
        else:  # unfinished: a resume from the checkpoint, or a fresh start when there is none
            again = [*args, "--out", str(out)] + (["--resume"] if (out / "checkpoint.pt").is_file() else [])
            _full(again)
        for f in ("policy.pt", "checkpoint.pt"):
            assert _sha(out / f) == _sha(ref / f), (k, f)
        shutil.rmtree(out)
