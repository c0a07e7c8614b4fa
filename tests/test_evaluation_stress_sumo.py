"""``safeplatoon stress --backend sumo``: the coverage scored
from a recorded trajectory (against the native per-step probe), one environment's row of the
stress scenario, the refusals before any work, and, with libsumo, the same episodes for every
controller, agreement with the native semi-implicit IDM run and the CLI's files."""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import pytest
import torch

from cli_helpers import assert_refused, safeplatoon_inprocess
from safeplatoon.backends import dispatch
from safeplatoon.backends import sumo as sb
from safeplatoon.config import build_config
from safeplatoon.conformal.coverage import CoverageProbe, conformal_predictor_of, trajectory_coverage
from safeplatoon.evaluation.controllers import make_controller
from safeplatoon.evaluation.stress import stress_test
from safeplatoon.evaluation.stress_draws import KIND_ACCEL, KIND_BRAKE, StressScenario, draw_episodes
from safeplatoon.evaluation.sumo_drivers import SumoEvalConfig, setting_config
from safeplatoon.loop.controllers import CarFollowingController
from safeplatoon.loop.rollout import run
from safeplatoon.loop.view import Layout
from safeplatoon.methods import get_method
from safeplatoon.presets import with_drivers

FIELDS = ("collision", "violation", "relaxed_steps", "min_h", "min_spacing", "avg_time_headway", "aave",
          "covered", "scored")


def _no_work(monkeypatch: pytest.MonkeyPatch) -> None:
    """Any simulation (either backend) fails the test: a refusal must come before any work."""

    def boom(*a: object, **k: object) -> None:
        raise AssertionError("simulated before refusing")

    monkeypatch.setattr(sb, "run", boom)
    monkeypatch.setattr(dispatch, "run", boom)


# ----------------------------------------------------------------------------- everywhere
@pytest.mark.parametrize("v2v", [{}, {"delay_steps": 2, "loss_prob": 0.2}])
def test_trajectory_coverage_equals_the_per_step_probe(v2v: dict) -> None:
    """Scored after the run from the recording (true state, or the observed one where the V2V
    filter acted) = the probe's scores during the run, exactly; the bound covers some steps and
    misses others, so the equality is not between two trivial counts."""
    cfg = with_drivers(build_config({"platoon": {"steps": 100}, "v2v": v2v}), "noisy")
    ctrl = make_controller(get_method("m5"), cfg)
    pred = conformal_predictor_of(ctrl)
    assert pred is not None
    layout = Layout.from_config(cfg.platoon)
    probe = CoverageProbe(ctrl, pred, layout)
    res = run(cfg, probe, batch_size=5, seed=3, record=True, observer=probe.observe)
    assert res.trajectory is not None
    got = trajectory_coverage(res.trajectory, pred, layout)
    assert torch.equal(got.covered, probe.covered) and torch.equal(got.scored, probe.scored)
    assert torch.equal(got.bound_sum, probe.bound_sum)
    m = len(cfg.platoon.cavs)
    assert bool((probe.scored == 100 * m).all())  # no collision: every step scored
    assert 0 < int(probe.covered.sum()) < int(probe.scored.sum())
    # steps_run: only the steps an environment simulated are scored (later ones are padding)
    steps_run = torch.tensor([0, 1, 37, 100, 250])
    cut = trajectory_coverage(res.trajectory, pred, layout, steps_run=steps_run)
    assert cut.scored.tolist() == [m * min(int(t), 100) for t in steps_run]
    assert bool((cut.covered <= got.covered).all()) and torch.equal(cut.covered[3:], got.covered[3:])


