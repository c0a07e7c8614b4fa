"""``--backend native|sumo`` as a user runs it: the commands, the one switch
(:mod:`safeplatoon.backends.dispatch`), the refusals before any work and the predictor lookup for
SUMO drivers. The runs need the optional extra (skipped without it); the refusals run everywhere.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch

from cli_helpers import assert_refused, safeplatoon, safeplatoon_inprocess
from safeplatoon.backends import dispatch
from safeplatoon.backends import sumo as sb
from safeplatoon.commands.simulate import metrics_to_json
from safeplatoon.config import ConfigError, build_config
from safeplatoon.evaluation.controllers import make_controller
from safeplatoon.evaluation.regions import safety_regions
from safeplatoon.evaluation.stacked import StackedController
from safeplatoon.loop.controllers import CarFollowingController
from safeplatoon.methods import get_method


def _no_work(monkeypatch: pytest.MonkeyPatch) -> None:
    """Any simulation (either backend) fails the test: a refusal must come before any work."""

    def boom(*a: object, **k: object) -> None:
        raise AssertionError("simulated before refusing")

    monkeypatch.setattr(sb, "run", boom)
    monkeypatch.setattr(dispatch, "run", boom)


COMMANDS = {
    "simulate": ["simulate", "--scenario", "brake", "--steps", "5"],
    "regions": ["regions", "--scenario", "brake", "--controllers", "m1", "--grid", "2", "--steps", "5"],
    "calibrate": ["calibrate", "--quick"],
}


# ----------------------------------------------------------------------------- everywhere
@pytest.mark.parametrize("cmd", COMMANDS)
def test_missing_extra_refused_before_work(cmd: str, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setitem(sys.modules, "libsumo", None)  # `import libsumo` raises ImportError
    _no_work(monkeypatch)
    out = tmp_path / "out"
    res = safeplatoon_inprocess(*COMMANDS[cmd], "--backend", "sumo", "--out", str(out))
    assert_refused(res, "field 'backend'", "pip install 'safeplatoon[sumo]'")
    assert not out.exists()


@pytest.mark.parametrize("cmd", COMMANDS)
def test_sumo_config_refused_before_work(cmd: str, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    pytest.importorskip("libsumo")
    _no_work(monkeypatch)
    conf = tmp_path / "c.yaml"
    conf.write_text("platoon:\n  hdv_noise_std: 0.2\n")  # SUMO has no Gaussian HDV noise
    out = tmp_path / "out"
    res = safeplatoon_inprocess(*COMMANDS[cmd], "--backend", "sumo", "--config", str(conf), "--out", str(out))
    assert_refused(res, "field 'platoon.hdv_noise_std'")
    assert not out.exists()


def test_backend_flag_choices_and_train_native_only(tmp_path: Path) -> None:
    res = safeplatoon_inprocess("simulate", "--backend", "carla", "--out", str(tmp_path / "o"))
    assert_refused(res, "--backend")
    conf = tmp_path / "c.yaml"
    conf.write_text("backend: sumo\n")
    res = safeplatoon_inprocess("train", "--method", "m2", "--config", str(conf),
                                "--out", str(tmp_path / "t"))
    assert_refused(res, "field 'backend'", "native")
    assert not (tmp_path / "t" / "checkpoint.pt").exists()
    with pytest.raises(ConfigError, match=r"^field 'backend': got 'x'"):
        dispatch.with_backend(build_config(), "x")
    with pytest.raises(ConfigError, match=r"^field 'backend': got 'x'"):
        build_config({"backend": "x"})


def test_native_only_options_refused_under_sumo() -> None:
    cfg = build_config({"backend": "sumo"})
    with pytest.raises(ConfigError, match=r"^field 'backend': replicas need the native backend"):
        dispatch.run_backend(cfg, CarFollowingController(cfg.platoon), replicas=2)


def test_predictor_lookup_for_sumo_drivers(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(dispatch, "check_backend", lambda cfg: None)  # no libsumo needed here
    base = build_config()
    idm = dispatch.sumo_predictor_path(base)
    assert idm is not None and idm.name == "sumo-idm.pt" and idm.parent.name == "predictors"
    krauss = base.model_copy(update={"sumo": base.sumo.model_copy(update={"hdv_model": "krauss"})})
    assert dispatch.sumo_predictor_path(krauss).name == "sumo-krauss.pt"  # type: ignore[union-attr]
    other = krauss.model_copy(update={"sumo": krauss.sumo.model_copy(update={"sigma": 0.2})})
    assert dispatch.sumo_predictor_path(other) is None  # calibrated at sigma 0.5 only
    eidm = base.model_copy(update={"sumo": base.sumo.model_copy(update={"hdv_model": "eidm"})})
    assert dispatch.sumo_predictor_path(eidm) is None
    # with_backend: only under sumo, only when the config names no predictor, only if shipped
    assert dispatch.with_backend(base, None).mappo.predictor_file is None
    got = dispatch.with_backend(base, "sumo").mappo.predictor_file
    assert got == (str(idm) if idm.is_file() else None)
    assert dispatch.with_backend(base, "sumo", predictor=False).mappo.predictor_file is None
    mine = base.model_copy(update={"mappo": base.mappo.model_copy(update={"predictor_file": "x.pt"})})
    assert dispatch.with_backend(mine, "sumo").mappo.predictor_file == "x.pt"
    assert dispatch.with_backend(other, "sumo").mappo.predictor_file is None
    fake = tmp_path / "predictors" / "sumo-idm.pt"
    fake.parent.mkdir()
    fake.write_bytes(b"")
    monkeypatch.setattr(dispatch, "sumo_predictor_path", lambda cfg: fake)
    assert dispatch.with_backend(base, "sumo").mappo.predictor_file == str(fake)


def test_shipped_sumo_predictors_load_and_are_found() -> None:
    """The shipped SUMO-driver predictors exist, load for the paper layout, and record SUMO data."""
    pytest.importorskip("libsumo")
    from safeplatoon.conformal import load_predictor

    cfg = dispatch.with_backend(build_config(), "sumo")
    assert cfg.mappo.predictor_file is not None and cfg.mappo.predictor_file.endswith("sumo-idm.pt")
    pred = load_predictor(cfg.mappo.predictor_file, cfg.platoon)
    stored = pred.provenance["config"]
    assert stored["backend"] == "sumo" and stored["sumo"]["hdv_model"] == "idm"
    assert 0 < pred.threshold < float("inf")


# ----------------------------------------------------------------------------- with libsumo
@pytest.mark.slow
def test_simulate_cli_sumo_as_a_user(tmp_path: Path) -> None:
    """The console script with --backend sumo writes the native files, and its metrics are the
    library's SUMO run of the same config (and differ from the native run's)."""
    pytest.importorskip("libsumo")
    out = tmp_path / "sim"
    res = safeplatoon("simulate", "--backend", "sumo", "--scenario", "brake", "--controller", "m1",
                      "--steps", "120", "--out", str(out))
    assert res.returncode == 0, res.stderr
    files = {p.name for p in out.iterdir()}
    assert files == {"trajectory.csv", "metrics.json", "config.json", ".safeplatoon-output"}
    metrics = json.loads((out / "metrics.json").read_text())
    conf = json.loads((out / "config.json").read_text())
    assert conf["backend"] == "sumo" and metrics["backend"] == "sumo (idm HDVs)"
    cfg = build_config(conf)
    lib = metrics_to_json(sb.run(cfg, CarFollowingController(cfg.platoon), batch_size=1))
    assert {k: metrics[k] for k in lib} == lib  # the same run, bit for bit (JSON floats round-trip)
    assert metrics["episode_steps"] == 120
    lines = (out / "trajectory.csv").read_text().splitlines()
    assert lines[0] == "t,vehicle,kind,s,v,a,h" and len(lines) == 1 + 120 * 8
    native = safeplatoon_inprocess("simulate", "--scenario", "brake", "--steps", "120",
                                   "--out", str(tmp_path / "n"))
    assert native.returncode == 0, native.stderr
    nm = json.loads((tmp_path / "n" / "metrics.json").read_text())
    assert nm["min_h"] != metrics["min_h"]  # FVD natively vs IDM in SUMO: really another simulator
    assert "backend" not in nm


def test_stacked_controllers_run_alone_per_episode() -> None:
    """Regions under SUMO (one stacked run of several controllers) equal each controller's own run."""
    pytest.importorskip("libsumo")
    cfg = build_config({"backend": "sumo", "platoon": {"steps": 150}})
    ctrls = {"m1": make_controller(get_method("m1"), cfg), "m2": make_controller(get_method("m2"), cfg)}
    mags = torch.tensor([3.0, 6.0], dtype=torch.float64)
    durs = torch.tensor([2.0, 6.0], dtype=torch.float64)
    regs = safety_regions(cfg, ctrls, "brake", mags, durs)
    from safeplatoon.platoon.scenarios import make_scenario

    scfg = cfg.scenario.model_copy(update={"name": "brake"})
    bcfg = cfg.model_copy(update={"scenario": scfg})
    for c, name in enumerate(ctrls):
        # the stacked run's rows of controller c are environments c*4 .. c*4+3 of the batch of 8
        scen = make_scenario(scfg, cfg.platoon, 8, magnitude=mags.repeat_interleave(2).repeat(2),
                             duration=durs.repeat(2).repeat(2))
        own = sb.run(bcfg, ctrls[name], batch_size=8, scenario=scen, envs=range(4 * c, 4 * c + 4))
        assert torch.equal(regs[name].safe.reshape(-1), ~own.metrics["collision"])
        assert torch.equal(regs[name].min_h.reshape(-1), own.metrics["min_h"])
    assert not regs["m2"].safe.all() and regs["m1"].safe.all()  # the grid tells them apart
    st = StackedController([ctrls["m1"], ctrls["m2"]], [1, 2])
    assert [st.block(b) for b in range(3)] == [ctrls["m1"], ctrls["m2"], ctrls["m2"]]
    with pytest.raises(ValueError, match="outside"):
        st.block(3)


