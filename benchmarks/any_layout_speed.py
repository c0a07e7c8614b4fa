"""Evaluation throughput of an any-layout policy (``m2-any``) at n = 7, 20 and 100 vehicles.

Usage: ``PYTHONPATH=src OMP_NUM_THREADS=1 python benchmarks/any_layout_speed.py POLICY.pt
[--envs 100] [--steps 200]``

For each ``n`` (CAVs at 20 % penetration, every fifth vehicle from 3; n = 7: the paper's 2, 4)
``rollout.run`` drives ``--envs`` platoons for ``--steps`` steps of the training disturbance with
the policy (its observation, deterministic mean, no layer) and prints process CPU seconds,
env-steps/s and vehicle-steps/s (CPU time: the machine may be shared).
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from safeplatoon.config import build_config
from safeplatoon.evaluation.controllers import check_checkpoint, make_controller
from safeplatoon.loop.rollout import run
from safeplatoon.methods import get_method


def layout(n: int) -> list[int]:
    return [2, 4] if n == 7 else list(range(3, n + 1, 5))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policy")
    ap.add_argument("--envs", type=int, default=100)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--sizes", default="7,20,100")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    ck = check_checkpoint(a.policy)
    for n in (int(x) for x in a.sizes.split(",")):
        cfg = build_config({"platoon": {"n": n, "cavs": layout(n)}})
        ctrl = make_controller(get_method("m2-any"), cfg, ck)
        run(cfg, ctrl, batch_size=a.envs, steps=5)  # warm-up
        t0 = time.process_time()
        res = run(cfg, ctrl, batch_size=a.envs, steps=a.steps)
        cpu = time.process_time() - t0
        es = a.envs * a.steps / cpu
        print(json.dumps({"n": n, "cavs": len(layout(n)), "envs": a.envs, "steps": a.steps,
                          "cpu_s": round(cpu, 3), "env_steps_per_s": round(es),
                          "vehicle_steps_per_s": round(es * n),
                          "collisions": int(res.metrics["collision"].sum())}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