def test_stress_scenario_row_is_that_environment() -> None:
    """One environment's row (what each SUMO episode runs) commands the head and the overridden
    follower exactly as that column of the batched scenario, at every step."""
    cfg = build_config({"stress": {"scenario": "mixed", "brake_vehicles": [0, 3]}})
    eps = draw_episodes(cfg, 12, seed=5)
    kinds = {(int(k), int(v) > 0) for k, v in zip(eps.kind, eps.vehicle, strict=True)}
    assert kinds == {(KIND_BRAKE, False), (KIND_BRAKE, True), (KIND_ACCEL, True)}  # head, follower, accel
    scen = StressScenario(cfg, eps)
    pc = cfg.platoon
    g = torch.Generator().manual_seed(0)
    v = pc.v_star + torch.rand((12, pc.n + 1), generator=g, dtype=torch.float64)
    for b in range(12):
        one = sb.scenario_row(scen, b, seed=0)
        assert one.B == 1
        for k in range(0, 200, 7):
            h_all, h_one = scen.head(k, v[:, 0]), one.head(k, v[b : b + 1, 0])
            assert h_one.mode == h_all.mode and torch.equal(h_one.value, h_all.value[b : b + 1])
            veh_all, on_all, acc_all = scen.override(k, v)
            veh, on, acc = one.override(k, v[b : b + 1])
            assert int(veh) == int(veh_all[b]) and bool(on[0]) == bool(on_all[b])
            if bool(on[0]):
                assert float(acc[0]) == float(acc_all[b])


