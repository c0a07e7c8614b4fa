"""Wall time of ``safeplatoon reproduce`` on one worker process and on several, in the same run,
and a check that both wrote the same numbers.

Runs the full reproduction (shipped files; ``--quick`` for the tiny budget) first with
``--workers 1`` (every job one after the other in one process: the serial baseline) and then with
``--workers N`` (default: this machine's cores; the jobs as Ray tasks), each as a user runs it (the
console script in a subprocess), and prints both wall times and their ratio. Then it compares
every result file of the two runs: byte for byte, except the fields that hold seconds or the
worker count (``timings_s``, ``seconds``, ``workers``) and the report's timing lines. With
``--reference DIR`` the parallel run's files are also compared with an earlier run's folder
(e.g. one written by an older revision). ``--per-job`` prints the serial run's seconds per job
(what :data:`safeplatoon.report.reproduction.JOB_SECONDS` holds).

    .venv/bin/python benchmarks/reproduce_speed.py [--workers N] [--quick] [--reference DIR] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

FILES = ("claims.json", "regions.json", "table.csv", "table_braking.csv", "table_seeds.csv", "seeds.json",
         "extras.json", "uncertainty.json", "sumo.json", "cases.json")
VOLATILE = {"timings_s", "seconds", "workers"}  # seconds and worker counts differ by construction


def _strip(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _strip(v) for k, v in x.items() if k not in VOLATILE}
    if isinstance(x, list):
        return [_strip(v) for v in x]
    return x


def run(out: Path, workers: int, quick: bool) -> float:
    exe = Path(sys.executable).with_name("safeplatoon")
    cmd = [str(exe), "reproduce", "--out", str(out), "--workers", str(workers)]
    cmd += ["--quick"] if quick else []
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def compare(a: Path, b: Path) -> list[str]:
    """Names of the result files that differ (beyond seconds and worker counts)."""
    bad = []
    for name in FILES:
        fa, fb = a / name, b / name
        if not fa.is_file() or not fb.is_file():
            if fa.is_file() != fb.is_file():
                bad.append(f"{name} (only in one)")
            continue
        if name.endswith(".json"):
            same = _strip(json.loads(fa.read_text())) == _strip(json.loads(fb.read_text()))
        else:
            same = fa.read_bytes() == fb.read_bytes()
        if not same:
            bad.append(name)
    return bad


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--quick", action="store_true", help="the tiny budget of the tests")
    ap.add_argument("--reference", type=Path, default=None,
                    help="also compare with this earlier run's folder")
    ap.add_argument("--keep", type=Path, default=None, help="keep both runs' folders here")
    ap.add_argument("--per-job", action="store_true", help="print the serial run's seconds per job")
    args = ap.parse_args()
    root = args.keep or Path(tempfile.mkdtemp(prefix="reproduce-speed-"))
    root.mkdir(parents=True, exist_ok=True)
    one, many = root / "workers1", root / f"workers{args.workers}"
    for d in (one, many):
        shutil.rmtree(d, ignore_errors=True)
    t1 = run(one, 1, args.quick)
    tn = run(many, args.workers, args.quick)
    print(f"reproduce{' --quick' if args.quick else ''}: --workers 1 {t1:.1f} s, --workers {args.workers} "
          f"{tn:.1f} s; speed-up {t1 / tn:.2f}x (same run, {os.cpu_count()} cores)")
    bad = compare(one, many)
    print("same numbers on 1 and on", args.workers, "workers:", "yes" if not bad else f"NO, differ: {bad}")
    if args.reference is not None:
        bad_ref = compare(args.reference, many)
        print(f"same numbers as {args.reference}:", "yes" if not bad_ref else f"NO, differ: {bad_ref}")
    if args.per_job:
        t = json.loads((one / "cases.json").read_text())["timings_s"]
        print("serial seconds per job:", json.dumps(t))
    if args.keep is None:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
