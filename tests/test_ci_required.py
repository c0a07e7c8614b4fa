"""The CI rule of ``ci_required``: a skip for a missing dependency that `make test` installs fails
when ``CI`` is set and stays a skip without it; other skips stay skips."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from ci_required import REQUIRED, missing_dependency

TESTS = Path(__file__).resolve().parent

CASES = '''
import sys
import pytest

def test_libsumo_that_does_not_load(monkeypatch):
    monkeypatch.setitem(sys.modules, "libsumo", None)  # `import libsumo` raises ImportError
    pytest.importorskip("libsumo")

@pytest.mark.skipif(True, reason="quadprog not installed (test extra)")
def test_quadprog_missing():
    pass

def test_optional_module_not_in_make_test():
    pytest.importorskip("no_such_module_anywhere")

def test_other_reason():
    pytest.skip("no fork on this platform")
'''


def _run(tmp_path: Path, ci: bool) -> dict[str, str]:
    (tmp_path / "conftest.py").write_text(
        f"import sys\nsys.path.insert(0, {str(TESTS)!r})\n"
        "from ci_required import pytest_runtest_makereport  # noqa: F401\n"
    )
    (tmp_path / "test_cases.py").write_text(CASES)
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    if ci:
        env["CI"] = "true"
    res = subprocess.run(
        [sys.executable, "-m", "pytest", "-v", "-p", "no:cacheprovider", "test_cases.py"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120, check=False,
    )
    out = {}
    for line in res.stdout.splitlines():  # "test_cases.py::test_x SKIPPED (...) [25%]"
        if line.startswith("test_cases.py::"):
            test, word = line.split()[:2]
            name = next(t for t in ("libsumo", "quadprog", "optional", "other") if t in test)
            out.setdefault(name, "FAILED" if word in ("FAILED", "ERROR") else word)  # setup: ERROR
    assert (res.returncode != 0) == ci, res.stdout
    return out


def test_required_modules_are_those_make_test_installs() -> None:
    assert {"libsumo", "quadprog", "ray", "scipy", "torch", "hypothesis", "yaml", "PIL"} <= REQUIRED
    assert missing_dependency("could not import 'libsumo': No module named 'libsumo'") == "libsumo"
    assert missing_dependency("could not import 'scipy.stats': x") == "scipy.stats"
    assert missing_dependency("quadprog not installed (test extra)") == "quadprog"
    assert missing_dependency("could not import 'cvxpy': x") is None  # bench extra only
    assert missing_dependency("no fork on this platform") is None


@pytest.mark.parametrize("ci", [True, False], ids=["ci", "developer"])
def test_a_missing_required_dependency_fails_in_ci_and_skips_elsewhere(tmp_path: Path, ci: bool) -> None:
    got = _run(tmp_path, ci)
    want = "FAILED" if ci else "SKIPPED"
    assert got == {"libsumo": want, "quadprog": want, "optional": "SKIPPED", "other": "SKIPPED"}, got
