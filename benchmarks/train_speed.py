"""Training throughput of MAPPO without (M2) and with (M5) the safety layer, in the same run.

For each method: build the trainer with the paper's settings (``MAPPOConfig`` defaults), run one
warm-up update (numba JIT, caches), then time ``--updates`` updates (rollout + PPO epochs) and
report environment steps per second, the split between collection and update, the M5 / M2 cost
ratio per step and the projected wall time of the paper's full budget (450 episodes x 1000 steps).

Targets on the 2-core development machine: M5 costs at most 2x M2 per step; one method's full
budget trains in under 20 minutes.

With ``--baseline REV`` (default: the last commit before the CBF maths were written once; ``none``
to skip) the same trainer of the package at that git revision (:mod:`baseline`) runs beside the
working tree's, update by update alternately (same seed, same work), and ``today / new`` is the
ratio of their seconds per update (>= 1: no slowdown).

    .venv/bin/python benchmarks/train_speed.py [--updates 4] [--envs 8] [--threads 1] [--json F]
        [--baseline REV]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from types import ModuleType
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from baseline import DEFAULT_REF, baseline_module, load_baseline
from safeplatoon.config import build_config
from safeplatoon.marl.mappo import MAPPOTrainer, reproducible
from safeplatoon.threads import describe


def measure(method: str, updates: int, envs: int | None, threads: int) -> dict[str, float]:
    over = {"tensorboard": False, "threads": threads, **({"envs": envs} if envs else {})}
    cfg = build_config({"mappo": over})
    mc = cfg.mappo
    with reproducible(mc.threads):
        t0 = time.perf_counter()
        tr = MAPPOTrainer(cfg, mc, method, 0)
        tr.iterate()  # warm-up: JIT compilation and caches, not timed
        warm = time.perf_counter() - t0
        t_col = t_upd = 0.0
        for _ in range(updates):
            t = time.perf_counter()
            buf, _ = tr.collect()
            t_col += time.perf_counter() - t
            t = time.perf_counter()
            tr.ppo_update(buf)
            tr.update += 1
            t_upd += time.perf_counter() - t
    steps = updates * mc.batch_size
    total_steps = mc.num_updates(cfg.platoon.steps) * mc.batch_size
    sps = steps / (t_col + t_upd)
    return {
        "method": method, "envs": mc.envs, "threads": mc.threads, "updates": updates,
        "env_steps_per_s": sps, "collect_s_per_update": t_col / updates,
        "update_s_per_update": t_upd / updates, "warmup_s": warm,
        "full_budget_min": (total_steps / sps + warm) / 60.0,
    }


def _trainer(pkg: ModuleType | None, method: str, envs: int | None, threads: int) -> Any:
    """A warmed-up trainer of the working tree's package (``pkg`` None) or of ``pkg``."""
    over = {"tensorboard": False, "threads": threads, **({"envs": envs} if envs else {})}
    if pkg is None:
        cfg = build_config({"mappo": over})
        tr = MAPPOTrainer(cfg, cfg.mappo, method, 0)
    else:
        cfg = baseline_module(pkg, "config").build_config({"mappo": over})
        mc = baseline_module(pkg, "marl").mappo_config(cfg)
        tr = baseline_module(pkg, "marl.mappo").MAPPOTrainer(cfg, mc, method, 0)
    tr.iterate()  # warm-up: JIT compilation and caches, not timed
    return tr


def _one_update(tr: Any) -> float:
    t = time.perf_counter()
    buf, _ = tr.collect()
    tr.ppo_update(buf)
    tr.update += 1
    return time.perf_counter() - t


def compare(base: ModuleType, method: str, updates: int, envs: int | None, threads: int) -> dict[str, Any]:
    """Seconds per update of today's and the new trainer, alternating update by update."""
    with reproducible(threads):
        old, new = _trainer(base, method, envs, threads), _trainer(None, method, envs, threads)
        t_old, t_new = [], []
        for _ in range(updates):
            t_old.append(_one_update(old))
            t_new.append(_one_update(new))
    same = all(torch.equal(a, b) for a, b in zip(old.actor.state_dict().values(),
                                                  new.actor.state_dict().values(), strict=True))
    return {"method": method, "today_s": statistics.median(t_old), "new_s": statistics.median(t_new),
            "same_weights": same}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--updates", type=int, default=4, help="timed updates per method")
    ap.add_argument("--envs", type=int, default=None, help="parallel envs (default: MAPPOConfig)")
    ap.add_argument("--threads", type=int, default=1, help="torch / solver threads")
    ap.add_argument("--json", type=str, default=None, help="also write the results here")
    ap.add_argument("--baseline", default=DEFAULT_REF,
                    help="git revision to time beside the working tree ('none': skip)")
    args = ap.parse_args()
    print(f"{describe()}; training runs with --threads {args.threads} (mappo.threads)")
    res = [measure(m, args.updates, args.envs, args.threads) for m in ("m2", "m5")]
    for r in res:
        print(
            f"{r['method']}: {r['env_steps_per_s']:8.0f} env-steps/s  "
            f"(collect {r['collect_s_per_update']:.2f} s + update {r['update_s_per_update']:.2f} s"
            f" per 2048 steps, envs={r['envs']}, "
            f"threads={r['threads']})  full paper budget ~ {r['full_budget_min']:.1f} min"
        )
    ratio = res[0]["env_steps_per_s"] / res[1]["env_steps_per_s"]
    print(f"M5 / M2 cost per step: {ratio:.2f}x (target <= 2x); "
          f"slowest full budget {max(r['full_budget_min'] for r in res):.1f} min (target < 20 min)")
    cmp = []
    if args.baseline != "none":
        base = load_baseline(args.baseline)
        for m in ("m2", "m5"):
            c = compare(base, m, args.updates, args.envs, args.threads)
            cmp.append(c)
            print(f"{m}: today (git {args.baseline}) {c['today_s']:.2f} s / update, new {c['new_s']:.2f} s"
                  f" / update, today / new {c['today_s'] / c['new_s']:.2f}x (median of {args.updates}, "
                  f"alternating); same actor weights after training: {c['same_weights']}")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump({"results": res, "m5_over_m2": ratio, "baseline": cmp}, fh, indent=2)


if __name__ == "__main__":
    main()
