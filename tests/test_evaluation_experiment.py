"""``evaluation.experiment``: the one place that stacks controllers, runs them and slices back.

Stacking must not change a controller's numbers; per-episode parameters reach the right block; a
backend without replicas or a per-step observer runs each controller alone and scores its probes
from the recording, with the same counts as the live probe; the episode set refuses malformed
parameters; ``StackedController(`` is built in one place of the package."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from safeplatoon.backends import dispatch
from safeplatoon.config import Config, build_config
from safeplatoon.conformal.coverage import CoverageProbe, coverage_probe
from safeplatoon.evaluation import experiment
from safeplatoon.evaluation.controllers import make_controller
from safeplatoon.evaluation.experiment import EpisodeSet, run_experiment
from safeplatoon.evaluation.stress import stress_test
from safeplatoon.loop.controllers import CarFollowingController, Controller, LinearController
from safeplatoon.loop.rollout import RunResult, join_trajectories, run
from safeplatoon.methods import get_method
from safeplatoon.platoon.scenarios import Scenario, make_scenario

SRC = Path(__file__).resolve().parents[1] / "src" / "safeplatoon"


def _brake(cfg: Config, n: int = 3, record: bool = False) -> EpisodeSet:
    return EpisodeSet(cfg.scenario.model_copy(update={"name": "brake"}), n,
                      params={"magnitude": torch.tensor([2.0, 5.0, 8.0][:n], dtype=torch.float64),
                              "duration": torch.tensor([1.0, 4.0, 8.0][:n], dtype=torch.float64)},
                      record=record)


def test_stacked_controllers_get_exactly_their_own_runs() -> None:
    cfg = build_config({"platoon": {"steps": 150}})
    ctrls = {"m1": CarFollowingController(cfg.platoon), "linear": LinearController(cfg.platoon, cfg.linear)}
    eps = _brake(cfg, record=True)
    both = run_experiment(cfg, ctrls, eps)
    assert list(both) == ["m1", "linear"]
    for name, ctrl in ctrls.items():
        alone = run_experiment(cfg, {name: ctrl}, eps)[name]
        ref = run(cfg.model_copy(update={"scenario": eps.scenario}), ctrl, batch_size=3, record=True,
                  scenario=make_scenario(eps.scenario, cfg.platoon, 3, **eps.params))
        for k, v in ref.metrics.items():
            assert torch.equal(both[name].metrics[k], v), (name, k)
            assert torch.equal(alone.metrics[k], v), (name, k)
        tr = both[name].trajectory
        assert tr is not None and ref.trajectory is not None and tr.s.shape[1] == 3
        assert torch.equal(tr.s, ref.trajectory.s) and torch.equal(tr.final_v, ref.trajectory.final_v)
    # the two controllers differ on the harder cells (the slices are not one block twice)
    assert not torch.equal(both["m1"].metrics["min_h"], both["linear"].metrics["min_h"])
    joined = join_trajectories([both[n].trajectory for n in ctrls])  # type: ignore[misc]
    assert joined.s.shape[1] == 6 and torch.equal(joined.s[:, 3:], both["linear"].trajectory.s)  # type: ignore[union-attr]


def test_stats_are_float64_with_zeros_for_a_counter_a_controller_lacks() -> None:
    cfg = build_config({"platoon": {"steps": 80}})
    runs = run_experiment(cfg, {"m1": CarFollowingController(cfg.platoon),
                                "m4": make_controller(get_method("m4"), cfg)},
                          _brake(cfg))
    zeros = torch.zeros(3, dtype=torch.float64)
    assert torch.equal(runs["m1"].stats["relaxed_steps"], zeros)  # stacked: zeros for M4's counter
    m4 = runs["m4"].stats["relaxed_steps"]
    assert m4.dtype == torch.float64 and m4.shape == (3,)
    alone = run_experiment(cfg, {"m1": CarFollowingController(cfg.platoon)}, _brake(cfg))["m1"]
    assert "relaxed_steps" not in alone.stats and torch.equal(alone.stat("relaxed_steps"), zeros)


class _NoObserver:
    """The native simulator behind the SUMO backend's interface: no replicas, no observer."""

    name, replicas, observer = "fake", False, False

    def __init__(self) -> None:
        self.calls: list[int] = []
        self.sessions = 0

    def run(self, cfg: Config, controller: Controller, *, batch_size: int = 1, steps: int | None = None,
            scenario: Scenario | None = None, record: bool = False, seed: int | None = None,
            progress: str | None = None, replicas: int = 1, observer: object = None) -> RunResult:
        assert replicas == 1 and observer is None
        self.calls.append(batch_size)
        return run(cfg, controller, batch_size=batch_size, steps=steps, scenario=scenario, record=record,
                   seed=seed)

    @contextlib.contextmanager
    def session(self, cfg: Config) -> Iterator[None]:
        self.sessions += 1
        yield None


