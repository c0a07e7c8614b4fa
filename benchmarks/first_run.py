"""What a first ``safeplatoon reproduce`` on a fresh clone pays that a second run does not, in one run.

Copies the imported package's sources (no ``__pycache__``: no byte code, no numba cache) into a
temporary folder and runs, as a user runs it (``python -m safeplatoon`` in a subprocess, that copy
first on ``PYTHONPATH``, a fresh ``MPLCONFIGDIR``):

1. ``cold``: ``reproduce`` on the fresh copy, as the first run on a fresh clone without a warm-up;
2. ``warm``: the same command again (every cache in place);
3. ``warm-up`` then ``after warm-up``: a second fresh copy, ``python -m safeplatoon.commands.warmup``
   (what the Makefile's install step runs), then ``reproduce`` (the first run after ``make``).

For each it prints the wall seconds and the CPU seconds (user + system) of the process and of
everything it started (Ray's processes included: this script is a child subreaper, so orphaned
grandchildren are reaped here and their CPU time counted). On a busy machine the wall seconds are
inflated, the CPU seconds much less: compare the CPU columns. ``--quick`` runs the tiny budget.

    .venv/bin/python benchmarks/first_run.py [--quick] [--workers N]
"""

from __future__ import annotations

import argparse
import ctypes
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import safeplatoon

PR_SET_CHILD_SUBREAPER = 36  # linux/prctl.h


def _reap_orphans(grace: float = 30.0) -> None:
    """Wait (up to ``grace`` s) for the processes re-parented to this one (Ray's, after shutdown)."""
    end = time.monotonic() + grace
    while time.monotonic() < end:
        try:
            pid, _ = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return  # no children left
        if pid == 0:
            time.sleep(0.1)


def timed(cmd: list[str], env: dict[str, str]) -> tuple[float, float]:
    """Run ``cmd``; its wall seconds and the CPU seconds of it and everything it started."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    _reap_orphans()
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def fresh_copy(root: Path) -> dict[str, str]:
    """The package's sources under ``root/src`` without caches; the environment that runs them."""
    pkg = Path(safeplatoon.__file__).resolve().parent
    shutil.copytree(pkg, root / "src" / "safeplatoon", ignore=shutil.ignore_patterns("__pycache__"))
    env = dict(os.environ, PYTHONPATH=str(root / "src"), MPLCONFIGDIR=str(root / "mpl"),
               PYTHONWARNINGS="ignore")
    env.pop("NUMBA_CACHE_DIR", None)  # numba's cache beside the (fresh) sources, as on a clone
    return env


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="reproduce --quick (tiny budget)")
    ap.add_argument("--workers", type=int, default=None, help="reproduce --workers (default: its own)")
    a = ap.parse_args()
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0) != 0:
        print("note: not a child subreaper: CPU seconds of orphaned processes are missed")
    extra = (["--quick"] if a.quick else []) + (["--workers", str(a.workers)] if a.workers else [])
    rows = []
    with tempfile.TemporaryDirectory(prefix="first-run-") as tmp:
        t = Path(tmp)
        repro = [sys.executable, "-m", "safeplatoon", "reproduce", *extra]
        env = fresh_copy(t / "a")
        rows.append(("cold", *timed([*repro, "--out", str(t / "a" / "r1")], env)))
        rows.append(("warm", *timed([*repro, "--out", str(t / "a" / "r2")], env)))
        env = fresh_copy(t / "b")
        rows.append(("warm-up", *timed([sys.executable, "-m", "safeplatoon.commands.warmup"], env)))
        rows.append(("after warm-up", *timed([*repro, "--out", str(t / "b" / "r1")], env)))
    print(f"reproduce {' '.join(extra)} on {os.cpu_count()} cores, load average "
          f"{os.getloadavg()[0]:.1f} at the end")
    print(f"{'run':<15}{'wall s':>10}{'CPU s':>10}")
    for name, wall, cpu in rows:
        print(f"{name:<15}{wall:>10.1f}{cpu:>10.1f}")
    cold, warm = rows[0][2], rows[1][2]
    print(f"first-run cost: {cold - warm:.1f} CPU s without the warm-up, "
          f"{rows[3][2] - warm:+.1f} CPU s after it (the warm-up itself: {rows[2][2]:.1f} CPU s)")


if __name__ == "__main__":
    main()
