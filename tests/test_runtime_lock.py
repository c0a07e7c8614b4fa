"""One writer per run folder, and no Ray process outliving its driver: the run-folder lock
(safeplatoon.runtime.io.folder_lock) held by `train` and every sweep task, the worker's watch on its
driver and the reaper of a local session (safeplatoon.runtime.distributed), and a sweep driver killed
with SIGKILL."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cli_helpers import assert_refused, safeplatoon, safeplatoon_inprocess
from safeplatoon.config import ConfigError
from safeplatoon.methods import get_method
from safeplatoon.runtime.distributed import REAPER_SCAN_S
from safeplatoon.runtime.io import LOCK_FILE, check_unlocked, folder_lock

PY = sys.executable
SRC = str(Path(__file__).resolve().parents[1] / "src")


def _env() -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (SRC, os.environ.get("PYTHONPATH")) if p))


def _start_time(pid: int) -> str | None:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    f = stat[stat.rindex(")") + 2:].split()
    return None if f[0] in ("Z", "X") else f[19]


def _descendants(root: int) -> dict[int, str]:
    """``{pid: start time}`` of every live descendant of ``root`` (from /proc)."""
    table: dict[int, tuple[int, str]] = {}
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                stat = Path(f"/proc/{name}/stat").read_text()
            except OSError:
                continue
            f = stat[stat.rindex(")") + 2:].split()
            if f[0] not in ("Z", "X"):
                table[int(name)] = (int(f[1]), f[19])
    out: dict[int, str] = {}
    todo = [root]
    while todo:
        p = todo.pop()
        for c, (pp, st) in table.items():
            if pp == p and c not in out:
                out[c] = st
                todo.append(c)
    return out


def _alive(procs: dict[int, str]) -> dict[int, str]:
    return {p: st for p, st in procs.items() if _start_time(p) == st}


def _wait_until(cond, timeout: float, step: float = 0.1) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(step)
    return cond()


def _holder(folder: Path) -> subprocess.Popen[str]:
    """Another process that takes ``folder``'s lock, says ``held`` and then sleeps."""
    code = ("import sys, time\nfrom safeplatoon.runtime.io import folder_lock\n"
            "with folder_lock(sys.argv[1]):\n    print('held', flush=True)\n    time.sleep(120)\n")
    p = subprocess.Popen([PY, "-c", code, str(folder)], stdout=subprocess.PIPE, text=True, env=_env())
    assert p.stdout is not None and p.stdout.readline().strip() == "held"
    return p


# ------------------------------------------------------------------------------ the lock itself
def test_second_holder_refused_and_lock_file_removed(tmp_path: Path) -> None:
    run = tmp_path / "run"
    with folder_lock(run) as held:
        assert held == run and (run / LOCK_FILE).read_text() == f"{os.getpid()}\n"
        with pytest.raises(ConfigError) as ei, folder_lock(run):
            pass
        msg = str(ei.value)
        assert "field 'out'" in msg and f"pid {os.getpid()}" in msg and "\n" not in msg
        with pytest.raises(ConfigError, match=r"field 'out'.*being written by another process"):
            check_unlocked(run)
    assert not (run / LOCK_FILE).exists()  # released and removed
    check_unlocked(run)  # free again
    with folder_lock(run):
        pass


def test_lock_of_a_killed_holder_is_free(tmp_path: Path) -> None:
    """The kernel releases the lock of a process that dies (SIGKILL): never a stale lock."""
    run = tmp_path / "run"
    p = _holder(run)
    try:
        with pytest.raises(ConfigError, match=f"pid {p.pid}"), folder_lock(run):
            pass
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    assert (run / LOCK_FILE).exists()  # left behind by the killed holder, but unlocked
    check_unlocked(run)
    with folder_lock(run):
        assert (run / LOCK_FILE).read_text() == f"{os.getpid()}\n"


def test_train_refuses_a_folder_another_process_writes(tmp_path: Path) -> None:
    """The library's train() (what every sweep task runs) holds the lock: with another holder it
    writes nothing."""
    from safeplatoon.marl import train
    from test_marl_train_faults import tiny

    run = tmp_path / "run"
    p = _holder(run)
    try:
        cfg, mc = tiny(episodes=2)
        with pytest.raises(ConfigError, match=rf"field 'out'.*pid {p.pid}"):
            train(cfg, mc, get_method("m2"), 0, run, progress=False)
        assert sorted(x.name for x in run.iterdir()) == [LOCK_FILE]
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    cfg, mc = tiny(episodes=2)
    train(cfg, mc, get_method("m2"), 0, run, progress=False)  # free again: trains, and leaves no lock file
    assert (run / "complete.json").is_file() and not (run / LOCK_FILE).exists()


@pytest.mark.slow
def test_two_train_processes_on_one_out(tmp_path: Path) -> None:
    """`train` into a folder another `train` is writing is refused with one line (exit 2) and
    changes nothing; once the first is killed the folder's lock is free."""
    out = tmp_path / "run"
    exe = Path(PY).with_name("safeplatoon")
    first = subprocess.Popen([str(exe), "train", "--method", "m2", "--episodes", "400", "--out", str(out)],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=_env())
    try:
        def locked() -> bool:
            try:
                check_unlocked(out)
            except ConfigError:
                return True
            return False

        assert _wait_until(locked, 120, 0.2), "the first train never took the lock"
        before = sorted(p.name for p in out.iterdir())
        res = safeplatoon("train", "--method", "m2", "--episodes", "400", "--out", str(out), timeout=120)
        assert first.poll() is None, "the first train ended before the check"
        assert_refused(res, "field 'out'", "being written by another process", f"pid {first.pid}")
        assert LOCK_FILE in before and not (out / "policy.pt").exists()
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait()
    check_unlocked(out)
    with folder_lock(out):
        pass


