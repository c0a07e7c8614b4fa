"""In CI (``CI`` set, as `.ci/run` runs), a test that skips because a dependency `make test` installs
is missing fails instead: a libsumo that does not load, or a missing quadprog, would otherwise turn
the SUMO and QP reference tests into silent skips. On a developer's machine without an extra the
skip stays a skip.

The dependencies are read from ``pyproject.toml``: the package's own, and the extras `make test`
installs (:data:`MAKE_TEST_EXTRAS`, the Makefile's ``pip install -e '.[test,sumo]'``).
"""

from __future__ import annotations

import os
import re
import tomllib
from collections.abc import Generator
from pathlib import Path
from typing import Any

import pytest

MAKE_TEST_EXTRAS = ("test", "sumo")  # the Makefile's `pip install -e '.[test,sumo]'`
# distribution name -> import name, where they differ
IMPORT_NAMES = {"pyyaml": "yaml", "pillow": "PIL"}


PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"


def required_modules(pyproject: Path = PYPROJECT) -> set[str]:
    """Top-level import names of every dependency `make test` installs."""
    project = tomllib.loads(pyproject.read_text())["project"]
    reqs = list(project["dependencies"])
    for extra in MAKE_TEST_EXTRAS:
        reqs += project["optional-dependencies"][extra]
    names = {re.split(r"[<>=!~\[; ]", r, maxsplit=1)[0].strip().lower() for r in reqs}
    return {IMPORT_NAMES.get(n, n.replace("-", "_")) for n in names}


REQUIRED = required_modules()
# the reasons a skip for a missing module gives: pytest.importorskip's, and "<module> not installed"
_MISSING = (re.compile(r"could not import '([\w.]+)'"), re.compile(r"\b([\w.]+) (?:is )?not installed"))


def missing_dependency(reason: str) -> str | None:
    """The required module a skip reason says is missing, or ``None``."""
    for pat in _MISSING:
        m = pat.search(reason)
        if m and m.group(1).split(".")[0] in REQUIRED:
            return m.group(1)
    return None


def _reason(report: pytest.TestReport) -> str:
    lr: Any = report.longrepr
    return str(lr[2]) if isinstance(lr, tuple) and len(lr) == 3 else str(lr)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Generator[None, Any, None]:
    outcome = yield
    report: pytest.TestReport = outcome.get_result()
    if not os.environ.get("CI") or not report.skipped or hasattr(report, "wasxfail"):
        return
    module = missing_dependency(_reason(report))
    if module is not None:
        report.outcome = "failed"
        report.longrepr = (
            f"{item.nodeid}: skipped in CI because '{module}' is missing, but `make test` installs it "
            f"(skip reason: {_reason(report)})"
        )
