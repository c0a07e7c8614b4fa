"""Chord row vs exact row of the braking barrier on rollouts (safety/barriers.py, section 2).

The layer uses the chord row (``braking_cav_row(..., gamma=None)``); the exact row for a given
gain admits more but depends on the gain. This runs the shipped M5 policy (``--controller``) behind
the braking layer with each row, in the same run, on scenario 1, the sine and the training
disturbance, and prints the headway, AAVE, return, min h, relaxed steps, interventions and wall
times (with the exact/chord ratio). ``--sc2-grid``: also the scenario-2 region grid (25 x 25) with
each row (safe cells, relaxed steps). Usage::

    PYTHONPATH=src python experiments/braking_row.py [--controller m5] [--envs 10] [--sc2-grid]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import torch
from torch import Tensor

from safeplatoon.config import Config, build_config
from safeplatoon.evaluation.controllers import make_controller
from safeplatoon.evaluation.regions import DEFAULT_RANGES, safety_regions
from safeplatoon.loop.controllers import Controller
from safeplatoon.loop.rollout import run
from safeplatoon.methods import resolve_method
from safeplatoon.safety.barriers import BrakingBarrier, braking_cav_row
from safeplatoon.safety.cbf import CAVRows


@dataclasses.dataclass(frozen=True)
class ExactBrakingBarrier(BrakingBarrier):
    """The exact row at gain ``g`` (valid for gains <= g)."""

    g: float = 1.0

    def __call__(self, s: Tensor, v: Tensor, v_prev: Tensor) -> CAVRows:
        r = braking_cav_row(s, v, v_prev, tau=self.tau, a_min=self.a_min, a_max=self.a_max,
                            lead_brake=self.lead_brake, dt=self.dt, gamma=torch.tensor(self.g, dtype=s.dtype))
        return CAVRows(r.h, r.Lf, r.Lg)


def _with_row(ctrl: Controller, cfg: Config, kind: str) -> Controller:
    """``ctrl`` (a learned method with a layer) with the braking barrier's chord or exact row."""
    pc = cfg.platoon
    layer = ctrl.head.layer  # type: ignore[attr-defined]
    base = BrakingBarrier(pc.tau, pc.a_min, pc.a_max, cfg.safety.lead_brake_for(pc.a_min), pc.dt)
    g = float(layer.gamma_cav.detach().max())
    layer.barrier = base if kind == "chord" else ExactBrakingBarrier(**dataclasses.asdict(base), g=g)
    layer._paper_rows = False
    return ctrl


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--controller", default="m5")
    ap.add_argument("--envs", type=int, default=10, help="environments of the training disturbance")
    ap.add_argument("--sc2-grid", action="store_true", help="also the hdv-accel 25 x 25 region grid")
    args = ap.parse_args()
    method = resolve_method(args.controller, "braking", "controller")  # m5 -> m5-braking (the configs')
    for scen in ("brake", "sine", "training"):
        cfg = build_config({"platoon": {"steps": 1000}, "scenario": {"name": scen},
                            "safety": {"cav_barrier": "braking"}})
        walls = {}
        for kind in ("chord", "exact"):
            ctrl = _with_row(make_controller(method, cfg, None), cfg, kind)
            g = float(ctrl.head.layer.gamma_cav.detach().max())  # type: ignore[attr-defined]
            B = args.envs if scen == "training" else 1
            run(cfg, ctrl, batch_size=B, seed=1001, steps=5)  # compile / warm up
            t0 = time.perf_counter()
            res = run(cfg, ctrl, batch_size=B, seed=1001)
            walls[kind] = time.perf_counter() - t0
            m, st = res.metrics, res.stats
            print(f"{scen:8s} {kind:5s} gamma={g:.4f} TH={m['avg_time_headway'].mean():.4f} "
                  f"AAVE={m['aave'].mean():.4f} return={m['episode_return'].mean():.4f} "
                  f"min_h={m['min_h'].min():.4f} relaxed={int(st['relaxed_steps'].sum())} "
                  f"interventions={int(st['interventions'].sum())} wall={walls[kind]:.2f}s", flush=True)
        print(f"{scen:8s} wall exact/chord = {walls['exact'] / walls['chord']:.2f}")
    if args.sc2_grid:
        cfg = build_config({"platoon": {"steps": 1000}, "safety": {"cav_barrier": "braking"}})
        (a, b), (c, d) = DEFAULT_RANGES["hdv-accel"]
        mags = torch.linspace(a, b, 25, dtype=torch.float64)
        durs = torch.linspace(c, d, 25, dtype=torch.float64)
        ctrls = {k: _with_row(make_controller(method, cfg, None), cfg, k)
                 for k in ("chord", "exact")}
        regs = safety_regions(cfg, ctrls, "hdv-accel", mags, durs)
        for k, r in regs.items():
            print(f"hdv-accel grid {k:5s} safe cells {int(r.safe.sum())}/{r.safe.numel()} "
                  f"relaxed steps {int(r.relaxed_steps.sum())}")


if __name__ == "__main__":
    main()
