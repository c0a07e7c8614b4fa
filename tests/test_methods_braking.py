"""The braking barrier through the registry and the commands: ``--cav-barrier`` on simulate,
regions and train, the variants ``m4-braking`` / ``m5-braking`` and their shipped policies."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from cli_helpers import assert_refused, safeplatoon
from conftest import Runner
from safeplatoon.config import ConfigError, build_config
from safeplatoon.marl.policy import load_policy, shipped_log_path, shipped_policy_path
from safeplatoon.methods import BARRIER_VARIANTS, REGISTRY, TRAINABLE, get_method, with_barrier


def test_registry_variants_and_the_one_lookup() -> None:
    for base in ("m4", "m5"):
        v = get_method(f"{base}-braking")
        assert (v.base, v.cav_barrier, v.policy, v.safety) == (base, "braking", f"{base}-braking",
                                                                get_method(base).safety)
        assert v.policy_file == f"{base}-braking.pt" and v.trainable and not v.benchmark
        assert with_barrier(base, "braking") == v.id and with_barrier(v.id, "paper") == base
        assert with_barrier(v.id, "braking") == v.id and with_barrier(v.id, None) == v.id
        assert "braking" in v.label.lower()
    assert {k: v for k, v in BARRIER_VARIANTS.items() if k[1] == "braking"} == {
        ("m4", "braking"): "m4-braking", ("m5", "braking"): "m5-braking"}
    for bare in ("m1", "m2"):  # no layer: the barrier is irrelevant
        assert with_barrier(bare, "braking") == bare
    msg = r"^field 'safety.cav_barrier': no m3 with the braking barrier.*m4, m5$"
    with pytest.raises(ConfigError, match=msg):
        with_barrier("m3", "braking")
    assert {"m4-braking", "m5-braking"} <= set(TRAINABLE)
    for m in REGISTRY.values():  # every other method runs the paper's barrier
        assert m.cav_barrier == ("braking" if m.id.endswith("-braking") else "paper")


@pytest.mark.parametrize("base", ["m4", "m5"])
def test_shipped_braking_policies(base: str) -> None:
    """The shipped files exist, hold the variant's policy, were trained with the braking barrier at
    the paper budget (seed 0, 450 episodes) with the shipped predictor, and the controller a config
    with the braking barrier builds for ``m5`` runs them behind a braking layer."""
    from safeplatoon.conformal import default_predictor_path
    from safeplatoon.evaluation.controllers import make_controller
    from safeplatoon.safety.barriers import BrakingBarrier

    vid = f"{base}-braking"
    assert shipped_policy_path(get_method(vid)).is_file() and shipped_log_path(get_method(vid)).is_file()
    ck = load_policy(get_method(vid))
    assert ck["method"] == vid and ck["seed"] == 0
    assert ck["config"]["safety"]["cav_barrier"] == "braking" and ck["config"]["mappo"]["episodes"] == 450
    import hashlib

    assert ck["predictor"]["sha256"] == hashlib.sha256(default_predictor_path().read_bytes()).hexdigest()
    ctrl = make_controller(get_method(base).with_barrier("braking"),
                           build_config({"safety": {"cav_barrier": "braking"}}))
    assert ctrl.name == vid  # type: ignore[attr-defined]
    assert isinstance(ctrl.head.layer.barrier, BrakingBarrier)  # type: ignore[attr-defined]
    paper = make_controller(get_method(base), build_config({}))
    assert paper.head.layer.barrier.name == "paper"  # type: ignore[attr-defined]
    assert not torch.equal(ctrl.actor.net[0].weight, paper.actor.net[0].weight)  # type: ignore[attr-defined]


def test_simulate_flag_runs_the_matching_policy(cli: Runner, tmp_path: Path) -> None:
    """``--controller m5 --cav-barrier braking`` runs m5-braking: scenario 1 without relaxation and
    with the CAVs' h >= 0; ``--controller m1 --safety coop --cav-barrier braking`` puts M1 behind a
    braking layer. Refusals: m3 has no braking variant; an unknown barrier."""
    res = cli("simulate", "--scenario", "brake", "--controller", "m5", "--cav-barrier", "braking",
              "--out", str(tmp_path / "a"))
    assert res.returncode == 0, res.stderr
    met = json.loads((tmp_path / "a" / "metrics.json").read_text())
    assert (met["controller"], met["cav_barrier"], met["relaxed_steps"]) == ("m5-braking", "braking", 0)
    assert met["min_h"] >= -1e-9 and not met["collision"]
    res = cli("simulate", "--scenario", "brake", "--steps", "200", "--controller", "m1", "--safety", "coop",
              "--cav-barrier", "braking", "--out", str(tmp_path / "b"))
    assert res.returncode == 0, res.stderr
    met = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert met["cav_barrier"] == "braking"
    cfg = json.loads((tmp_path / "b" / "config.json").read_text())
    assert cfg["safety"]["cav_barrier"] == "braking"
    res = cli("simulate", "--controller", "m5", "--steps", "5", "--out", str(tmp_path / "c"))
    assert "cav_barrier" not in json.loads((tmp_path / "c" / "metrics.json").read_text())  # as before
    res = cli("simulate", "--controller", "m3", "--cav-barrier", "braking", "--out", str(tmp_path / "d"))
    assert_refused(res, "field 'safety.cav_barrier'", "m3")
    assert_refused(cli("simulate", "--cav-barrier", "cbf", "--out", str(tmp_path / "e")), "cav-barrier")
    assert not (tmp_path / "d").exists() and not (tmp_path / "e").exists()


def test_regions_and_train_flags(cli: Runner, tmp_path: Path) -> None:
    res = cli("regions", "--scenario", "brake", "--controllers", "m1,m5", "--grid", "2", "--steps", "150",
              "--cav-barrier", "braking", "--out", str(tmp_path / "r"))
    assert res.returncode == 0, res.stderr
    assert set(json.loads((tmp_path / "r" / "regions.json").read_text())) == {"m1", "m5-braking"}
    assert_refused(cli("regions", "--scenario", "brake", "--controllers", "m5,m5-braking", "--cav-barrier",
                       "braking", "--out", str(tmp_path / "r2")), "field 'controllers'", "distinct")
    assert_refused(cli("train", "--method", "m3", "--cav-barrier", "braking", "--out", str(tmp_path / "t")),
                   "field 'safety.cav_barrier'")
    assert not (tmp_path / "t").exists()


def test_reproduce_rows_with_the_flag(tmp_path: Path) -> None:
    """``reproduce --cav-barrier braking``: the M4/M5 rows are their braking variants, the others
    (no variant) stay; without the flag every row is the paper method; --retrain trains the variants."""
    from safeplatoon.commands.reproduce import BRAKING, RETRAINED
    from safeplatoon.report.plan import Plan

    assert Plan(False, tmp_path, cav_barrier="braking").row_ids() == {
        "m1": "m1", "m2": "m2", "m3": "m3", "m4": "m4-braking", "m5": "m5-braking"}
    for flag in (None, "paper"):
        ids = Plan(False, tmp_path, cav_barrier=flag).row_ids()
        assert ids == {m: m for m in ("m1", "m2", "m3", "m4", "m5")}
    assert BRAKING == ("m4-braking", "m5-braking") and set(BRAKING) <= set(RETRAINED)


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
