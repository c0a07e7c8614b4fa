"""Tests of commands/train.py: what ``train`` refuses before any work."""

from __future__ import annotations

from pathlib import Path

import pytest

from cli_helpers import safeplatoon_inprocess as cli


@pytest.mark.parametrize("barrier", ["informed", "jerk"])
@pytest.mark.parametrize("method", ["m4", "m5"])
def test_a_barrier_without_a_trained_variant_is_refused(tmp_path: Path, method: str, barrier: str) -> None:
    """``--cav-barrier informed|jerk`` resolves m4/m5 to a variant that runs their own policy:
    nothing to train (its checkpoint could not be loaded as that variant), one line, exit 2, no
    output folder."""
    out = tmp_path / "run"
    res = cli("train", "--method", method, "--cav-barrier", barrier, "--episodes", "1", "--out", str(out))
    assert res.returncode == 2
    want = (f"safeplatoon: error: field 'safety.cav_barrier': {method}-{barrier} runs {method}'s "
            f"policy behind the {barrier} barrier; no policy is trained with it; allowed for {method}: "
            "braking, paper\n")
    assert res.stderr == want
    assert not out.exists()
