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

``--presets`` times M5 under the paper's MAPPO settings (``mappo.preset: paper``, 4 minibatches x
10 epochs = 40 gradient steps per update) and under ``mappo.preset: candidate`` (32 minibatches x
10 epochs = 320 steps, relative observation), update by update alternately in one process, in CPU
seconds (user + sys of the process: the machine is shared, wall times are not comparable) and
prints candidate / paper per update and for the paper's full budget (warm-up included); target
<= 2x. With ``--presets-before REV`` the package at ``REV`` runs the same two presets in the same
rounds (the ratio before and after a change, one run); ``--fused-adam`` adds the candidate with
``mappo.adam_fused`` (torch's fused Adam kernel: other rounding, so not the default). Then one
profiled update of each preset
says where the time goes: rollout vs update, and inside the update minibatch gathering, the
actor and critic forward, the safety layer's forward, the backward pass (and the QP's share of
it), the optimiser, the gradient norms and clip with the finiteness checks (cProfile cumulative
times: the profiler inflates small calls, read the shares, not the seconds).

With ``--envs-list 16,32,64`` M2 and M5 are also timed at each of those environment counts,
alternating method by method in the same run, with the ratio of env-steps/s to the default's
(16). More environments per batched step amortise the per-step overheads, but they change the
trajectories and so the trained weights: it is not the default (the shipped policies must stay
what the code produces); this reports what it would give. ``--sweep DIR`` prints the wall time
of a finished ``safeplatoon sweep`` (``DIR/summary.json``) and the sum of its runs' training times.

    .venv/bin/python benchmarks/train_speed.py [--updates 4] [--envs 8] [--threads 1] [--json F]
        [--baseline REV] [--envs-list 16,32,64] [--sweep DIR]
        [--presets [--presets-before REV] [--method m5] [--fused-adam]]
