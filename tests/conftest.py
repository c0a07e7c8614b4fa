"""Shared fixtures: platoon layouts and the CLI runners of ``cli_helpers``.

Thread settings are not made here: importing ``safeplatoon`` applies them
(:mod:`safeplatoon.threads`, one torch intra-op thread unless ``SAFEPLATOON_TORCH_THREADS``).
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
settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")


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
    tensor path (tests/test_safety_fastpath.py, tests/test_safety_barrier.py)."""
    from safeplatoon.safety import CBFLayer  # the numba solver loads only for the tests using it

    if request.param == "torch":
        monkeypatch.setattr(CBFLayer, "_fusable", lambda *a: False)
    else:
        def refuse(*a: object) -> None:
            raise AssertionError("the tensor path ran where the fused one applies")

        monkeypatch.setattr(CBFLayer, "_forward_torch", refuse)
    return request.param
