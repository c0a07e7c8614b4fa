"""Run ``safeplatoon`` as a user would: the real console script in a subprocess
(:func:`safeplatoon`), or its entry point :func:`safeplatoon.cli.main` in this process
(:func:`safeplatoon_inprocess`: the same code path minus the ~1 s of interpreter and torch start-up,
for the many refusal checks)."""

from __future__ import annotations

import contextlib
import io
import os
import subprocess
import sys
import warnings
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


def safeplatoon_inprocess(*args: str) -> subprocess.CompletedProcess[str]:
    """``safeplatoon.cli.main(args)`` with stdout/stderr captured and the exit code it gives."""
    from safeplatoon.cli import main

    out, err = io.StringIO(), io.StringIO()
    code = 0
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # as PYTHONWARNINGS=ignore does for the subprocess
        try:
            main(list(args))
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 1
    return subprocess.CompletedProcess(["safeplatoon", *args], code, out.getvalue(), err.getvalue())


def assert_refused(res: subprocess.CompletedProcess[str], *needles: str) -> None:
    """Exit code 2, exactly one line on stderr naming the problem, no traceback."""
    assert res.returncode == 2, (res.returncode, res.stdout, res.stderr)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr
    assert "Traceback" not in res.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])
