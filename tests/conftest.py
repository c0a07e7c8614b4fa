"""Shared fixtures: platoon layouts and the CLI runners of ``cli_helpers``.

Thread settings are not made here: importing ``safeplatoon`` applies them
(:mod:`safeplatoon.runtime.threads`, one torch intra-op thread unless ``SAFEPLATOON_TORCH_THREADS``).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from subprocess import CompletedProcess
from typing import Any

import pytest
from hypothesis import settings

import safeplatoon  # noqa: F401  (applies the package's thread settings before any test runs)
from ci_required import pytest_runtest_makereport  # noqa: F401  (CI: a skip for a missing dependency fails)
from cli_helpers import safeplatoon as run_subprocess
from cli_helpers import safeplatoon_inprocess
from safeplatoon.config import PlatoonConfig

# Layouts the layer, the predictor and the CLI are checked on: the paper's, several CAVs with a
# limited range, a single CAV, a CAV in front with an asymmetric range.
LAYOUTS: dict[str, dict[str, Any]] = {
    "paper": {},  # n = 7, CAVs {2, 4}, whole-platoon range
    "four-cavs-range": {"n": 9, "cavs": [2, 4, 5, 8], "comm_ahead": 2, "comm_behind": 3},
    "one-cav": {"n": 5, "cavs": [3]},
    "front-cav": {"n": 8, "cavs": [1, 5], "comm_ahead": 1, "comm_behind": 2},
}

Runner = Callable[..., CompletedProcess[str]]

# Hypothesis: in CI (``CI`` set, as `.ci/run` runs) every property test draws the same examples
# each run (``derandomize``), so a submission passes or fails on its code, not on the draw; on a
# developer's machine the draws stay random, which is how new failing inputs are found (the CLI
# fuzz found `sweep --episodes <huge>` starting Ray that way). A failing draw prints its blob.
# No per-example deadline anywhere: the tests check correctness, not timings, and on the shared
# 2-core machine one draw (a first call that compiles or imports, or a busy neighbour) can take 40x
# another (355 ms against 9 ms measured), which Hypothesis reports as a flaky failure.
settings.register_profile("dev", deadline=None)
settings.register_profile("ci", derandomize=True, print_blob=True, deadline=None)
settings.load_profile("ci" if os.environ.get("CI") else "dev")


@pytest.fixture(params=list(LAYOUTS), ids=list(LAYOUTS))
def layout(request: pytest.FixtureRequest) -> PlatoonConfig:
    """Each of :data:`LAYOUTS` as a validated :class:`PlatoonConfig`."""
    return PlatoonConfig(**LAYOUTS[request.param])


@pytest.fixture
def cli() -> Runner:
    """``cli("simulate", ...)``: the CLI entry point in this process (refusal checks)."""
    return safeplatoon_inprocess


@pytest.fixture
def cli_subprocess() -> Runner:
    """``cli_subprocess("simulate", ...)``: the installed console script, as a user runs it."""
    return run_subprocess


@pytest.fixture(params=["fused", "torch"])
def path(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Run a safety-layer test on the fused numba path (and check that it is taken) or on the
    tensor path (tests/test_safety_layer_fastpath.py, tests/test_safety_cbf.py)."""
    from safeplatoon.safety import CBFLayer  # the numba solver loads only for the tests using it

    if request.param == "torch":
        monkeypatch.setattr(CBFLayer, "_fusable", lambda *a: False)
    else:
        def refuse(*a: object) -> None:
            raise AssertionError("the tensor path ran where the fused one applies")

        monkeypatch.setattr(CBFLayer, "_forward_torch", refuse)
    return request.param


# ----------------------------------------------------------------------------- parallel workers
# `make test` runs pytest-xdist workers with ``--dist loadgroup``. A test module's (or the
# session's) own fixture that is wider than one test (a ``reproduce --quick`` run, a Ray session,
# a reference training) is built once per worker that runs one of its tests; so every test using
# such a fixture goes to one worker (one xdist group per set of tests sharing those fixtures).
def _shared_fixtures(item: pytest.Item) -> list[str]:
    here = os.path.dirname(os.path.abspath(__file__))
    info = getattr(item, "_fixtureinfo", None)
    out = []
    for name, defs in (info.name2fixturedefs.items() if info else ()):
        for d in defs:
            src = getattr(d.func, "__code__", None)
            if d.scope != "function" and src is not None and src.co_filename.startswith(here):
                out.append(f"{d.baseid}::{name}")
    return out


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if not config.pluginmanager.hasplugin("xdist"):
        return
    parent: dict[str, str] = {}

    def root(k: str) -> str:
        while parent.setdefault(k, k) != k:
            k = parent[k]
        return k

    shared = {item.nodeid: _shared_fixtures(item) for item in items}
    for keys in shared.values():
        for k in keys[1:]:
            parent[root(k)] = root(keys[0])
    for item in items:
        keys = shared[item.nodeid]
        if keys and not any(m.name == "xdist_group" for m in item.iter_markers()):
            item.add_marker(pytest.mark.xdist_group(root(keys[0])))
    # Longest first: the scheduler hands out the groups (largest first), then the single tests in
    # collection order, each worker holding a few tests ahead; a long test handed out last keeps
    # one worker busy while the other has nothing left. So on the workers (whose collection order
    # the scheduler reads) the tests marked slow, and the groups holding one, come first; each
    # group keeps its order, everything else its place. Not in a one-process run, where a module's
    # tests stay together around its module fixtures.
    if hasattr(config, "workerinput"):
        def scope(item: pytest.Item) -> str:
            mark = item.get_closest_marker("xdist_group")
            return item.nodeid if mark is None else f"@{mark.args[0] if mark.args else mark.kwargs}"

        slow = {scope(item) for item in items if item.get_closest_marker("slow")}
        items.sort(key=lambda item: scope(item) not in slow)