def test_a_backend_without_replicas_runs_each_controller_alone_and_scores_the_recording(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Paper drivers (nothing drawn): the per-controller runs see the same episodes as the stacked
    replicated run, and the coverage scored from each recording equals the live probe's counts."""
    cfg = build_config({"stress": {"episodes": 5, "steps": 90, "scenario": "brake"}})
    ctrls = {"m5": make_controller(get_method("m5"), cfg), "m1": CarFollowingController(cfg.platoon)}
    live = stress_test(cfg, ctrls, seed=2, progress=False)
    fake = _NoObserver()
    monkeypatch.setattr(experiment, "backend_of", lambda c: fake)
    rec = stress_test(cfg, ctrls, seed=2, progress=False)
    assert fake.calls == [5, 5] and fake.sessions == 1  # one run per controller, one shared session
    for name in ctrls:
        a, b = live.results[name], rec.results[name]
        for f in ("collision", "min_h", "min_spacing", "avg_time_headway", "aave", "relaxed_steps"):
            assert torch.equal(getattr(a, f), getattr(b, f)), (name, f)
    m5l, m5r = live.results["m5"], rec.results["m5"]
    assert m5l.scored is not None and m5r.scored is not None and int(m5l.scored.sum()) > 0
    assert torch.equal(m5l.covered, m5r.covered) and torch.equal(m5l.scored, m5r.scored)  # type: ignore[arg-type]
    assert live.results["m1"].scored is None  # no conformal bound, no probe


def test_probes_see_only_their_block() -> None:
    cfg = build_config({"platoon": {"steps": 60}})
    m5 = make_controller(get_method("m5"), cfg)
    one = run_experiment(cfg, {"m5": m5}, _brake(cfg), coverage_probe)["m5"]
    two = run_experiment(cfg, {"m1": CarFollowingController(cfg.platoon),
                               "m5": make_controller(get_method("m5"), cfg)},
                         _brake(cfg), coverage_probe)
    assert two["m1"].probe is None
    p1, p2 = one.probe, two["m5"].probe
    assert isinstance(p1, CoverageProbe) and isinstance(p2, CoverageProbe)
    assert p1.scored.shape == (3,) and int(p1.scored.sum()) > 0
    assert torch.equal(p1.covered, p2.covered) and torch.equal(p1.scored, p2.scored)


@pytest.mark.parametrize(
    ("kw", "needle"),
    [
        ({"size": 0}, "at least one episode"),
        ({"params": {"magnitude": torch.zeros(2)}}, "shape (3,)"),
        ({"params": {"vehicle": torch.zeros(3)}}, "allowed: magnitude, duration, start"),
        ({"params": {"magnitude": torch.zeros(3)}, "from_simulator": True}, "at most one"),
    ],
)
def test_episode_set_refuses_malformed_parameters(kw: dict, needle: str) -> None:
    cfg = build_config({})
    args = {"scenario": cfg.scenario, "size": 3, **kw}
    with pytest.raises(ValueError, match=needle.replace("(", r"\(").replace(")", r"\)")):
        EpisodeSet(**args)


def test_episode_set_config_replaces_only_what_it_names() -> None:
    cfg = build_config({"seed": 5})
    eps = EpisodeSet(cfg.scenario.model_copy(update={"name": "sine"}), 2, steps=77, backend="native")
    run_cfg = eps.config(cfg)
    assert run_cfg.scenario.name == "sine" and run_cfg.platoon.steps == 77 and run_cfg.seed == 5
    assert run_cfg.drivers == cfg.drivers and run_cfg.platoon.tau == cfg.platoon.tau
    assert eps.scenario_for(run_cfg, 3).B == 6  # type: ignore[union-attr]


def test_no_controllers_is_refused() -> None:
    cfg = build_config({})
    with pytest.raises(Exception, match="at least one controller"):
        run_experiment(cfg, {}, _brake(cfg))


def test_controllers_are_stacked_in_one_place() -> None:
    """``StackedController(`` is built only by :func:`run_experiment` (the one stacking site)."""
    sites = [f"{p.relative_to(SRC)}:{i}" for p in sorted(SRC.rglob("*.py"))
             for i, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1)
             if "StackedController(" in line and "class StackedController" not in line]
    assert [s.rsplit(":", 1)[0] for s in sites] == ["evaluation/experiment.py"], sites


def test_native_backend_is_the_default_of_dispatch() -> None:
    cfg = build_config({})
    assert dispatch.backend_of(cfg).name == "native" and dispatch.backend_of(cfg).replicas
    sumo = dispatch.backend_of(cfg.model_copy(update={"backend": "sumo"}))
    assert sumo.name == "sumo" and not sumo.replicas and not sumo.observer