@pytest.mark.slow
def test_calibrate_cli_sumo_quick(tmp_path: Path) -> None:
    """calibrate --backend sumo collects its data through SUMO (recorded in the predictor)."""
    pytest.importorskip("libsumo")
    out = tmp_path / "cal"
    res = safeplatoon_inprocess("calibrate", "--backend", "sumo", "--quick", "--out", str(out))
    assert res.returncode == 0, res.stderr
    from safeplatoon.conformal import load_predictor

    pred = load_predictor(out / "predictor.pt", build_config().platoon)
    assert pred.provenance["config"]["backend"] == "sumo"
    cov = json.loads((out / "coverage.json").read_text())
    n_test = cov["test"]["n"]
    k_test = cov["test"]["coverage"] * n_test  # a count of covered rows out of n
    assert n_test > 0 and k_test == pytest.approx(round(k_test), abs=1e-6) and 0 <= round(k_test) <= n_test


def test_episode_chunks_cover_the_batch_in_order() -> None:
    for B in (1, 2, 5, 7, 16):
        for w in (1, 2, 3, 8, 40):
            ch = dispatch.episode_chunks(B, w)
            assert [b for c in ch for b in c] == list(range(B))
            assert len(ch) == min(w, B) and max(map(len, ch)) - min(map(len, ch)) <= 1


