"""Run the real ``safeplatoon`` console script as a user would."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path


def safeplatoon(
    *args: str, cwd: Path | None = None, timeout: float = 600
) -> subprocess.CompletedProcess[str]:
    exe = Path(sys.executable).with_name("safeplatoon")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "safeplatoon"]
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    return subprocess.run(
        [*cmd, *args], capture_output=True, text=True, cwd=cwd, timeout=timeout, env=env, check=False
    )


def assert_refused(res: subprocess.CompletedProcess[str], *needles: str) -> None:
    """Exit code 2, exactly one line on stderr naming the problem, no traceback."""
    assert res.returncode == 2, (res.returncode, res.stdout, res.stderr)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr
    assert "Traceback" not in res.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])
