"""The shipped MAPPO policies (safeplatoon/data/policies): they load, are small, match their logs,
M2 beats M1 on the training disturbance over unseen seeds, and M5 keeps every CAV's ``h >= 0``
after every step its QP was not relaxed in scenarios 1 and 2; the braking-barrier variants were
trained with that barrier and run behind it."""

from __future__ import annotations

import csv

import pytest
import torch

from safeplatoon.config import build_config
from safeplatoon.loop.controllers import CarFollowingController
from safeplatoon.loop.metrics import cbf_h
from safeplatoon.loop.rollout import run
from safeplatoon.loop.view import Layout, make_view
from safeplatoon.marl import PolicyController, load_policy, shipped_log_path, shipped_policy_path
from safeplatoon.methods import SHIPPED as METHODS
from safeplatoon.methods import get_method
from safeplatoon.platoon.scenarios import make_scenario
from safeplatoon.platoon.simulator import PlatoonSimulator


def test_every_trainable_method_is_shipped() -> None:
    """No test below is skipped for a missing file: every trainable method ships its policy."""
    assert [m for m in METHODS if not shipped_policy_path(get_method(m)).is_file()] == []


@pytest.mark.parametrize("method", METHODS)
def test_shipped_policy_loads_and_matches_its_log(method: str) -> None:
    path = shipped_policy_path(get_method(method))
    assert path.stat().st_size < 100_000
    ck = load_policy(get_method(method))
    assert ck["kind"] == "policy" and ck["method"] == method and ck["seed"] == 0
    assert ck["mappo"]["episodes"] == 450 and ck["config"]["platoon"]["steps"] == 1000
    assert ck["progress"]["update"] == ck["progress"]["num_updates"] == 220
    assert ck["predictor"]["kind"] == ("none" if get_method(method).layer is None else "conformal")
    assert ck["config"].get("train_mix", {}).get("name", "paper") == (get_method(method).train_mix or "paper")
    rows = list(csv.DictReader(path.with_suffix(".log.csv").open()))
    assert len(rows) == 220 and float(rows[-1]["episode"]) >= 450
    ctrl = PolicyController(ck, build_config({}), get_method(method))
    assert ctrl.name == method


def test_shipped_m2_beats_m1_on_the_training_disturbance_unseen_seed() -> None:
    cfg = build_config({"platoon": {"steps": 1000}})
    seed = 777_001  # not a training seed (training used seed 0)
    m1 = run(cfg, CarFollowingController(cfg.platoon), batch_size=24, seed=seed)
    m2 = run(cfg, PolicyController(load_policy(get_method("m2")), cfg, get_method("m2")), batch_size=24,
             seed=seed)
    r1, r2 = m1.metrics["episode_return"], m2.metrics["episode_return"]
    assert not bool(m2.metrics["collision"].any())
    assert float(r2.mean()) > float(r1.mean()), (float(r2.mean()), float(r1.mean()))


@pytest.mark.parametrize("scenario", ["brake", "hdv-accel"])
def test_shipped_m5_keeps_cav_h_nonnegative_whenever_unrelaxed(scenario: str) -> None:
    """Scenario 1 / 2 (paper case studies): for every CAV and step k with ``h_j(k) >= 0`` whose QP
    was not relaxed, ``h_j(k+1) >= 0``; and no collision."""
    cfg = build_config({"scenario": {"name": scenario}})
    pc = cfg.platoon
    ctrl = PolicyController(load_policy(get_method("m5")), cfg, get_method("m5"))
    sim = PlatoonSimulator(pc, 1, seed=0)
    scen = make_scenario(cfg.scenario, pc, 1, generator=sim.generator, dtype=sim.dtype)
    lay = Layout.from_config(pc)
    sim.reset(v0=scen.initial_head_velocity())
    ctrl.reset(1)
    cav = torch.tensor(pc.cavs)
    tol = 1e-9
    h = cbf_h(sim.state.s[:, cav - 1], sim.state.v[:, cav], pc.tau)
    checked = 0
    with torch.no_grad():
        for _ in range(pc.steps):
            u = ctrl.act(make_view(lay, sim.state, pc.dt))
            assert ctrl.last is not None
            unrelaxed = ~ctrl.last.relaxed & (h >= -tol)
            st = sim.step(u, scen)
            h_next = cbf_h(st.s[:, cav - 1], st.v[:, cav], pc.tau)
            assert bool((h_next[unrelaxed] >= -tol).all()), (st.k, h, h_next)
            assert float(st.s[:, pc.first_cav - 1 :].min()) > 0.0, st.k
            checked += int(unrelaxed.sum())
            h = h_next
    assert checked > 0.9 * pc.steps * len(pc.cavs)


def test_shipped_seeds_are_the_paper_runs_of_their_seed() -> None:
    """Seeds 1-4 of M2-M5 (data/policies/seeds): each file is its method's 220-update paper-budget
    run of that seed, paper mix, with its log; seed 0 is the main file."""
    from safeplatoon.evaluation.seeds import SEED_METHODS, shipped_seeds

    seeds = shipped_seeds()
    assert sorted(seeds) == [1, 2, 3, 4]
    for k, files in seeds.items():
        for m in SEED_METHODS:
            pol, log = files[m]
            ck = load_policy(get_method(m), pol)
            assert ck["method"] == m and ck["seed"] == k and ck["config"]["seed"] == k
            assert ck["progress"]["update"] == 220 and ck["config"]["train_mix"]["name"] == "paper"
            assert len(list(csv.DictReader(log.open()))) == 220
            assert pol.read_bytes() != shipped_policy_path(get_method(m)).read_bytes()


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
