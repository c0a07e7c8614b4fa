"""The one figure module: positions of the animation, its input checks, and that no other module
imports matplotlib."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from safeplatoon import plotting

SRC = Path(plotting.__file__).parent


@settings(max_examples=30, deadline=None)
@given(
    st.lists(st.floats(-30, 60, allow_nan=False), min_size=1, max_size=9),
    st.floats(0.5, 10.0),
)
def test_platoon_positions_match_the_bumper_to_bumper_sum(s: list[float], length: float) -> None:
    x = plotting.platoon_positions(np.array(s), length)
    assert x[0] == 0.0
    for i in range(1, len(s) + 1):
        # the rear bumper of i-1 is at x_{i-1} - l; vehicle i's front is s_i behind it
        assert x[i] == pytest.approx(x[i - 1] - length - s[i - 1], abs=1e-9)


def test_frame_stride() -> None:
    assert plotting.frame_stride(1000) == 10
    assert plotting.frame_stride(1001) == 11
    assert plotting.frame_stride(50) == 1
    with pytest.raises(ValueError, match="max_frames"):
        plotting.frame_stride(10, 0)


def test_animate_platoon_refuses_mismatched_input(tmp_path: Path) -> None:
    t = np.arange(5) * 0.1
    x = plotting.platoon_positions(np.full((5, 3), 10.0))
    with pytest.raises(ValueError, match="kinds"):
        plotting.animate_platoon(t, x, ["head", "hdv"], tmp_path / "a.gif")
    with pytest.raises(ValueError, match="lane labels"):
        plotting.animate_platoon(t, x, ["head", "hdv", "cav", "hdv"], tmp_path / "a.gif", lanes=["a", "b"])
    bad = x.copy()
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        plotting.animate_platoon(t, bad, ["head", "hdv", "cav", "hdv"], tmp_path / "a.gif")
    assert not (tmp_path / "a.gif").exists()


def test_collision_is_outlined_in_its_own_lane_only(tmp_path: Path) -> None:
    """Two lanes; in the second, vehicle 2's spacing is negative from step 3 on."""
    T = 6
    s = np.full((T, 2, 3), 12.0)
    s[3:, 1, 1] = -2.0
    path = plotting.animate_platoon(
        np.arange(T) * 0.1, plotting.platoon_positions(s), ["head", "hdv", "cav", "hdv"], tmp_path / "a.gif",
        lanes=["ok", "crash"],
    )
    with Image.open(path) as im:
        assert im.n_frames == T
        frames = []
        for k in range(T):
            im.seek(k)
            frames.append(np.asarray(im.convert("RGB"), dtype=np.int32))
    red = [(f[..., 0] > 200) & (f[..., 1] < 60) & (f[..., 2] < 60) for f in frames]
    extra = red[4] & ~red[0]  # red pixels that the legend does not account for
    rows = np.nonzero(extra.any(axis=1))[0]
    assert rows.size > 0
    h = frames[0].shape[0]
    assert rows.min() > h / 2  # lane "crash" is the lower one
    assert not (red[2] & ~red[0]).any()  # before the collision: nothing outlined


def test_matplotlib_is_imported_in_the_plotting_module_only() -> None:
    pat = re.compile(r"^\s*(import matplotlib|from matplotlib)", re.M)
    users = sorted(str(p.relative_to(SRC)) for p in SRC.rglob("*.py") if pat.search(p.read_text()))
    assert users == ["plotting.py"]
    assert sum(p.read_text().count('matplotlib.use("Agg")') for p in SRC.rglob("*.py")) == 1
