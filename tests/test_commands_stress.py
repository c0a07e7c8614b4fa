"""``safeplatoon stress``: same episodes for every controller, the per-environment scenario, the
replicated simulator, the CLI and its refusals, the ``--drivers`` preset with its predictor lookup,
``--cav-barrier``. (Its statistics: ``tests/test_evaluation_statistics.py``; the verdicts of
"Under uncertainty": ``tests/test_evaluation_uncertainty.py``.)"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import torch

from cli_helpers import assert_refused, safeplatoon, safeplatoon_inprocess
from safeplatoon.config import STRESS_MAX_EPISODES, ConfigError, build_config
from safeplatoon.conformal.predictor import default_predictor_path
from safeplatoon.evaluation.controllers import make_controller
from safeplatoon.evaluation.statistics import wilson_interval
from safeplatoon.evaluation.stress import stress_test
from safeplatoon.evaluation.stress_draws import (
    KIND_ACCEL,
    KIND_BRAKE,
    StressDraws,
    StressScenario,
    draw_episodes,
)
from safeplatoon.loop.controllers import CarFollowingController
from safeplatoon.loop.rollout import run
from safeplatoon.methods import M5, REGISTRY, get_method
from safeplatoon.platoon.scenarios import make_scenario
from safeplatoon.platoon.simulator import PlatoonSimulator
from safeplatoon.presets import population_predictor_path, with_drivers


# --------------------------------------------------------------------------- scenario
def _cfg(**over: object) -> object:
    return build_config({"platoon": {"steps": 120}, **over})


def test_stress_scenario_matches_the_paper_scenarios() -> None:
    """Per-environment kind and vehicle: all-brake / all-accel batches give exactly the runs of
    scenario 1 (head brakes) and scenario 2 (HDV 5) with the same per-env parameters."""
    cfg = _cfg()
    pc = cfg.platoon
    N = 6
    mag = torch.linspace(1.0, 4.0, N, dtype=torch.float64)
    dur = torch.linspace(1.0, 3.0, N, dtype=torch.float64)
    onset = torch.linspace(0.5, 2.0, N, dtype=torch.float64)
    m1 = CarFollowingController(pc)
    for name, kind, veh in (("brake", KIND_BRAKE, 0), ("brake", KIND_BRAKE, 1), ("hdv-accel", KIND_ACCEL, 5)):
        ep = StressDraws(torch.full((N,), kind), torch.full((N,), veh), mag, dur, onset)
        got = run(cfg, m1, batch_size=N, scenario=StressScenario(cfg, ep), record=True)
        scfg = cfg.scenario.model_copy(update={"name": name, "vehicle": veh})
        ref_s = make_scenario(scfg, pc, N, magnitude=mag, duration=dur, start=onset)
        ref = run(cfg, m1, batch_size=N, scenario=ref_s, record=True)
        assert got.trajectory is not None and ref.trajectory is not None
        assert torch.equal(got.trajectory.v, ref.trajectory.v), (name, veh)


def test_draws_are_in_range_reproducible_and_mixed() -> None:
    cfg = _cfg(stress={"scenario": "mixed"})
    a, b = draw_episodes(cfg, 4000, 3), draw_episodes(cfg, 4000, 3)
    assert all(torch.equal(x, y) for x, y in zip(vars(a).values(), vars(b).values(), strict=True))
    head = draw_episodes(cfg, 10, 3)
    assert torch.equal(head.magnitude, a.magnitude[:10])  # episode i depends on (seed, i) only
    sc = cfg.stress
    br = a.kind == KIND_BRAKE
    assert 0.45 < float(br.double().mean()) < 0.55
    assert set(a.vehicle[br].tolist()) == set(sc.brake_vehicles)
    assert set(a.vehicle[~br].tolist()) == {3, 5, 6, 7}  # every HDV behind the first CAV (2)
    lo, hi = sc.accel_magnitude
    assert float(a.magnitude[~br].min()) >= lo and float(a.magnitude[~br].max()) <= hi
    lo, hi = sc.onset
    assert float(a.onset.min()) >= lo and float(a.onset.max()) <= hi


def test_accel_vehicles_default_is_every_hdv_behind_the_first_cav() -> None:
    cfg = _cfg(stress={"scenario": "hdv-accel"})
    ep = draw_episodes(cfg, 2000, 0)
    assert set(ep.vehicle.tolist()) == {3, 5, 6, 7}
    assert bool((ep.kind == KIND_ACCEL).all())


# --------------------------------------------------------------------------- replicas
@pytest.mark.parametrize("population", ["noisy", "heterogeneous", "mixed"])
def test_replicated_batch_repeats_one_run_exactly(population: str) -> None:
    """replicas = 3 of N episodes: every block is bit-for-bit the run of N episodes alone
    (drivers, HDV noise and V2V draws made for one block and repeated)."""
    cfg = with_drivers(build_config({"platoon": {"steps": 80}, "v2v": {"noise_std_s": 0.2, "loss_prob": 0.1},
                                     "scenario": {"name": "hdv-accel"}}), population, predictor=False)
    m1 = CarFollowingController(cfg.platoon)
    N = 4
    one = run(cfg, m1, batch_size=N, seed=9, record=True)
    three = run(cfg, m1, batch_size=3 * N, seed=9, replicas=3, record=True)
    assert one.trajectory is not None and three.trajectory is not None
    for c in range(3):
        assert torch.equal(three.trajectory.v[:, c * N:(c + 1) * N], one.trajectory.v)
        assert torch.equal(three.trajectory.obs_s[:, c * N:(c + 1) * N], one.trajectory.obs_s)
    sim = PlatoonSimulator(cfg.platoon, 2 * N, seed=1, drivers=cfg.drivers, replicas=2)
    if cfg.drivers.drawn:
        for k, t in sim.params.values.items():
            assert torch.equal(t[:N], t[N:]), k
    with pytest.raises(ValueError):
        PlatoonSimulator(cfg.platoon, 5, replicas=2)


# --------------------------------------------------------------------------- stress_test
def test_a_controller_compared_with_itself_gives_identical_rows() -> None:
    cfg = with_drivers(build_config({"stress": {"episodes": 30, "steps": 120}}), "noisy")
    ctrls = {"m4": make_controller(get_method("m4"), cfg), "m4-again": make_controller(get_method("m4"), cfg),
             "m1": CarFollowingController(cfg.platoon)}
    res = stress_test(cfg, ctrls, seed=4, progress=False)
    a, b = res.results["m4"], res.results["m4-again"]
    for f in ("collision", "violation", "relaxed_steps", "min_h", "min_spacing", "avg_time_headway", "aave"):
        assert torch.equal(getattr(a, f), getattr(b, f)), f
    assert not torch.equal(a.min_h, res.results["m1"].min_h)  # and another controller differs
    # violation: h < -1e-9 somewhere at or behind the first CAV; a collision implies one
    assert bool((a.violation == (a.min_h < -1e-9)).all())
    assert bool((a.violation | ~a.collision).all())


def test_stress_summary_rates_match_the_rows() -> None:
    cfg = build_config({"stress": {"episodes": 40, "steps": 100, "scenario": "hdv-accel",
                                   "accel_magnitude": (3.0, 4.0), "accel_duration": (4.0, 6.0)}})
    res = stress_test(cfg, {"m1": CarFollowingController(cfg.platoon)}, seed=0, progress=False)
    s = res.to_json(cfg.stress, 0)["m1"]
    r = res.results["m1"]
    assert s["episodes"] == 40
    assert s["collision_rate"] == pytest.approx(float(r.collision.double().mean()))
    assert s["collision_ci"] == pytest.approx(list(wilson_interval(int(r.collision.sum()), 40)))
    assert s["collision_rate"] > 0  # HDVs accelerating at 3-4 m/s^2 for 4-6 s: M1 collides
    assert "threshold_C" not in s and "coverage" not in s


def test_stress_fuel_rate_mean_interval_and_rows() -> None:
    from safeplatoon.evaluation.stress_results import CSV_COLUMNS
    from safeplatoon.loop.metrics import FUEL_IDLE

    cfg = build_config({"stress": {"episodes": 20, "steps": 80, "scenario": "brake"}})
    res = stress_test(cfg, {"m1": CarFollowingController(cfg.platoon)}, seed=1, progress=False)
    s = res.to_json(cfg.stress, 1)["m1"]
    r = res.results["m1"]
    assert r.fuel_rate is not None and r.fuel_rate.shape == (20,)
    assert s["fuel_rate"] == pytest.approx(float(r.fuel_rate.mean()), rel=1e-12)
    lo, hi = s["fuel_rate_ci"]
    assert lo <= s["fuel_rate"] <= hi and lo < hi  # episodes brake differently: a spread
    assert bool((r.fuel_rate > FUEL_IDLE).all())  # moving vehicles burn more than idling
    col = CSV_COLUMNS.index("fuel_rate")
    assert [float(row[col]) for row in res.rows()] == pytest.approx(r.fuel_rate.tolist(), abs=1e-6)


# --------------------------------------------------------------------------- the CLI
@pytest.mark.slow
def test_stress_cli_as_a_user_runs_it(tmp_path: Path) -> None:
    out = tmp_path / "s"
    res = safeplatoon("stress", "--controllers", "m1,m5,m5-no-econ", "--drivers", "noisy", "--episodes", "12",
                      "--scenario", "brake", "--seed", "3", "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert "collisions" in res.stdout
    data = json.loads((out / "stress.json").read_text())
    assert list(data) == ["m1", "m5", "m5-no-econ"]
    for name, s in data.items():
        assert s["episodes"] == 12
        for key in ("collision", "violation", "relaxed"):  # a count out of 12 and its Wilson interval
            k = s[f"{key}_rate"] * 12
            assert k == pytest.approx(round(k), abs=1e-9)
            assert s[f"{key}_ci"] == pytest.approx(list(wilson_interval(round(k), 12)), abs=1e-12)
        for key in ("avg_time_headway", "aave"):
            lo, hi = s[f"{key}_ci"]
            assert lo <= s[key] <= hi
        assert ("threshold_C" in s) == (name == "m5") and ("coverage" in s) == (name == "m5")
    k_cov = data["m5"]["coverage"] * data["m5"]["coverage_n"]  # a count of covered steps
    assert data["m5"]["coverage_n"] > 0 and k_cov == pytest.approx(round(k_cov), abs=1e-6)
    assert data["m5"]["threshold_C"] > 0
    rows = list(csv.DictReader((out / "stress.csv").open()))
    assert len(rows) == 3 * 12 and {r["scenario"] for r in rows} == {"brake"}
    for i in range(12):  # the same episode under every controller
        ep = [r for r in rows if int(r["episode"]) == i]
        assert len({(r["vehicle"], r["magnitude"], r["duration"], r["onset"]) for r in ep}) == 1
    meta = json.loads((out / "run.json").read_text())
    assert meta["population"] == "noisy" and meta["predictor_file"].endswith("noisy.pt")
    assert (out / "stress.png").stat().st_size > 1000


@pytest.mark.parametrize(
    ("args", "needles"),
    [
        (["--drivers", "robots"], ["--drivers"]),
        (["--episodes", "0"], ["stress.episodes"]),
        (["--episodes", str(STRESS_MAX_EPISODES + 1)], ["stress.episodes", str(STRESS_MAX_EPISODES)]),
        (["--controllers", "m1,m9"], ["controllers"]),
        (["--scenario", "sine"], ["--scenario"]),
        (["--predictor", "/nonexistent/p.pt"], ["predictor"]),
    ],
)
def test_stress_refuses_bad_input_before_any_work(
    tmp_path: Path, args: list[str], needles: list[str]
) -> None:
    out = tmp_path / "o"
    base = {"--controllers": "m1", "--episodes": "5"}
    flags: list[str] = []
    for k, v in base.items():
        if k not in args:
            flags += [k, v]
    res = safeplatoon_inprocess("stress", *flags, *args, "--out", str(out))
    assert_refused(res, *needles)
    assert not out.exists()


@pytest.mark.parametrize(
    ("cfg_text", "needle"),
    [
        ("drivers:\n  noise_std: -0.1\n", "drivers.noise_std"),
        ("v2v:\n  delay_steps: 51\n", "v2v.delay_steps"),
        ("v2v:\n  loss_prob: 1.0\n", "v2v.loss_prob"),
        ("v2v:\n  noise_std_v: -1\n", "v2v.noise_std_v"),
        ("stress:\n  onset: [3, 1]\n", "stress.onset"),
        ("stress:\n  accel_vehicles: [2]\n", "stress.accel_vehicles"),
        ("stress:\n  brake_vehicles: [9]\n", "stress.brake_vehicles"),
        ("stress:\n  accel_magnitude: [0, 1]\n", "stress.accel_magnitude"),
        ("platoon:\n  hdv_noise_std: 0.2\n", "platoon.hdv_noise_std"),  # with --drivers noisy
    ],
)
def test_stress_refuses_bad_config_in_one_line(tmp_path: Path, cfg_text: str, needle: str) -> None:
    f = tmp_path / "c.yaml"
    f.write_text(cfg_text)
    out = tmp_path / "o"
    res = safeplatoon_inprocess("stress", "--controllers", "m1", "--drivers", "noisy", "--episodes", "3",
                                "--config", str(f), "--out", str(out))
    assert_refused(res, needle)
    assert not out.exists()


# --------------------------------------------------------------------------- presets
def test_drivers_preset_and_predictor_lookup(tmp_path: Path) -> None:
    base = build_config({})
    paper = with_drivers(base, "paper")
    assert paper.drivers.population == "paper" and paper.mappo.predictor_file is None  # default.pt
    assert population_predictor_path("paper") == default_predictor_path()
    for pop, fname in (("noisy", "noisy.pt"), ("heterogeneous", "heterogeneous.pt"),
                       ("mixed", "heterogeneous.pt"), ("holdout", "heterogeneous.pt")):
        cfg = with_drivers(base, pop)
        assert cfg.drivers.population == pop
        assert population_predictor_path(pop).name == fname
        assert cfg.mappo.predictor_file == str(population_predictor_path(pop))
        assert Path(cfg.mappo.predictor_file).is_file()  # shipped
    given_file = build_config({"mappo": {"predictor_file": "/x/y.pt"}})
    assert with_drivers(given_file, "noisy").mappo.predictor_file == "/x/y.pt"  # an explicit file wins
    with pytest.raises(ConfigError, match=r"drivers\.population"):
        with_drivers(base, "robots")
    with pytest.raises(ConfigError, match=r"platoon\.hdv_noise_std"):
        with_drivers(build_config({"platoon": {"hdv_noise_std": 0.1}}), "noisy")
    # M5 under --drivers noisy runs the noisy predictor's bound
    m5 = make_controller(get_method("m5"), with_drivers(base, "noisy"))
    assert m5.head.predictor_info["file"] == "noisy.pt"


def test_ablation_is_registered() -> None:
    v = REGISTRY["m5-no-econ"]
    assert v == M5.variant("m5-no-econ", name=v.name, safety="coop")
    assert (v.policy, v.layer, v.benchmark, v.trainable) == ("m5", "coop", False, False)


def test_simulate_with_drivers_flag(tmp_path: Path) -> None:
    outs = {}
    for pop in ("paper", "heterogeneous"):
        out = tmp_path / pop
        res = safeplatoon_inprocess("simulate", "--scenario", "brake", "--steps", "100", "--drivers", pop,
                                    "--out", str(out))
        assert res.returncode == 0, res.stderr
        outs[pop] = json.loads((out / "metrics.json").read_text())
    assert outs["paper"]["min_h"] != outs["heterogeneous"]["min_h"]
    res = safeplatoon_inprocess("simulate", "--drivers", "robots", "--out", str(tmp_path / "x"))
    assert_refused(res, "--drivers")
    assert not (tmp_path / "x").exists()


# --------------------------------------------------------------------------- shipped predictors
@pytest.mark.parametrize("population", ["noisy", "heterogeneous"])
def test_shipped_population_predictor_covers_fresh_m5_rollouts(population: str) -> None:
    """The predictor shipped for a population, on fresh rollouts of the shipped M5 behind its
    layer (the behaviour it is deployed with; seed 2024, never a calibration seed): coverage within
    the binomial tolerance around 1 - eps, on both sides: at the step level (tests/test_conformal.py)
    or, the larger, at the rollout level (steps of one rollout share its drawn drivers)."""
    from safeplatoon.conformal import load_predictor
    from safeplatoon.evaluation.uncertainty import coverage_tolerance, deployed_coverage

    cfg = with_drivers(build_config({}), population)
    pred = load_predictor(cfg.mappo.predictor_file, cfg.platoon)
    assert pred.provenance["controller"] == "m5"  # fitted on M5's own rollouts (README)
    assert pred.provenance["config"]["drivers"]["population"] == population
    E, T = 40, 250
    rep = deployed_coverage(cfg, make_controller(get_method("m5"), cfg), pred, envs=E, steps=T, seed=2024)
    n_cal = pred.cal_scores.numel()
    tol = coverage_tolerance(pred.eps, rep["n"], n_cal, len(cfg.platoon.cavs), rollout_sd=rep["rollout_sd"],
                             rollouts=E, cal_rollouts=pred.provenance["rollouts"]["cal"])
    assert tol < 0.025  # a test that can fail (half the bound covers far less, see README)
    assert rep["n"] == E * T * 2 and rep["collided_rollouts"] == 0
    assert 1 - pred.eps - tol <= rep["coverage"] <= 1 - pred.eps + 1 / (n_cal + 1) + tol, (rep, tol)


@pytest.mark.slow
def test_stress_cav_barrier_runs_the_braking_variants(tmp_path: Path) -> None:
    """``stress --cav-barrier braking``: m5 runs as its registered variant (the result's key)."""
    out = tmp_path / "s"
    res = safeplatoon("stress", "--controllers", "m1,m5", "--episodes", "2", "--cav-barrier", "braking",
                      "--out", str(out))
    assert res.returncode == 0, res.stderr
    summary = json.loads((out / "stress.json").read_text())
    assert set(summary) == {"m1", "m5-braking"}
    bad = safeplatoon("stress", "--controllers", "m5,m5-braking", "--episodes", "2", "--cav-barrier",
                      "braking", "--out", str(tmp_path / "t"))
    assert bad.returncode == 2 and "field 'controllers'" in bad.stderr and not (tmp_path / "t").exists()


def test_stress_escape_tau_flag_and_its_refusals(tmp_path: Path) -> None:
    """``--escape-tau`` sets ``safety.escape_tau`` for the controllers with the jerk barrier (two
    brake episodes, no collision, no relaxed step); refused in one line, with nothing written,
    where no controller has that barrier, above ``platoon.tau`` and at or below 0."""
    out = tmp_path / "s"
    res = safeplatoon_inprocess("stress", "--scenario", "brake", "--controllers", "m5", "--cav-barrier",
                                "jerk", "--episodes", "2", "--escape-tau", "0.05", "--out", str(out))
    assert res.returncode == 0, res.stderr
    got = json.loads((out / "stress.json").read_text())["m5-jerk"]
    assert (got["episodes"], got["collision_rate"], got["relaxed_rate"]) == (2, 0.0, 0.0)
    for args, needle in (
        (("--controllers", "m5"), "field 'safety.escape_tau': only the jerk barrier reads it"),
        (("--controllers", "m1,m5-braking"), "(barriers: braking)"),
        (("--controllers", "m5-jerk", "--escape-tau", "0.31"),
         "allowed: null or 0 < escape_tau <= platoon.tau"),
        (("--controllers", "m5-jerk", "--escape-tau", "0"), "'--escape-tau'"),
    ):
        extra = () if "--escape-tau" in args else ("--escape-tau", "0.05")
        bad = tmp_path / "bad"
        res = safeplatoon_inprocess("stress", "--episodes", "2", *args, *extra, "--out", str(bad))
        assert_refused(res, needle)
        assert not bad.exists()
