"""Zero-acceleration CAV, M1, the shipped M2 and the linear CTH-ACC baseline on the 100 unseen
training-disturbance episodes (paired) and on a grid of sine disturbances (both readings).

    PYTHONPATH=src SAFEPLATOON_TORCH_THREADS=1 python experiments/robust_eval.py [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import time

import torch
from torch import Tensor

from safeplatoon.config import Config
from safeplatoon.evaluation.robustness import paired_wins, sine_grid, summarise, unseen_training
from safeplatoon.loop.controllers import CarFollowingController, LinearController
from safeplatoon.loop.view import CAVView
from safeplatoon.marl.policy import PolicyController, load_policy
from safeplatoon.methods import get_method


class ZeroController:
    """Every CAV keeps a zero acceleration (the README's "zero-acceleration CAV")."""

    name = "zero"

    def reset(self, batch_size: int) -> None:
        return None

    def act(self, view: CAVView) -> Tensor:
        return torch.zeros_like(view.ego[0])

    def stats(self) -> dict[str, Tensor]:
        return {}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = Config()
    ctrls = {
        "zero": ZeroController(),
        "m1": CarFollowingController(cfg.platoon),
        "m2": PolicyController(load_policy(get_method("m2")), cfg, get_method("m2")),
        "linear": LinearController(cfg.platoon, cfg.linear),
    }
    out: dict[str, object] = {"unseen": {}, "sine": {}}
    per_ep = {}
    t0 = time.perf_counter()
    print("100 unseen training-disturbance episodes (seeds 1001-1010 x 10 envs)")
    print(f"{'controller':10s} {'return':>8s} {'TH (s)':>7s} {'max s (m)':>9s} {'coll':>5s} {'beats M2':>9s}")
    for name, c in ctrls.items():
        per_ep[name] = unseen_training(cfg, c)
    for name in ctrls:
        s = summarise(per_ep[name])
        s["beats_m2"] = paired_wins(per_ep[name], per_ep["m2"])
        out["unseen"][name] = s  # type: ignore[index]
        print(f"{name:10s} {s['mean_return']:8.3f} {s['avg_time_headway']:7.2f} {s['max_spacing']:9.1f} "
              f"{s['collisions']:5d} {s['beats_m2']:9d}")
    amps, periods = (1.0, 2.0, 3.0), (6.0, 10.0, 15.0)
    print("\nsine a_0 = A sin|cos(2 pi t / T): avg TH (s) / max CAV spacing (m) / collision")
    for name, c in ctrls.items():
        rows = sine_grid(cfg, c, amps, periods)
        out["sine"][name] = rows  # type: ignore[index]
        for r in rows:
            print(f"{name:7s} {r['phase']} A={r['amplitude']:.0f} T={r['period']:4.0f}: "
                  f"TH {r['avg_time_headway']:6.2f}  max s {r['max_spacing']:7.1f}  "
                  f"coll {int(r['collision'])}  ret {r['episode_return']:8.3f}")
    print(f"\nwall {time.perf_counter() - t0:.1f} s")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
