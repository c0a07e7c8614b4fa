"""The simulator against an independent recording: DeeP-LCC's all-HDV braking run.

``tests/data/deeplcc-brake`` (copied from ../shared/data, MIT licence, see its README) holds a
platoon of a braking head vehicle and eight OVM HDVs with heterogeneous parameters, dt = 0.05,
bounds [-5, 2] and an emergency-braking rule, recorded *with* uniform acceleration noise of
half-width 0.1. A noise-free re-simulation that replays the head velocity must agree within
about 0.07 m/s in velocity and a few centimetres in minimum spacing (the recording's README).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import torch

from safeplatoon.config import HDVParams, PlatoonConfig, ScenarioConfig
from safeplatoon.platoon.scenarios import make_scenario
from safeplatoon.platoon.simulator import PlatoonSimulator

DATA = Path(__file__).parent / "data" / "deeplcc-brake"


def _load() -> tuple[dict, np.ndarray, np.ndarray]:
    meta = json.loads((DATA / "meta.json").read_text())
    rows = list(csv.DictReader((DATA / "trajectory.csv").open()))
    steps = meta["steps"]
    nveh = max(int(r["vehicle"]) for r in rows) + 1
    x = np.zeros((steps, nveh))
    v = np.zeros((steps, nveh))
    for r in rows:
        k = round(float(r["t"]) / meta["dt"])
        x[k, int(r["vehicle"])] = float(r["position"])
        v[k, int(r["vehicle"])] = float(r["velocity"])
    return meta, x, v


def test_reproduces_deeplcc_braking_recording() -> None:
    meta, x, v_rec = _load()
    hp = meta["hdv_parameters"]
    n = v_rec.shape[1] - 1
    lo, hi = meta["hdv_acceleration_bounds"]
    params = {
        i: HDVParams(
            model="ovm",
            alpha=hp["alpha"][i - 1],
            beta=hp["beta"][i - 1],
            s_st=hp["s_st"][0],
            s_go=hp["s_go"][i - 1],
            v_max=hp["v_max"][0],
            a_lo=lo,
            a_hi=hi,
            emergency_braking=True,
        )
        for i in range(1, n + 1)
    }
    pc = PlatoonConfig(
        n=n,
        cavs=[],
        dt=meta["dt"],
        steps=meta["steps"] - 1,
        hdv_model="ovm",
        hdv_params=params,
        v_star=meta["v_star"],
    )
    scen = make_scenario(ScenarioConfig(name="replay", trace=str(DATA / "trajectory.csv")), pc, 1)
    sim = PlatoonSimulator(pc, 1)
    s0 = torch.tensor(x[0, :-1] - x[0, 1:])[None]
    v0 = torch.tensor(v_rec[0])[None]
    sim.state.s, sim.state.v = s0.clone(), v0.clone()
    vs, ss = [v0[0].numpy()], [s0[0].numpy()]
    for _ in range(pc.steps):
        st = sim.step(torch.zeros(1, 0, dtype=torch.float64), scen)
        vs.append(st.v[0].numpy().copy())
        ss.append(st.s[0].numpy().copy())
    v_sim, s_sim = np.array(vs), np.array(ss)
    s_rec = x[:, :-1] - x[:, 1:]
    # the head is replayed exactly
    np.testing.assert_allclose(v_sim[:, 0], v_rec[:, 0], atol=1e-9)
    dv = np.abs(v_sim[:, 1:] - v_rec[:, 1:]).max()
    print(f"max |dv| = {dv:.4f} m/s")
    assert dv < 0.07, f"velocity deviates by {dv:.4f} m/s"
    dmin = np.abs(s_sim.min(axis=0) - s_rec.min(axis=0)).max()
    print(f"max |d min s| = {dmin:.4f} m")
    assert dmin < 0.05, f"minimum spacing deviates by {dmin:.4f} m"
    # the braking is severe enough to matter: the slowest follower drops well below v*
    assert v_rec[:, 1:].min() < 5.0
