"""Import the package as it was at a git revision, next to the working tree's, for same-run timings.

``load_baseline("5c66b96")`` extracts ``src/safeplatoon`` of that revision (``git archive``) once
into ``$TMPDIR/safeplatoon-baseline-<sha>/safeplatoon_base`` and imports it as the package
``safeplatoon_base``. The package uses relative imports only, so the copy is self-contained: its
own layer, kernels and solver (numba caches them in that folder after the first run). A benchmark
can then time the old and the new code back to back, round-robin, in one process.
"""

from __future__ import annotations

import importlib
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parents[1]
NAME = "safeplatoon_base"
DEFAULT_REF = "5c66b96"
"""The last commit before the CBF maths were written once (safety/cbf.py): today's code."""


def load_baseline(ref: str = DEFAULT_REF) -> ModuleType:
    """The package at git revision ``ref`` of this repository, imported as ``safeplatoon_base``."""
    sha = subprocess.run(["git", "rev-parse", "--verify", f"{ref}^{{commit}}"], cwd=ROOT, check=True,
                         capture_output=True, text=True).stdout.strip()
    dest = Path(tempfile.gettempdir()) / f"safeplatoon-baseline-{sha[:12]}"
    pkg = dest / NAME
    if not pkg.is_dir():
        tmp = Path(tempfile.mkdtemp(prefix="safeplatoon-baseline-"))
        archive = subprocess.run(["git", "archive", sha, "src/safeplatoon"], cwd=ROOT, check=True,
                                 capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(tmp)], input=archive, check=True)
        dest.mkdir(parents=True, exist_ok=True)
        shutil.move(str(tmp / "src" / "safeplatoon"), str(pkg))
        shutil.rmtree(tmp, ignore_errors=True)
    if NAME in sys.modules:
        return sys.modules[NAME]
    sys.path.insert(0, str(dest))
    try:
        return importlib.import_module(NAME)
    finally:
        sys.path.remove(str(dest))


def baseline_module(base: ModuleType, name: str) -> ModuleType:
    """``safeplatoon_base.<name>`` (e.g. ``"safety.layer"``)."""
    return importlib.import_module(f"{base.__name__}.{name}")
