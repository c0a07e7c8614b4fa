"""Safety-guaranteed regions (:mod:`safeplatoon.evaluation.regions`): one batched run equals
independent single runs. The command is tested in ``tests/test_commands_regions.py``."""

from __future__ import annotations

import torch

from safeplatoon.config import build_config
from safeplatoon.evaluation.regions import safety_regions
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