"""

from __future__ import annotations

import argparse
import cProfile
import json
import pstats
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


def _preset_trainer(pkg: ModuleType | None, method: str, preset: str, threads: int) -> Any:
    """A trainer of the working tree's package (``pkg`` None) or of ``pkg`` with ``mappo.preset``
    (``"candidate+fused"``: the candidate with ``mappo.adam_fused``)."""
    name, _, extra = preset.partition("+")
    over = {"tensorboard": False, "threads": threads, "preset": name,
            **({"adam_fused": True} if extra else {})}
    if pkg is None:
        cfg = build_config({"mappo": over})
        return MAPPOTrainer(cfg, cfg.mappo, get_method(method), 0)
    cfg = baseline_module(pkg, "config").build_config({"mappo": over})
    methods = baseline_module(pkg, "methods")
    return baseline_module(pkg, "marl.mappo").MAPPOTrainer(cfg, cfg.mappo, methods.get_method(method), 0)


def _cpu_update(tr: Any) -> tuple[float, float]:
    """CPU seconds (user + sys of this process) of one rollout and of one PPO update."""
    c0 = time.process_time()
    buf, _ = tr.collect()
    c1 = time.process_time()
    tr.ppo_update(buf)
    tr.update += 1
    return c1 - c0, time.process_time() - c1


# cProfile entries whose cumulative time each part of an update is (file suffix, function name)
_PARTS: tuple[tuple[str, tuple[tuple[str, str], ...]], ...] = (
    ("prepare (critic pass, GAE, normalisation)", (("marl/mappo.py", "prepare"),)),
    ("minibatch gathering", (("marl/buffer.py", "minibatch"),)),
    ("actor + critic forward", (("marl/networks.py", "forward"),)),
    ("safety layer forward (QP solve)", (("marl/safety_head.py", "forward"),)),
    ("backward (all)", (("torch/autograd/__init__.py", "backward"),)),
    ("  of it: QP backward", (("qp/layer.py", "backward"),)),
    ("optimiser (Adam steps)", (("torch/optim/optimizer.py", "wrapper"),)),
    ("gradient norms, clip, finiteness", (("marl/mappo.py", "_grad_norm"), ("marl/mappo.py", "_nonfinite"),
                                          ("nn/utils/clip_grad.py", "clip_grads_with_norm_"),
                                          ("nn/utils/clip_grad.py", "clip_grad_norm_"))),
)


def where_time_goes(method: str, preset: str, threads: int) -> dict[str, float]:
    """cProfile cumulative seconds of one rollout, one update and the parts of the update."""
    with reproducible(threads):
        tr = _preset_trainer(None, method, preset, threads)
        tr.iterate()
        prof = cProfile.Profile()
        prof.enable()
        buf, _ = tr.collect()
        tr.ppo_update(buf)
        prof.disable()
    st = pstats.Stats(prof).stats  # type: ignore[attr-defined]

    def cum(keys: tuple[tuple[str, str], ...]) -> float:
        return sum(v[3] for (f, _, name), v in st.items()
                   if any(f.replace("\\", "/").endswith(suf) and name == fn for suf, fn in keys))

    out = {"rollout": cum((("marl/mappo.py", "collect"),)), "update": cum((("marl/mappo.py", "ppo_update"),))}
    for label, keys in _PARTS:
        out[label] = cum(keys)
    return out


def presets(method: str, updates: int, threads: int, before: str | None,
            fused: bool = False) -> dict[str, Any]:
    """CPU seconds per update of the paper and the candidate preset (and, with ``before``, of the
    package at that revision; with ``fused``, of the candidate with fused Adam), alternating
    update by update in one process."""
    base = load_baseline(before) if before else None
    keys = [("new", "paper"), ("new", "candidate")] + ([("new", "candidate+fused")] if fused else []) + (
        [("before", "paper"), ("before", "candidate")] if base else [])
    with reproducible(threads):
        trs, warm = {}, {}
        for k in keys:
            c0 = time.process_time()
            trs[k] = _preset_trainer(base if k[0] == "before" else None, method, k[1], threads)
            trs[k].iterate()  # warm-up: JIT compilation and caches
            warm[k] = time.process_time() - c0
        secs: dict[tuple[str, str], list[tuple[float, float]]] = {k: [] for k in keys}
        for _ in range(updates):
            for k in keys:
                secs[k].append(_cpu_update(trs[k]))
    cfg = build_config({"mappo": {"preset": "paper"}})
    n_upd = cfg.mappo.num_updates(cfg.platoon.steps)
    rows: dict[str, dict[str, float]] = {}
    for k in keys:
        col = statistics.median(c for c, _ in secs[k])
        upd = statistics.median(u for _, u in secs[k])
        rows[f"{k[0]}/{k[1]}"] = {
            "collect_cpu_s": col, "update_cpu_s": upd, "per_update_cpu_s": col + upd, "warmup_cpu_s": warm[k],
            "full_budget_cpu_min": (n_upd * (col + upd) + warm[k]) / 60}
    print(f"\n{method.upper()} at the paper budget ({n_upd} updates of {cfg.mappo.batch_size} transitions), "
          f"CPU seconds (user+sys), median of {updates} alternating updates, threads={threads}")
    for name, r in rows.items():
        print(f"  {name:17s} rollout {r['collect_cpu_s']:.3f} s + update {r['update_cpu_s']:.3f} s = "
              f"{r['per_update_cpu_s']:.3f} s / update; full budget ~ {r['full_budget_cpu_min']:.1f} CPU-min")
    ratios = {}
    for tag in ("before", "new"):
        if f"{tag}/paper" in rows:
            p, c = rows[f"{tag}/paper"], rows[f"{tag}/candidate"]
            ratios[tag] = {"per_update": c["per_update_cpu_s"] / p["per_update_cpu_s"],
                           "update_only": c["update_cpu_s"] / p["update_cpu_s"],
                           "full_budget": c["full_budget_cpu_min"] / p["full_budget_cpu_min"]}
            label = f"git {before}" if tag == "before" else "working tree"
            print(f"  candidate / paper ({label}): {ratios[tag]['full_budget']:.2f}x full budget, "
                  f"{ratios[tag]['per_update']:.2f}x per update, {ratios[tag]['update_only']:.2f}x "
                  "PPO update alone (target <= 2x full budget)")
    if "new/candidate+fused" in rows:
        f, p = rows["new/candidate+fused"], rows["new/paper"]
        ratios["new_fused"] = {"per_update": f["per_update_cpu_s"] / p["per_update_cpu_s"],
                               "update_only": f["update_cpu_s"] / p["update_cpu_s"],
                               "full_budget": f["full_budget_cpu_min"] / p["full_budget_cpu_min"]}
        rf = ratios["new_fused"]
        print(f"  candidate with mappo.adam_fused / paper (working tree; other rounding, not the default): "
              f"{rf['per_update']:.2f}x per update, {rf['update_only']:.2f}x PPO update alone")
    # Both presets make the same passes over the data (10 epochs of 2048 transitions) and differ in
    # the number of gradient steps, so U = steps x c + D: c is the fixed cost of one gradient step
    # (forward, backward and optimiser calls, whatever the minibatch size), D the work per sample.
    new_p, new_c = rows["new/paper"], rows["new/candidate"]
    cfg_c = build_config({"mappo": {"preset": "candidate"}}).mappo
    k_p, k_c = cfg.mappo.epochs * cfg.mappo.minibatches, cfg_c.epochs * cfg_c.minibatches
    c = (new_c["update_cpu_s"] - new_p["update_cpu_s"]) / (k_c - k_p)
    D = new_p["update_cpu_s"] - k_p * c
    R = (new_p["collect_cpu_s"] + new_c["collect_cpu_s"]) / 2
    c_max = (R + D) / (k_c - 2 * k_p)  # (R + k_c c + D) <= 2 (R + k_p c + D)
    print(f"  fixed cost per gradient step c = {c * 1e3:.2f} ms ({k_p} vs {k_c} steps per update), "
          f"per-sample work D = {D:.3f} s per update; 2x needs c <= {c_max * 1e3:.2f} ms")
    parts = {p: where_time_goes(method, p, threads) for p in ("paper", "candidate")}
    print("\nwhere the time goes (cProfile cumulative s of one rollout + one update; the profiler "
          "inflates small calls)")
    print(f"  {'':42s} {'paper':>8s} {'candidate':>10s}")
    for label in parts["paper"]:
        a, b = parts["paper"][label], parts["candidate"][label]
        ref_a = parts["paper"]["update"] if label not in ("rollout", "update") else 1.0
        ref_b = parts["candidate"]["update"] if label not in ("rollout", "update") else 1.0
        share = ("" if label in ("rollout", "update")
                 else f"   ({a / ref_a:4.0%} / {b / ref_b:4.0%} of the update)")
        print(f"  {label:42s} {a:8.3f} {b:10.3f}{share}")
    return {"method": method, "rows": rows, "ratios": ratios, "step_cost_s": c, "step_cost_for_2x_s": c_max,
            "profile": parts}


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
    ap.add_argument("--presets", action="store_true",
                    help="only time the paper vs the candidate MAPPO preset (CPU s, one run); profile")
    ap.add_argument("--presets-before", default=None,
                    help="with --presets: also time the package at this git revision")
    ap.add_argument("--method", default="m5", help="with --presets: the method (default m5)")
    ap.add_argument("--fused-adam", action="store_true",
                    help="with --presets: also time the candidate with mappo.adam_fused")
    args = ap.parse_args()
    if args.presets:
        res = presets(args.method, args.updates, args.threads, args.presets_before, args.fused_adam)
        if args.json:
            with open(args.json, "w", encoding="utf-8") as fh:
                json.dump(res, fh, indent=2)
        return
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
