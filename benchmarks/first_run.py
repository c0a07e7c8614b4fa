"""What a first ``safeplatoon reproduce`` on a fresh clone pays that a second run does not, in one run.

Copies the imported package's sources (no ``__pycache__``: no byte code, no numba cache) into a
temporary folder and runs, as a user runs it (``python -m safeplatoon`` in a subprocess, that copy
first on ``PYTHONPATH``, a fresh ``MPLCONFIGDIR``):

1. ``cold``: ``reproduce`` on the fresh copy, as the first run on a fresh clone without a warm-up;
2. ``warm``: the same command again (every cache in place);
3. ``warm-up`` then ``after warm-up``: a second fresh copy, ``python -m safeplatoon.commands.warmup``
   (what the Makefile's install step runs), then ``reproduce`` (the first run after ``make``);
   with ``--after-warm-up`` only these, then ``second run`` (the same command again) as the
   baseline: two reproduce runs instead of three.

For each it prints the wall seconds and the CPU seconds (user + system) of the process and of
every process it started, Ray's workers, raylet, GCS and agents included, also by group: the tree
is sampled from ``/proc`` (``getrusage`` misses Ray's workers, which their killed raylet never
reaps), and processes left behind are followed (this script is a child subreaper). On a busy
machine the wall seconds are inflated, the CPU seconds much less: compare the CPU columns.
``--quick`` runs the tiny budget; ``--keep DIR`` keeps the first run's folder after the warm-up;
``--jobs FIRST BASE`` only compares each job's seconds in two existing ``reproduce`` folders.

    .venv/bin/python benchmarks/first_run.py [--quick] [--workers N] [--after-warm-up] [--keep DIR]
    .venv/bin/python benchmarks/first_run.py --jobs FIRST_RESULTS BASE_RESULTS
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import safeplatoon

PR_SET_CHILD_SUBREAPER = 36  # linux/prctl.h


TICK = os.sysconf("SC_CLK_TCK")
# the /proc sampling period: a process's last <= 0.2 s of CPU (or all of a shorter life) is missed
SAMPLE_S = 0.2


def _table() -> dict[int, tuple[int, str, str, float]]:
    """``{pid: (parent pid, start time, name, user + system CPU seconds)}`` of every live process."""
    out = {}
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            s = Path(f"/proc/{name}/stat").read_text()
        except OSError:
            continue
        comm = s[s.index("(") + 1:s.rindex(")")]
        f = s[s.rindex(")") + 2:].split()
        if f[0] in ("Z", "X"):
            continue
        out[int(name)] = (int(f[1]), f[19], comm, (int(f[11]) + int(f[12])) / TICK)
    return out


def _descendants(table: dict[int, tuple[int, str, str, float]], root: int) -> set[int]:
    kids: dict[int, list[int]] = {}
    for pid, (ppid, *_) in table.items():
        kids.setdefault(ppid, []).append(pid)
    out, todo = set(), [root]
    while todo:
        for c in kids.get(todo.pop(), []):
            if c not in out:
                out.add(c)
                todo.append(c)
    return out


def _group(pid: int, comm: str, driver: int) -> str:
    if pid == driver:
        return "driver"
    return "Ray workers" if comm.startswith("ray::") else "other (Ray's raylet, GCS, agents)"


def timed(cmd: list[str], env: dict[str, str], grace: float = 30.0) -> tuple[float, float, dict[str, float]]:
    """Run ``cmd``; its wall seconds, the CPU seconds (user + system) of it and of every process it
    started, and those seconds by group (driver, Ray workers, the rest).

    The process tree is sampled from ``/proc`` every :data:`SAMPLE_S` (each process's last value
    counts), while the command runs and then while processes it left behind (re-parented to this
    subreaper) live, up to ``grace`` s; then they are reaped. ``getrusage(RUSAGE_CHILDREN)`` alone
    misses Ray's workers: they are reaped by their raylet, which is killed, not waited for."""
    me = os.getpid()
    seen: dict[tuple[int, str], tuple[int, str, float]] = {}
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL)
    end = None
    while True:
        table = _table()
        tree = _descendants(table, me)
        for pid in tree:
            _, start, comm, cpu = table[pid]
            seen[(pid, start)] = (pid, comm, cpu)
        if end is None and proc.poll() is not None:
            end = time.perf_counter()
        if end is not None and (not tree or time.perf_counter() - end > grace):
            break
        while end is not None:  # reap the orphans re-parented here (the command is reaped by poll)
            try:
                pid, _ = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                break
            if pid == 0:
                break
        time.sleep(SAMPLE_S)
    if proc.returncode != 0:
        raise subprocess.CalledProcessError(proc.returncode, cmd)
    groups: dict[str, float] = {}
    for pid, comm, cpu in seen.values():
        g = _group(pid, comm, proc.pid)
        groups[g] = groups.get(g, 0.0) + cpu
    return end - t0, sum(groups.values()), groups


