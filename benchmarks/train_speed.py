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

With ``--envs-list 16,32,64`` M2 and M5 are also timed at each of those environment counts,
alternating method by method in the same run, with the ratio of env-steps/s to the default's
(16). More environments per batched step amortise the per-step overheads, but they change the
trajectories and so the trained weights: it is not the default (the shipped policies must stay
what the code produces); this reports what it would give. ``--sweep DIR`` prints the wall time
of a finished ``safeplatoon sweep`` (``DIR/summary.json``) and the sum of its runs' training times.

    .venv/bin/python benchmarks/train_speed.py [--updates 4] [--envs 8] [--threads 1] [--json F]
        [--baseline REV] [--envs-list 16,32,64] [--sweep DIR]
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
from safeplatoon.methods import get_method
from safeplatoon.runtime.threads import describe


def measure(method: str, updates: int, envs: int | None, threads: int) -> dict[str, float]:
    over = {"tensorboard": False, "threads": threads, **({"envs": envs} if envs else {})}
    cfg = build_config({"mappo": over})
    mc = cfg.mappo
    with reproducible(mc.threads):
        t0 = time.perf_counter()
        tr = MAPPOTrainer(cfg, mc, get_method(method), 0)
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
        tr = MAPPOTrainer(cfg, cfg.mappo, get_method(method), 0)
    else:
        cfg = baseline_module(pkg, "config").build_config({"mappo": over})
        marl = baseline_module(pkg, "marl")  # revisions before the typed config had mappo_config()
        mc = marl.mappo_config(cfg) if hasattr(marl, "mappo_config") else cfg.mappo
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
    ap.add_argument("--envs-list", default=None, help="also time M2/M5 at these env counts, e.g. 16,32,64")
    ap.add_argument("--sweep", default=None, help="a finished sweep folder: print its wall time")
    args = ap.parse_args()
    if args.sweep:
        sweep_wall(Path(args.sweep))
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
    scaling = envs_scaling([int(x) for x in args.envs_list.split(",")], args.updates, args.threads) \
        if args.envs_list else []
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump({"results": res, "m5_over_m2": ratio, "baseline": cmp, "envs_scaling": scaling}, fh,
                      indent=2)


def envs_scaling(envs: list[int], updates: int, threads: int) -> list[dict[str, Any]]:
    """env-steps/s of M2 and M5 at each env count (rounds alternate over the settings), and the
    ratios to the first count and M5 / M2 per step."""
    keys = [(m, e) for e in envs for m in ("m2", "m5")]
    secs: dict[tuple[str, int], list[float]] = {k: [] for k in keys}
    with reproducible(threads):
        trs = {k: _trainer(None, k[0], k[1], threads) for k in keys}
        for _ in range(updates):
            for k in keys:
                secs[k].append(_one_update(trs[k]))
    rows = []
    for e in envs:
        sps = {m: 2048 / statistics.median(secs[(m, e)]) for m in ("m2", "m5")}
        rows.append({"envs": e, "m2_env_steps_per_s": sps["m2"], "m5_env_steps_per_s": sps["m5"],
                     "m5_over_m2": sps["m2"] / sps["m5"]})
    base = rows[0]
    print("\nenvironments per batched step (changes the trained weights: not the default; "
          f"median of {updates})")
    for r in rows:
        m2, m5 = r["m2_env_steps_per_s"], r["m5_env_steps_per_s"]
        print(f"envs={r['envs']:4d}: M2 {m2:7.0f} env-steps/s ({m2 / base['m2_env_steps_per_s']:.2f}x), "
              f"M5 {m5:7.0f} ({m5 / base['m5_env_steps_per_s']:.2f}x), "
              f"M5 / M2 per step {r['m5_over_m2']:.2f}x")
    return rows


def sweep_wall(root: Path) -> None:
    """Wall time of a sweep (summary.json) and the sum of its runs' training wall times."""
    s = json.loads((root / "summary.json").read_text(encoding="utf-8"))
    runs = s["runs"]
    total = sum(r.get("train_wall_s", 0.0) for r in runs)
    print(f"sweep {root}: {len(runs)} runs ({', '.join(s['methods'])} x seeds {s['seeds']}), wall "
          f"{s.get('wall_s', float('nan')) / 60:.1f} min (this invocation; {s.get('skipped', 0)} skipped), "
          f"sum of training times {total / 60:.1f} min -> "
          f"{total / max(s.get('wall_s', 1), 1):.2f} runs at once")


if __name__ == "__main__":
    main()
