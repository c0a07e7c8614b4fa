"""Does a learned CAV follow the platoon at another cruise speed, and what does the candidate
MAPPO recipe cost? Measures the ``mappo.preset`` / ``mappo.observation`` options (nothing is
trained here; train the policies first with ``safeplatoon train`` or ``sweep``).

``eval``: for each ``--policy LABEL=PATH[:PRESET[/OBSERVATION]]`` (the ``mappo.preset`` and
``mappo.observation`` the policy was trained with, default ``paper``), the sweep's
evaluation (:func:`safeplatoon.evaluation.sweep.evaluate_policy`: mean return on the 100 unseen
training-disturbance episodes, seeds 1001-1010 x 10 envs, and the Table I sine under both
readings), then ``safeplatoon simulate --scenario replay --trace T`` for every ``--trace T``
(``--trace scenario:NAME`` runs the head-velocity profile ``NAME`` instead, e.g. ``cruise-down``)
(collision, first collision time, the CAVs' mean time headway over the last ``--tail`` seconds
before the end or the first collision, and the largest CAV spacing). ``--write-traces DIR``
writes the two cruise-speed ramps used in the report (15 m/s held 10 s, then -3 / +3 m/s at
1 m/s^2, then held to 100 s).

``time``: seconds (wall and process CPU) per update of a ``paper`` and a ``candidate`` trainer of
each ``--methods`` item, built side by side and timed update by update alternately (same load),
split into collection and PPO update, after one warm-up update each.

    PYTHONPATH=src python experiments/cruise_speed.py eval --policy paper-s0=src/.../m2.pt \\
        --policy cand-s0=runs/b_s0/policy.pt:candidate --trace ramp_down.csv --json out.json
    PYTHONPATH=src python experiments/cruise_speed.py time --methods m2,m5 --updates 3
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from safeplatoon.config import build_config
from safeplatoon.evaluation.sweep import evaluate_policy
from safeplatoon.marl.mappo import MAPPOTrainer, reproducible
from safeplatoon.methods import M2, resolve_method


def write_traces(folder: Path, v_star: float = 15.0, delta: float = 3.0, rate: float = 1.0,
                 start: float = 10.0, end: float = 100.0, dt: float = 0.1) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for name, sign in (("down", -1.0), ("up", 1.0)):
        p = folder / f"ramp_{name}.csv"
        rows = ["t,v"]
        for k in range(round(end / dt) + 1):
            t = k * dt
            rows.append(f"{t:.1f},{v_star + sign * min(max(t - start, 0.0) * rate, delta):.4f}")
        p.write_text("\n".join(rows) + "\n", encoding="utf-8")
        out.append(p)
    return out


def mappo_section(spec: str) -> dict[str, str]:
    """``PRESET[/OBSERVATION]`` -> the ``mappo`` section the policy was trained with."""
    preset, _, obs = spec.partition("/")
    return {"preset": preset or "paper", **({"observation": obs} if obs else {})}


def replay(path: str, preset: str, trace: str, tail_s: float, cavs: tuple[int, ...]) -> dict[str, Any]:
    """``trace``: a velocity trace file (``--scenario replay``) or ``scenario:NAME`` (a profile)."""
    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "cfg.yaml"
        cfg.write_text("mappo:\n" + "".join(f"  {k}: {v}\n" for k, v in mappo_section(preset).items()),
                       encoding="utf-8")
        out = Path(tmp) / "sim"
        scen = (["--scenario", trace.partition(":")[2]] if trace.startswith("scenario:")
                else ["--scenario", "replay", "--trace", trace])
        cmd = [sys.executable, "-m", "safeplatoon", "simulate", *scen,
               "--controller", "m2", "--checkpoint", path, "--config", str(cfg), "--out", str(out)]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        met = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
        rows = list(csv.DictReader((out / "trajectory.csv").open(encoding="utf-8")))
    t_end = max(float(r["t"]) for r in rows)
    if met["collision"]:  # headways after a collision mean nothing: up to the first one
        t_end = float(met["first_collision_time"]) - 0.1
        rows = [r for r in rows if float(r["t"]) <= t_end]
    cav_rows = [r for r in rows if int(r["vehicle"]) in cavs and r["s"] != ""]
    tail = [float(r["s"]) / max(float(r["v"]), 0.1) for r in cav_rows if float(r["t"]) >= t_end - tail_s]
    return {"collision": met["collision"], "first_collision_time": met.get("first_collision_time"),
            "avg_time_headway": met["avg_time_headway"], "tail_time_headway": sum(tail) / len(tail),
            "max_cav_spacing": max(float(r["s"]) for r in cav_rows)}


def cmd_eval(args: argparse.Namespace) -> dict[str, Any]:
    res: dict[str, Any] = {}
    for spec in args.policy:
        label, _, rest = spec.partition("=")
        path, _, preset = rest.partition(":")
        preset = preset or "paper"
        cfg = build_config({"mappo": mappo_section(preset)})
        r: dict[str, Any] = {"path": path, "preset": preset, **evaluate_policy(cfg, M2, path)}
        for tr in args.trace:
            key = tr.partition(":")[2] if tr.startswith("scenario:") else f"replay_{Path(tr).stem}"
            r[key] = replay(path, preset, tr, args.tail, tuple(cfg.platoon.cavs))
        res[label] = r
        print(label, json.dumps(r), flush=True)
    return res


def cmd_time(args: argparse.Namespace) -> dict[str, Any]:
    res: dict[str, Any] = {}
    for method in args.methods.split(","):
        trs = {}
        with reproducible(1):
            for preset in ("paper", "candidate"):
                cfg = build_config({"mappo": {"preset": preset, "tensorboard": False}})
                trs[preset] = MAPPOTrainer(cfg, cfg.mappo, resolve_method(method), 0)
                trs[preset].iterate()  # warm-up (JIT, caches)
            acc = {p: {"collect_wall": 0.0, "update_wall": 0.0, "collect_cpu": 0.0, "update_cpu": 0.0}
                   for p in trs}
            for _ in range(args.updates):
                for p, tr in trs.items():
                    w, c = time.perf_counter(), time.process_time()
                    buf, _ = tr.collect()
                    w1, c1 = time.perf_counter(), time.process_time()
                    tr.ppo_update(buf)
                    tr.update += 1
                    a = acc[p]
                    a["collect_wall"] += w1 - w
                    a["collect_cpu"] += c1 - c
                    a["update_wall"] += time.perf_counter() - w1
                    a["update_cpu"] += time.process_time() - c1
        per = {p: {k: v / args.updates for k, v in a.items()} for p, a in acc.items()}
        tot = {p: {"wall": a["collect_wall"] + a["update_wall"], "cpu": a["collect_cpu"] + a["update_cpu"]}
               for p, a in per.items()}
        res[method] = {"per_update_s": per, "ratio_wall": tot["candidate"]["wall"] / tot["paper"]["wall"],
                       "ratio_cpu": tot["candidate"]["cpu"] / tot["paper"]["cpu"]}
        print(method, json.dumps(res[method]), flush=True)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("eval")
    e.add_argument("--policy", action="append", default=[])
    e.add_argument("--trace", action="append", default=[])
    e.add_argument("--write-traces", default=None)
    e.add_argument("--tail", type=float, default=50.0, help="seconds at the end for the tail headway")
    t = sub.add_parser("time")
    t.add_argument("--methods", default="m2,m5")
    t.add_argument("--updates", type=int, default=3)
    for p in (e, t):
        p.add_argument("--json", default=None)
    args = ap.parse_args()
    if args.cmd == "eval" and args.write_traces:
        args.trace += [str(p) for p in write_traces(Path(args.write_traces))]
    res = cmd_eval(args) if args.cmd == "eval" else cmd_time(args)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