def _cache_files(root: Path) -> set[Path]:
    """The files under the copy's sources and matplotlib folder (byte code, numba's cache, fonts)."""
    return {f for d in ("src", "mpl") for f in (root / d).rglob("*") if f.is_file()}


def _job_seconds(out: Path) -> dict[str, float]:
    """The seconds of each job of a reproduce folder (``cases.json``'s ``timings_s``)."""
    t = json.loads((out / "cases.json").read_text())["timings_s"]
    return {k: v for k, v in t.items() if k != "workers"}


def print_jobs(first: str, base: str, jobs: list[dict[str, float]]) -> None:
    """Each job's seconds in two runs and their ratio, in the first run's order."""
    print(f"seconds of each job (cases.json): {first}, {base}, {first} / {base}")
    for k, v in jobs[0].items():
        w = jobs[1].get(k, float("nan"))
        print(f"  {k:<26}{v:>8.1f}{w:>8.1f}{v / w if w else float('nan'):>8.3f}")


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
    ap.add_argument("--after-warm-up", action="store_true",
                    help="only what `make` does: warm-up, first run, second run (two reproduce runs)")
    ap.add_argument("--keep", type=Path, default=None,
                    help="copy the first run's folder (after the warm-up) here, e.g. for compare_results")
    ap.add_argument("--jobs", type=Path, nargs=2, metavar=("FIRST", "BASE"), default=None,
                    help="only print each job's seconds of two existing reproduce folders and their ratio")
    a = ap.parse_args()
    if a.jobs is not None:
        print_jobs(str(a.jobs[0]), str(a.jobs[1]), [_job_seconds(d) for d in a.jobs])
        return
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0) != 0:
        print("note: not a child subreaper: processes left behind by a run are not followed")
    extra = (["--quick"] if a.quick else []) + (["--workers", str(a.workers)] if a.workers else [])
    rows: dict[str, tuple[float, float, dict[str, float]]] = {}
    new: dict[str, set[Path]] = {}  # the cache files each run wrote into its copy
    with tempfile.TemporaryDirectory(prefix="first-run-") as tmp:
        t = Path(tmp)
        repro = [sys.executable, "-m", "safeplatoon", "reproduce", *extra]

        def run(name: str, cmd: list[str], root: Path, env: dict[str, str]) -> None:
            n = _cache_files(root)
            rows[name] = timed(cmd, env)
            new[name] = _cache_files(root) - n

        if not a.after_warm_up:
            env = fresh_copy(t / "a")
            run("cold", [*repro, "--out", str(t / "a" / "r1")], t / "a", env)
            run("warm", [*repro, "--out", str(t / "a" / "r2")], t / "a", env)
        env = fresh_copy(t / "b")
        run("warm-up", [sys.executable, "-m", "safeplatoon.commands.warmup"], t / "b", env)
        run("after warm-up", [*repro, "--out", str(t / "b" / "r1")], t / "b", env)
        if a.after_warm_up:
            run("second run", [*repro, "--out", str(t / "b" / "r2")], t / "b", env)
        pair = (t / "b" / "r1", t / "b" / "r2") if a.after_warm_up else (t / "a" / "r1", t / "a" / "r2")
        jobs = [_job_seconds(d) for d in pair]
        if a.keep is not None:
            shutil.copytree(t / "b" / "r1", a.keep, dirs_exist_ok=True)
    print(f"reproduce {' '.join(extra)} on {os.cpu_count()} cores, load average "
          f"{os.getloadavg()[0]:.1f} at the end")
    groups = sorted({g for _, _, gs in rows.values() for g in gs})
    head = f"{'run':<15}{'wall s':>10}{'CPU s':>10}{'kernels':>9}{'files':>7}"
    print(head + "".join(f"{g:>36}" for g in groups))
    for name, (wall, cpu, gs) in rows.items():
        k = sum(f.suffix == ".nbc" for f in new[name])
        print(f"{name:<15}{wall:>10.1f}{cpu:>10.1f}{k:>9}{len(new[name]):>7}"
              + "".join(f"{gs.get(g, 0.0):>36.1f}" for g in groups))
    print("kernels: numba signatures the run compiled and cached (new *.nbc files); files: every file it "
          "wrote into the copy's sources and matplotlib folder (byte code, numba's cache, font list)")
    base = rows["warm"] if "warm" in rows else rows["second run"]
    first = rows["after warm-up"]
    print(f"first run after the warm-up / {'warm' if 'warm' in rows else 'second'} run: "
          f"wall {first[0] / base[0]:.3f}, CPU {first[1] / base[1]:.3f} ({first[1] - base[1]:+.1f} CPU s)")
    names = ("after warm-up", "second run") if a.after_warm_up else ("cold", "warm")
    print_jobs(*names, jobs)
    if "cold" in rows:
        cold = rows["cold"]
        print(f"cold (no warm-up) / warm run: wall {cold[0] / base[0]:.3f}, CPU {cold[1] / base[1]:.3f} "
              f"({cold[1] - base[1]:+.1f} CPU s; the warm-up itself: {rows['warm-up'][1]:.1f} CPU s)")


if __name__ == "__main__":
    main()
