"""Closed-loop checks of the safety layer: paper scenario 2 (irrational HDV 5) and the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from safeplatoon.cli import main
from safeplatoon.config import Config, build_config
from safeplatoon.loop.controllers import CarFollowingController
from safeplatoon.loop.prediction import OraclePredictor, Prediction
from safeplatoon.loop.view import CAVView, Layout, make_view
from safeplatoon.platoon.scenarios import make_scenario
from safeplatoon.platoon.simulator import PlatoonSimulator
from safeplatoon.safety import CBFLayer, SafeController, SafetyConfig, e_con


def _scenario2(mode: str, printed_sign: bool = False) -> dict[str, float | bool | int]:
    """Paper scenario 2 (HDV 5 at +2.5 m/s^2 from t = 1 s for 4.5 s), M1 CAVs behind the layer,
    oracle HDV predictions and the other CAVs' nominal actions shared (exact for M1 CAVs whose
    layer does not intervene), gamma = 1, b = 100, whole-platoon range, 1000 steps."""
    cfg: Config = build_config({"scenario": {"name": "hdv-accel"},
                                "safety": {"mode": mode, "printed_sign": printed_sign}})
    pc = cfg.platoon
    sim = PlatoonSimulator(pc, 1)
    scen = make_scenario(cfg.scenario, pc, 1, generator=sim.generator)
    lay = Layout.from_config(pc)
    ctrl = CarFollowingController(pc)
    if mode != "none":
        layer = CBFLayer(pc, cfg.safety, debug=True)
        ctrl = SafeController(ctrl, layer, OraclePredictor(sim, scen), share_nominal=True)
    ctrl.reset(1)
    min_h5 = min_s = float("inf")
    for _ in range(pc.steps + 1):
        st = sim.state
        min_h5 = min(min_h5, float(st.s[0, 4] - pc.tau * st.v[0, 5]))
        min_s = min(min_s, float(st.s[0, 1:].min()))  # vehicles at or behind the first CAV (2)
        if st.k == pc.steps:
            break
        sim.step(ctrl.act(make_view(lay, st, pc.dt)), scen)
    stats = ctrl.stats()
    return {"min_h5": min_h5, "collision": min_s <= 0.0,
            "relaxed": int(stats["relaxed_steps"].sum()) if stats else 0,
            "failures": int(stats["qp_failures"].sum()) if stats else 0}


@pytest.fixture(scope="module")
def scenario2() -> dict[str, dict[str, float | bool | int]]:
    runs = {m: _scenario2(m) for m in ("none", "noncoop", "coop")}
    runs["coop-printed"] = _scenario2("coop", printed_sign=True)
    return runs


def test_scenario2_cooperative_beats_noncooperative(scenario2: dict) -> None:
    """The irrational HDV's minimum h under the cooperative layer is at least its minimum under
    the non-cooperative one (CAVs 2 and 4 both accelerate to open the gap ahead of HDV 5)."""
    assert scenario2["coop"]["min_h5"] >= scenario2["noncoop"]["min_h5"]
    assert all(r["failures"] == 0 for r in scenario2.values())


def test_scenario2_expected_collisions(scenario2: dict) -> None:
    """SPEC 6 expected behaviour: no layer and the non-cooperative layer collide, the
    cooperative one does not (measured: min h_5 = -22.6, -7.7, +1.43)."""
    assert scenario2["none"]["collision"] and scenario2["noncoop"]["collision"]
    assert not scenario2["coop"]["collision"]
    assert scenario2["coop"]["min_h5"] > 0.0
    assert scenario2["coop"]["relaxed"] == 0


def test_scenario2_printed_sign_is_worse(scenario2: dict) -> None:
    """With the paper's printed ``- tau k u_j`` the cooperative layer brakes the CAVs ahead of HDV 5
    instead of pulling them away: its min h is lower than with the corrected sign (and than with
    no layer at all)."""
    printed = scenario2["coop-printed"]
    assert printed["min_h5"] < scenario2["coop"]["min_h5"]
    assert printed["min_h5"] < scenario2["none"]["min_h5"]
    assert printed["collision"]


def test_layer_applies_the_one_e_con() -> None:
    """E_con has one definition (conformal re-exports it), and the margin the coop-cp layer applies
    by default (its cached C-independent factor) is that function's value, to the last bit."""
    from safeplatoon.conformal import threshold
    from safeplatoon.safety import cbf

    assert threshold.e_con is cbf.e_con is e_con
    pc = build_config({}).platoon
    layer = CBFLayer(pc, SafetyConfig(mode="coop-cp"))
    c1, g = layer.linear_form()
    gen = torch.Generator().manual_seed(0)
    B, W = 6, layer.layout.W
    s = 2.0 + 10.0 * torch.rand(B, 2, W, generator=gen, dtype=torch.float64)
    v = 5.0 + 10.0 * torch.rand(B, 2, W, generator=gen, dtype=torch.float64)
    view = CAVView(layer.layout, s, v, v + 3.0 * torch.rand(B, 2, W, generator=gen, dtype=torch.float64),
                   torch.zeros(B, 2, W, dtype=torch.float64), 0, pc.dt)
    pred = Prediction(torch.zeros(B, 2, W, dtype=torch.float64),
                      torch.rand(B, 2, generator=gen, dtype=torch.float64))
    u = torch.zeros(B, 2, dtype=torch.float64)
    default = layer(u, view, pred)
    given = layer(u, view, pred, e_con(pred.bound, c1, g))
    assert torch.equal(default.w, given.w) and torch.equal(default.slack, given.slack)
    assert bool((default.slack > 0).any())  # the margin is active somewhere


# --------------------------------------------------------------------------- CLI
def _cli(argv: list[str]) -> int:
    try:
        main(argv)
    except SystemExit as e:
        return int(e.code or 0)
    return 0


def test_cli_simulate_with_safety_writes_metrics(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "run"
    assert _cli(["simulate", "--controller", "m1", "--safety", "coop", "--scenario", "hdv-accel",
                 "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["safety"] == "coop"
    assert metrics["relaxed_steps"] == 0
    assert metrics["interventions"] > 0
    assert metrics["qp_failures"] == 0
    assert metrics["collision"] is False


def test_cli_coop_cp_says_bound_is_zero(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert _cli(["simulate", "--safety", "coop-cp", "--steps", "20", "--out", str(tmp_path / "cp")]) == 0
    assert "bound C = 0" in capsys.readouterr().out
    assert json.loads((tmp_path / "cp" / "metrics.json").read_text())["safety"] == "coop-cp"


def test_cli_bad_safety_value_exits_2_with_one_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert _cli(["simulate", "--safety", "fancy", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--safety" in err and "coop-cp" in err
    assert not (tmp_path / "x").exists()


def test_cli_refused_layout_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert _cli(["simulate", "--safety", "coop", "--cavs", "1,2,3", "--out", str(tmp_path / "y")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "safety.k" in err and "[1, 2, 3]" in err
    assert not (tmp_path / "y").exists()


def test_cli_refuses_a_second_layer_on_m3_to_m5(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert _cli(["simulate", "--controller", "m4", "--safety", "coop", "--out", str(tmp_path / "z")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "own coop layer" in err
