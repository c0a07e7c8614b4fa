"""Thread settings (safeplatoon.runtime.threads): applied on import, one home, refused when malformed."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numba
import pytest
import torch

from cli_helpers import assert_refused
from conftest import Runner
from safeplatoon.runtime import threads

PROBE = """
import json, os, sys
import safeplatoon, torch
from safeplatoon.config import build_config
from safeplatoon.loop.controllers import CarFollowingController
from safeplatoon.loop.rollout import run
from safeplatoon.safety import with_safety
before = torch.get_num_threads()
cfg = build_config({"platoon": {"steps": 20}, "safety": {"mode": "coop"}, "scenario": {"name": "brake"}})
run(cfg, with_safety(CarFollowingController(cfg.platoon), cfg), batch_size=64)  # numba QP kernels ran
env = os.environ
print(json.dumps({"before": before, "after": torch.get_num_threads(),
                  "omp": env.get("OMP_WAIT_POLICY"), "layer": env.get("NUMBA_THREADING_LAYER")}))
"""


def _probe(**env: str) -> dict[str, object]:
    e = {k: v for k, v in os.environ.items()
         if k not in ("SAFEPLATOON_TORCH_THREADS", "OMP_WAIT_POLICY", "NUMBA_THREADING_LAYER")}
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, check=True,
                         env={**e, **env}, timeout=300)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_import_applies_the_settings_and_the_qp_kernels_keep_them() -> None:
    assert _probe() == {"before": 1, "after": 1, "omp": "PASSIVE", "layer": "workqueue"}
    got = _probe(SAFEPLATOON_TORCH_THREADS="2", OMP_WAIT_POLICY="ACTIVE")
    assert (got["before"], got["after"], got["omp"]) == (2, 2, "ACTIVE")  # the user's settings win


def test_this_process_runs_with_the_package_setting() -> None:
    assert torch.get_num_threads() == threads.torch_threads_from_env()


def test_limited_sets_and_restores() -> None:
    t0, n0 = torch.get_num_threads(), numba.get_num_threads()
    with threads.limited(1):
        assert torch.get_num_threads() == 1 and numba.get_num_threads() == 1
    assert (torch.get_num_threads(), numba.get_num_threads()) == (t0, n0)


@pytest.mark.parametrize("raw", ["0", "two", "-1", "1.5"])
def test_malformed_thread_count_is_refused(monkeypatch: pytest.MonkeyPatch, cli: Runner, raw: str) -> None:
    monkeypatch.setenv("SAFEPLATOON_TORCH_THREADS", raw)
    with pytest.raises(ValueError, match="SAFEPLATOON_TORCH_THREADS"), threads.limited(1):
        pass
    assert_refused(cli("simulate", "--out", "never"), "SAFEPLATOON_TORCH_THREADS", "positive integer")