def test_sweep_refuses_a_run_folder_being_written(tmp_path: Path) -> None:
    """A sweep whose run folder another writer holds (e.g. a worker of an earlier sweep on a
    cluster) is refused before Ray starts, and the folder is left as it was."""
    import ray

    cell = tmp_path / "sw" / "m2" / "seed0"
    with folder_lock(cell):
        res = safeplatoon_inprocess("sweep", "--methods", "m2", "--seeds", "0", "--episodes", "2",
                                    "--out", str(tmp_path / "sw"))
        assert_refused(res, "field 'out'", str(cell), "being written by another process",
                       f"pid {os.getpid()}")
        assert sorted(p.name for p in cell.iterdir()) == [LOCK_FILE]
    assert not ray.is_initialized() and not (tmp_path / "sw" / "summary.json").exists()


# ------------------------------------------------------------------------------ driver death
_FAKE_DRIVER = """
import subprocess, sys, time
from safeplatoon.runtime import distributed
reaper = distributed._start_reaper()
child = subprocess.Popen(["sleep", "120"])
print(child.pid, reaper.pid, flush=True)
if sys.argv[1] == "bye":
    distributed._stop_reaper(reaper)
    print("stopped", flush=True)
time.sleep(120)
"""


@pytest.mark.slow
@pytest.mark.parametrize("ending", ["sigkill", "bye"])
def test_reaper_kills_what_a_killed_driver_started(ending: str) -> None:
    """A local session's reaper SIGKILLs the driver's descendants when the driver dies without
    stopping it, and leaves them alone after a normal stop."""
    drv = subprocess.Popen([PY, "-c", _FAKE_DRIVER, ending], stdout=subprocess.PIPE, text=True, env=_env())
    assert drv.stdout is not None
    child, reaper = (int(x) for x in drv.stdout.readline().split())
    child_start = _start_time(child)
    try:
        if ending == "bye":
            assert drv.stdout.readline().strip() == "stopped"
            assert _wait_until(lambda: _start_time(reaper) is None, 10)
        time.sleep(2.5 * REAPER_SCAN_S)  # the reaper's scans see the child
        drv.send_signal(signal.SIGKILL)
        drv.wait()
        gone = _wait_until(lambda: _start_time(child) != child_start, 3)
        assert gone == (ending == "sigkill")
    finally:
        if _start_time(child) == child_start:
            os.kill(child, signal.SIGKILL)


def test_worker_watch_ends_the_worker_when_its_driver_dies() -> None:
    """_watch_driver ends its process (exit DRIVER_GONE_EXIT) promptly after the driver's SIGKILL."""
    from safeplatoon.runtime.distributed import DRIVER_GONE_EXIT, _boot_id

    driver = subprocess.Popen(["sleep", "120"])
    ident = (_boot_id(), driver.pid, int(_start_time(driver.pid) or 0))
    code = ("import sys, time\nfrom safeplatoon.runtime.distributed import _watch_driver\n"
            f"_watch_driver({ident!r})\nprint('watching', flush=True)\ntime.sleep(60)\n")
    worker = subprocess.Popen([PY, "-c", code], stdout=subprocess.PIPE, text=True, env=_env())
    try:
        assert worker.stdout is not None and worker.stdout.readline().strip() == "watching"
        time.sleep(0.5)
        assert worker.poll() is None  # the driver lives: the worker goes on
        driver.send_signal(signal.SIGKILL)
        driver.wait()
        t0 = time.monotonic()
        assert worker.wait(timeout=5) == DRIVER_GONE_EXIT
        assert time.monotonic() - t0 < 2
    finally:
        if worker.poll() is None:
            worker.kill()
            worker.wait()


@pytest.mark.slow
def test_sigkilled_sweep_leaves_no_process_and_no_writer(tmp_path: Path) -> None:
    """SIGKILL of a training `sweep`: within a few seconds no process it started is left (Ray's
    GCS, raylet, agents, workers) and nothing in its run folders changes afterwards."""
    sw = tmp_path / "sw"
    exe = Path(PY).with_name("safeplatoon")
    drv = subprocess.Popen([str(exe), "sweep", "--methods", "m2", "--seeds", "0-1", "--episodes", "200",
                            "--num-cpus", "2", "--out", str(sw)],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=_env())
    try:
        logs = [sw / "m2" / f"seed{k}" / "log.csv" for k in (0, 1)]
        assert _wait_until(lambda: any(p.exists() for p in logs), 150, 0.2), "no run started training"
        procs = _descendants(drv.pid)
        assert any("ray::" in Path(f"/proc/{p}/cmdline").read_text(errors="replace") for p in procs
                   if _start_time(p) is not None)
    finally:
        drv.send_signal(signal.SIGKILL)
        drv.wait()
    t0 = time.monotonic()
    assert _wait_until(lambda: not _alive(procs), 10, 0.1), _alive(procs)
    left_s = time.monotonic() - t0

    def snapshot() -> dict[str, tuple[int, int]]:
        return {str(p.relative_to(sw)): (p.stat().st_mtime_ns, p.stat().st_size)
                for p in sorted(sw.rglob("*")) if p.is_file()}

    before = snapshot()
    time.sleep(3)
    assert snapshot() == before
    assert left_s < 10
    # and a new writer may take the run folders at once (the killed workers' locks are gone)
    for k in (0, 1):
        check_unlocked(sw / "m2" / f"seed{k}")