def test_stress_sumo_refused_without_the_extra(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setitem(sys.modules, "libsumo", None)  # `import libsumo` raises ImportError
    _no_work(monkeypatch)
    out = tmp_path / "out"
    res = safeplatoon_inprocess("stress", "--backend", "sumo", "--controllers", "m1", "--episodes", "2",
                                "--out", str(out))
    assert_refused(res, "field 'backend'", "pip install 'safeplatoon[sumo]'")
    assert not out.exists()


# ----------------------------------------------------------------------------- with libsumo
@pytest.mark.parametrize(("conf", "needle"), [
    ("platoon:\n  hdv_noise_std: 0.2\n", "field 'platoon.hdv_noise_std'"),  # no Gaussian noise in SUMO
    ("stress:\n  steps: 10000\n", "field 'stress.steps'"),  # 1000 s at v*: longer than the lane
])
def test_stress_sumo_config_refused_before_work(conf: str, needle: str, monkeypatch: pytest.MonkeyPatch,
                                                tmp_path: Path) -> None:
    pytest.importorskip("libsumo")
    _no_work(monkeypatch)
    path = tmp_path / "c.yaml"
    path.write_text(conf)
    out = tmp_path / "out"
    res = safeplatoon_inprocess("stress", "--backend", "sumo", "--controllers", "m1", "--episodes", "2",
                                "--config", str(path), "--out", str(out))
    assert_refused(res, needle)
    assert not out.exists()


def test_same_episodes_for_every_controller_under_sumo() -> None:
    """Krauss drivers (random imperfection, sigma 0.5): a controller compared with itself gives
    identical rows, so episode i has the same SUMO seed, drivers and disturbance under every
    controller; another controller differs; the conformal bound's coverage is scored."""
    pytest.importorskip("libsumo")
    base = build_config({"stress": {"episodes": 3, "steps": 60}, "sumo": {"hdv_model": "krauss"}})
    cfg = dispatch.with_backend(base, "sumo")
    ctrls = {"m5": make_controller(get_method("m5"), cfg), "m5-again": make_controller(get_method("m5"), cfg),
             "m1": CarFollowingController(cfg.platoon)}
    res = stress_test(cfg, ctrls, seed=4, progress=False)
    a, b = res.results["m5"], res.results["m5-again"]
    for f in FIELDS:
        assert torch.equal(getattr(a, f), getattr(b, f)), f
    assert a.scored is not None and bool((a.scored > 0).all()) and a.threshold_C is not None
    assert not torch.equal(a.aave, res.results["m1"].aave)
    assert res.results["m1"].covered is None
    # the Krauss imperfection acts: another seed gives other episodes for the same controller
    other = stress_test(cfg, {"m1": CarFollowingController(cfg.platoon)}, seed=5, progress=False)
    assert not torch.equal(other.results["m1"].aave, res.results["m1"].aave)


def test_sumo_stress_agrees_with_the_native_semi_implicit_idm() -> None:
    """Head-brake episodes with SUMO's IDM against the native simulator with the same IDM drivers,
    semi-implicit (SUMO's update): the per-episode outcomes agree to rounding, so every SUMO
    episode ran its own row of the disturbance (magnitude, duration, onset)."""
    pytest.importorskip("libsumo")
    base = build_config({"stress": {"episodes": 4, "steps": 150, "scenario": "brake", "brake_vehicles": [0],
                                    "brake_magnitude": (4.0, 6.0), "brake_duration": (3.0, 6.0)}})
    ev = SumoEvalConfig(steps=150, workers=1)
    got = {}
    for setting in ("sumo-idm", "native-idm"):
        cfg = setting_config(base, setting, ev)
        got[setting] = stress_test(cfg, {"m1": CarFollowingController(cfg.platoon)}, seed=2,
                                   progress=False).results["m1"]
    s, n = got["sumo-idm"], got["native-idm"]
    assert torch.equal(s.collision, n.collision)
    for f in ("min_h", "min_spacing", "avg_time_headway", "aave"):
        assert torch.allclose(getattr(s, f), getattr(n, f), rtol=0, atol=1e-6), f
    assert len({round(float(x), 3) for x in n.min_h}) == 4  # the four episodes differ


def test_stress_cli_sumo_writes_the_native_files(tmp_path: Path) -> None:
    """The CLI as a user runs it, both backends on the same tiny run: the same files, keys and
    CSV columns; run.json names the backend and the predictor calibrated on SUMO drivers."""
    pytest.importorskip("libsumo")
    conf = tmp_path / "tiny.yaml"
    conf.write_text("stress:\n  steps: 40\n")
    outs = {}
    for backend in ("native", "sumo"):
        out = tmp_path / backend
        res = safeplatoon_inprocess("stress", "--backend", backend, "--controllers", "m1,m5",
                                    "--episodes", "2", "--config", str(conf), "--out", str(out))
        assert res.returncode == 0, res.stderr
        outs[backend] = out
    nat, sumo = (json.loads((outs[b] / "stress.json").read_text()) for b in ("native", "sumo"))
    assert list(sumo) == list(nat) == ["m1", "m5"]
    for name in nat:
        assert list(sumo[name]) == list(nat[name]), name
        assert sumo[name]["episodes"] == 2
    k_cov = sumo["m5"]["coverage"] * sumo["m5"]["coverage_n"]  # a count of covered steps
    assert sumo["m5"]["coverage_n"] == 2 * 40 * 2 and k_cov == pytest.approx(round(k_cov), abs=1e-6)
    rows = {b: list(csv.reader((outs[b] / "stress.csv").open())) for b in outs}
    assert rows["sumo"][0] == rows["native"][0] and len(rows["sumo"]) == len(rows["native"]) == 1 + 2 * 2
    assert [r[:7] for r in rows["sumo"]] == [r[:7] for r in rows["native"]]  # the same episodes
    meta = json.loads((outs["sumo"] / "run.json").read_text())
    assert meta["backend"] == "sumo" and meta["sumo"]["hdv_model"] == "idm"
    assert meta["predictor_file"].endswith("sumo-idm.pt")
    assert json.loads((outs["native"] / "run.json").read_text())["backend"] == "native"
    assert {p.name for p in outs["sumo"].iterdir()} == {p.name for p in outs["native"].iterdir()}


@pytest.mark.slow
def test_sumo_workers_give_the_sequential_rows() -> None:
    """sumo.workers = 2 (Ray tasks, the scenario rows sent to other processes) = one process."""
    pytest.importorskip("libsumo")
    pytest.importorskip("ray")
    base = build_config({"stress": {"episodes": 3, "steps": 50}})
    res = {}
    for workers in (1, 2):
        cfg = dispatch.with_backend(base.model_copy(update={"sumo": base.sumo.model_copy(
            update={"workers": workers})}), "sumo")
        ctrls = {"m1": CarFollowingController(cfg.platoon), "m5": make_controller(get_method("m5"), cfg)}
        res[workers] = stress_test(cfg, ctrls, seed=1, progress=False)
    for name in ("m1", "m5"):
        one, two = res[1].results[name], res[2].results[name]
        for f in FIELDS:
            x, y = getattr(one, f), getattr(two, f)
            assert (x is None and y is None) or torch.equal(x, y), (name, f)
