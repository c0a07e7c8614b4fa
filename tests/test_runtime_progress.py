"""The one progress policy: a bar with an ETA on a terminal, silence otherwise."""

from __future__ import annotations

import io
import json
from pathlib import Path

import pytest

from cli_helpers import assert_refused, safeplatoon
from safeplatoon.runtime.progress import ENV, progress_bar, progress_enabled


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _run_bar(file: io.StringIO, **kw: object) -> str:
    bar = progress_bar(20, "work", unit="step", file=file, **kw)
    for _ in range(20):
        bar.update()
    bar.close()
    return file.getvalue()


def test_bar_with_eta_when_forced() -> None:
    out = _run_bar(io.StringIO(), force=True)
    assert "work" in out and "20/20" in out
    assert "<" in out  # tqdm's "[elapsed<remaining]": the ETA


def test_silent_when_not_a_terminal(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(ENV, raising=False)
    monkeypatch.setattr("sys.stderr", io.StringIO())
    assert progress_enabled() is False
    assert _run_bar(io.StringIO()) == ""


def test_terminal_and_environment_override(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(ENV, raising=False)
    monkeypatch.setattr("sys.stderr", _Terminal())
    assert progress_enabled() is True
    assert "20/20" in _run_bar(io.StringIO())
    monkeypatch.setenv(ENV, "0")
    assert progress_enabled() is False and _run_bar(io.StringIO()) == ""
    monkeypatch.setattr("sys.stderr", io.StringIO())
    monkeypatch.setenv(ENV, "1")
    assert progress_enabled() is True
    assert progress_enabled(force=False) is False


REGIONS = ("regions", "--scenario", "brake", "--controllers", "m1", "--grid", "2", "--steps", "30")


def test_regions_cli_prints_no_bar_to_a_pipe(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(ENV, raising=False)
    res = safeplatoon(*REGIONS, "--out", str(tmp_path / "quiet"))
    assert res.returncode == 0, res.stderr
    assert res.stderr == ""
    assert len(res.stdout.splitlines()) == 1
    monkeypatch.setenv(ENV, "1")
    res = safeplatoon(*REGIONS, "--out", str(tmp_path / "loud"))
    assert res.returncode == 0, res.stderr
    assert "regions brake (4 runs)" in res.stderr and "/30 [" in res.stderr  # steps, elapsed<ETA
    assert len(res.stdout.splitlines()) == 1  # bars go to stderr only
    # the bar changes nothing that is computed
    quiet = json.loads((tmp_path / "quiet" / "regions.json").read_text())
    assert json.loads((tmp_path / "loud" / "regions.json").read_text()) == quiet


def test_bad_environment_value_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(ENV, "yes")
    res = safeplatoon(*REGIONS, "--out", str(tmp_path / "never"))
    assert_refused(res, ENV, "0, 1")
    assert not (tmp_path / "never").exists()


def test_laps_record_the_seconds_between_laps() -> None:
    """``Laps``: each lap is the time since the previous one (or since the start), to 0.01 s."""
    from safeplatoon.runtime.progress import Laps

    clock = iter([10.0, 10.504, 13.0, 13.0])
    lap = Laps(clock=lambda: next(clock))
    lap("a")
    lap("b")
    lap("c")
    assert lap.times == {"a": 0.5, "b": 2.5, "c": 0.0}
