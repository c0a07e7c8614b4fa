"""Simulator throughput: vehicle-steps per second of the batched simulator vs a per-vehicle loop.

Usage: ``python benchmarks/sim_throughput.py [--steps 50] [--sizes 1,100,10000,100000]``

For every batch size B the batched simulator (torch, float64, FVD platoon of the paper,
n = 7, CAVs {2, 4} commanded with zeros, sine head disturbance) and a plain Python loop over
environments and vehicles doing the same arithmetic are timed in the same run; the loop is
timed on ``min(B, 200)`` environments (its rate per vehicle-step does not depend on B) and both
are checked to produce the same states. Each B runs in a fresh subprocess so its peak resident
memory (``ru_maxrss``, minus the interpreter's baseline after imports) can be printed beside it.
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import subprocess
import sys
import time


def python_loop_step(s: list[list[float]], v: list[list[float]], k: int, cfg: dict) -> None:
    """One Euler step of the same model, one vehicle at a time (the baseline)."""
    dt, n = cfg["dt"], cfg["n"]
    alpha, beta, s_st, s_go, v_max = 0.6, 0.9, 5.0, 35.0, 30.0
    cavs = cfg["cavs"]
    a0 = 2.0 * math.sin(2 * math.pi * k * dt / 10.0)
    for b in range(len(s)):
        sb, vb = s[b], v[b]
        acc = [0.0] * (n + 1)
        for i in range(1, n + 1):
            if i in cavs:
                a = 0.0
            else:
                sc = min(max(sb[i - 1], s_st), s_go)
                vs = 0.5 * v_max * (1 - math.cos(math.pi * (sc - s_st) / (s_go - s_st)))
                a = alpha * (vs - vb[i]) + beta * (vb[i - 1] - vb[i])
            acc[i] = min(max(a, -5.0), 5.0)
        new_s = [sb[i - 1] + dt * (vb[i - 1] - vb[i]) for i in range(1, n + 1)]
        v0 = max(vb[0] + dt * min(max(a0, -5.0), 5.0), 0.0)
        vb[:] = [v0] + [max(vb[i] + dt * acc[i], 0.0) for i in range(1, n + 1)]
        sb[:] = new_s


def measure_one(B: int, steps: int) -> dict:
    import torch

    from safeplatoon.config import PlatoonConfig
    from safeplatoon.platoon.scenarios import Scenario
    from safeplatoon.platoon.simulator import PlatoonSimulator

    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    pc = PlatoonConfig()
    sim = PlatoonSimulator(pc, B)
    scen = Scenario("sine", pc, B, magnitude=2.0, period=10.0)
    u = torch.zeros(B, 2, dtype=torch.float64)
    warm = 3
    for _ in range(warm):
        sim.step(u, scen)
    t0 = time.perf_counter()
    for _ in range(steps):
        sim.step(u, scen)
    t_batched = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base_rss  # KiB on Linux

    nb = min(B, 200)
    s = [[pc.s_star] * pc.n for _ in range(nb)]
    v = [[pc.v_star] * (pc.n + 1) for _ in range(nb)]
    cfg = {"dt": pc.dt, "n": pc.n, "cavs": set(pc.cavs)}
    for k in range(warm):
        python_loop_step(s, v, k, cfg)
    loop_steps = max(3, min(steps, 2000 // nb))
    t0 = time.perf_counter()
    for k in range(warm, warm + loop_steps):
        python_loop_step(s, v, k, cfg)
    t_loop = time.perf_counter() - t0
    # same arithmetic: compare the loop's states with the batched run's after warm+loop_steps steps
    check = PlatoonSimulator(pc, 1)
    sc1 = Scenario("sine", pc, 1, magnitude=2.0, period=10.0)
    for _ in range(warm + loop_steps):
        check.step(torch.zeros(1, 2, dtype=torch.float64), sc1)
    err = max(abs(a - b) for a, b in zip(check.state.v[0].tolist(), v[0], strict=True))
    return {
        "B": B,
        "batched_vs_per_s": B * pc.n * steps / t_batched,
        "loop_vs_per_s": nb * pc.n * loop_steps / t_loop,
        "peak_rss_mib": peak / 1024,
        "max_state_diff": err,
        "threads": torch.get_num_threads(),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--sizes", type=str, default="1,100,10000,100000")
    ap.add_argument("--one", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one is not None:
        print(json.dumps(measure_one(args.one, args.steps)))
        return
    rows = []
    for B in [int(x) for x in args.sizes.split(",")]:
        out = subprocess.run(
            [sys.executable, __file__, "--one", str(B), "--steps", str(args.steps)],
            capture_output=True,
            text=True,
            check=True,
        )
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    threads = sorted({r["threads"] for r in rows})
    print(f"torch threads per measurement: {threads} (safeplatoon.runtime.threads)")
    print(
        f"{'B':>8} {'batched veh-steps/s':>20} {'python loop':>14} {'ratio':>8} {'peak MiB':>9} {'diff':>8}"
    )
    for r in rows:
        print(
            f"{r['B']:>8} {r['batched_vs_per_s']:>20,.0f} {r['loop_vs_per_s']:>14,.0f} "
            f"{r['batched_vs_per_s'] / r['loop_vs_per_s']:>7.1f}x {r['peak_rss_mib']:>9.1f} "
            f"{r['max_state_diff']:>8.1e}"
        )
    big = [r for r in rows if r["B"] == 100000]
    if big:
        ok = big[0]["batched_vs_per_s"] >= 10e6
        print(f"target >= 10M vehicle-steps/s at B=100,000: {'met' if ok else 'NOT met'}")


if __name__ == "__main__":
    main()