@pytest.mark.slow
def test_ray_parallel_equals_sequential() -> None:
    """sumo.workers = 2: the batch split over two Ray tasks (separate processes, each its own
    SUMO) gives exactly the sequential run: metrics, statistics and trajectories, for a stacked
    run of two controllers (one with a CBF layer) under Krauss drivers (random, seeded per episode)."""
    pytest.importorskip("libsumo")
    from safeplatoon.platoon.scenarios import make_scenario
    from safeplatoon.runtime.distributed import ray_session

    cfg = build_config({"backend": "sumo", "sumo": {"hdv_model": "krauss"}, "platoon": {"steps": 80},
                        "scenario": {"name": "hdv-accel"}})
    ctrl = StackedController([make_controller(get_method("m1"), cfg), make_controller(get_method("m3"), cfg)],
                             [2, 3])
    mags = torch.linspace(1.0, 4.0, 5, dtype=torch.float64)
    scen = make_scenario(cfg.scenario, cfg.platoon, 5, magnitude=mags)
    seq = dispatch.run_backend(cfg, ctrl, batch_size=5, scenario=scen, record=True)
    par_cfg = cfg.model_copy(update={"sumo": cfg.sumo.model_copy(update={"workers": 2})})
    with ray_session(num_cpus=2):
        par = dispatch.run_backend(par_cfg, ctrl, batch_size=5, scenario=scen, record=True)
    assert seq.metrics.keys() == par.metrics.keys() and seq.stats.keys() == par.stats.keys()
    for k in seq.metrics:
        assert torch.equal(seq.metrics[k], par.metrics[k]), k
    for k in seq.stats:
        assert torch.equal(seq.stats[k], par.stats[k]), k
    assert seq.trajectory is not None and par.trajectory is not None
    for f in ("s", "v", "a", "final_s", "final_v"):
        assert torch.equal(getattr(seq.trajectory, f), getattr(par.trajectory, f)), f
    assert len(set(seq.metrics["min_h"].tolist())) == 5  # the episodes really differ
