"""The first-run costs of a fresh clone other than numba's kernels, each against its warm baseline
in the same run: Python byte code and matplotlib's font cache.

Each part runs in a fresh subprocess (CPU seconds: user + system of that process), alternating
cold and warm ``--repeat`` times, and prints the medians and their difference:

- ``import``: import every module of the package (``pkgutil.walk_packages``) from a copy of its
  sources without ``__pycache__`` (cold: Python compiles each module) and again (warm: the byte
  code written by the cold run);
- ``matplotlib``: import pyplot and save a figure with text, with a fresh ``MPLCONFIGDIR`` (cold:
  matplotlib builds its font list) and again with the same one (warm).

numba's kernels are what ``python -m safeplatoon.commands.warmup`` compiles at install;
``benchmarks/first_run.py`` measures whole runs with and without it.

    .venv/bin/python benchmarks/first_run_parts.py [--repeat N]
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import safeplatoon

IMPORT_ALL = """
import importlib, pkgutil, safeplatoon
for m in pkgutil.walk_packages(safeplatoon.__path__, "safeplatoon."):
    if not m.name.endswith("__main__"):
        importlib.import_module(m.name)
"""
MPL = """
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
fig = plt.figure()
fig.text(0.5, 0.5, "headway 1.2 s")
fig.savefig(__import__("sys").argv[1])
"""


def cpu(code: str, env: dict[str, str], *args: str) -> float:
    """CPU seconds (user + system) of ``python -c code args`` in a subprocess."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run([sys.executable, "-c", code, *args], check=True, env=env)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="cold/warm pairs per part (default 3)")
    a = ap.parse_args()
    pkg = Path(safeplatoon.__file__).resolve().parent
    res: dict[str, tuple[list[float], list[float]]] = {"import": ([], []), "matplotlib": ([], [])}
    with tempfile.TemporaryDirectory(prefix="first-run-parts-") as tmp:
        t = Path(tmp)
        for i in range(a.repeat):
            src = t / f"src{i}"
            shutil.copytree(pkg, src / "safeplatoon", ignore=shutil.ignore_patterns("__pycache__"))
            env = dict(os.environ, PYTHONPATH=str(src), MPLCONFIGDIR=str(t / "mpl-warm"))
            res["import"][0].append(cpu(IMPORT_ALL, env))
            res["import"][1].append(cpu(IMPORT_ALL, env))
            env = dict(os.environ, MPLCONFIGDIR=str(t / f"mpl{i}"))
            res["matplotlib"][0].append(cpu(MPL, env, str(t / "fig.png")))
            res["matplotlib"][1].append(cpu(MPL, env, str(t / "fig.png")))
    print(f"CPU seconds per process, median of {a.repeat} (cold, warm alternating); "
          f"load average {os.getloadavg()[0]:.1f}")
    print(f"{'part':<12}{'cold':>8}{'warm':>8}{'cold - warm':>13}{'cold / warm':>13}")
    for name, (cold, warm) in res.items():
        c, w = statistics.median(cold), statistics.median(warm)
        print(f"{name:<12}{c:>8.2f}{w:>8.2f}{c - w:>+13.2f}{c / w:>13.3f}")


if __name__ == "__main__":
    main()
