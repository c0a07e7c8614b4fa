"""Safety-guaranteed regions (:mod:`safeplatoon.evaluation.regions`): one batched run equals
independent single runs. The command is tested in ``tests/test_commands_regions.py``."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from safeplatoon.config import REGION_SCENARIOS, ConfigError, build_config
from safeplatoon.evaluation.regions import DEFAULT_RANGES, safety_regions
from safeplatoon.loop.controllers import CarFollowingController
from safeplatoon.loop.rollout import run
from safeplatoon.platoon.scenarios import Scenario


def test_batched_region_equals_single_runs() -> None:
    cfg = build_config({"platoon": {"steps": 250}})
    pc = cfg.platoon
    mags = torch.tensor([1.0, 2.5, 4.0], dtype=torch.float64)
    durs = torch.tensor([1.0, 3.0, 5.0, 7.0], dtype=torch.float64)
    regs = safety_regions(
        cfg, {"a": CarFollowingController(pc), "b": CarFollowingController(pc)}, "hdv-accel", mags, durs
    )
    for name in ("a", "b"):
        r = regs[name]
        assert r.safe.shape == (3, 4)
        for i, m in enumerate(mags.tolist()):
            for j, d in enumerate(durs.tolist()):
                one = run(
                    cfg,
                    CarFollowingController(pc),
                    scenario=Scenario("hdv-accel", pc, 1, magnitude=m, duration=d, start=1.0, vehicle=5),
                )
                assert bool(r.safe[i, j]) == (not bool(one.metrics["collision"][0]))
                assert r.min_h[i, j].item() == one.metrics["min_h"][0].item()
    # both blocks are the same controller: identical regions; area = safe points x cell size
    assert torch.equal(regs["a"].safe, regs["b"].safe)
    assert regs["a"].area == regs["a"].safe.sum().item() * 1.5 * 2.0
    assert 0 < regs["a"].safe.sum().item() < 12  # the grid spans safe and unsafe cells


def test_the_region_scenarios_are_the_configs() -> None:
    """One scenario set (config.REGION_SCENARIOS, paper Figs. 3-6) behind the default grid ranges,
    reproduce's grids, the ``regions --scenario`` choices and the refusal of another scenario."""
    from safeplatoon.cli import regions
    from safeplatoon.report.plan import Plan

    assert REGION_SCENARIOS == ("brake", "hdv-accel") == tuple(DEFAULT_RANGES)
    assert tuple(Plan(True, Path("unused")).grids()) == REGION_SCENARIOS
    scenario = next(p for p in regions.params if p.name == "scenario")
    assert tuple(scenario.type.choices) == REGION_SCENARIOS  # type: ignore[attr-defined]
    cfg = build_config({"platoon": {"steps": 10}})
    one = torch.ones(1, dtype=torch.float64)
    with pytest.raises(ConfigError, match=r"^field 'scenario': got 'sine'; allowed: brake, hdv-accel$"):
        safety_regions(cfg, {"m1": CarFollowingController(cfg.platoon)}, "sine", one, one)
