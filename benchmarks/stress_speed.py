"""Speed of ``safeplatoon stress``: episodes per second of one batched run of several controllers
against the baseline of one stress run per controller, in the same process.

Usage: ``python benchmarks/stress_speed.py [--episodes 2000] [--controllers m1,m3,m4,m5,m5-no-econ]
[--drivers noisy]``

Both ways simulate the same episodes (same seed, so the same draws); the script checks that the
per-episode outcomes agree exactly, then prints the wall time, episodes/s (episodes x
controllers / s) and the ratio. A warm-up run of 8 episodes first compiles the numba QP kernels;
then ``--rounds`` rounds run sequential-batched-batched-sequential (so a drifting machine load
hits both alike) and the best time of each is reported.
"""

from __future__ import annotations

import argparse
import time

import torch


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=2000)
    ap.add_argument("--controllers", default="m1,m3,m4,m5,m5-no-econ")
    ap.add_argument("--drivers", default="noisy")
    ap.add_argument("--rounds", type=int, default=1)
    args = ap.parse_args()

    from safeplatoon.config import build_config
    from safeplatoon.evaluation.controllers import make_controller
    from safeplatoon.evaluation.stress import stress_test
    from safeplatoon.methods import get_method
    from safeplatoon.presets import with_drivers
    from safeplatoon.runtime import threads

    names = args.controllers.split(",")
    print(f"threads: {threads.describe()}")

    def cfg_for(n: int):
        return with_drivers(build_config({"stress": {"episodes": n}}), args.drivers)

    warm = cfg_for(8)
    stress_test(warm, {n: make_controller(get_method(n), warm) for n in names}, progress=False)

    cfg = cfg_for(args.episodes)

    def sequential() -> tuple[float, dict]:
        t0 = time.perf_counter()
        out = {n: stress_test(cfg, {n: make_controller(get_method(n), cfg)}, progress=False).results[n]
               for n in names}
        return time.perf_counter() - t0, out

    def batched() -> tuple[float, dict]:
        t0 = time.perf_counter()
        ctrls = {n: make_controller(get_method(n), cfg) for n in names}
        out = stress_test(cfg, ctrls, progress=False).results
        return time.perf_counter() - t0, out

    t_seq, t_bat = float("inf"), float("inf")
    for _ in range(args.rounds):
        for fn in (sequential, batched, batched, sequential):
            t, res = fn()
            if fn is sequential:
                t_seq, seq = min(t_seq, t), res
            else:
                t_bat, bat = min(t_bat, t), res
    same = all(
        torch.equal(seq[n].min_h, bat[n].min_h) and torch.equal(seq[n].collision, bat[n].collision)
        for n in names
    )
    total = args.episodes * len(names)
    print(f"{args.episodes} episodes x {len(names)} controllers ({','.join(names)}), drivers {args.drivers}, "
          f"{cfg.stress.steps} steps each")
    print(f"  best of {2 * args.rounds} each")
    print(f"  sequential (one run per controller): {t_seq:8.1f} s  {total / t_seq:8.1f} episodes/s")
    print(f"  batched (one run, all controllers):  {t_bat:8.1f} s  {total / t_bat:8.1f} episodes/s")
    print(f"  speed-up batched / sequential: {t_seq / t_bat:.2f}x; identical outcomes: {same}")


if __name__ == "__main__":
    main()
