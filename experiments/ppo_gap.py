"""The PPO-gap ablation of M2: collect ``safeplatoon sweep`` summaries into the
``data/policies/ablation.json`` that ``reproduce`` renders ("Why M2 trails a standard PPO").

Each ``--variant LABEL=DIR[:METHOD[:SEEDS]]`` takes the runs of ``METHOD`` (default m2), optionally
only the comma-separated ``SEEDS``, from the sweep folder ``DIR`` (its ``summary.json``), and
reports their unseen-episode return, time headway and Table I sine headway over the seeds (mean,
95 % Student-t interval, per-seed values). Nothing is trained here.

    PYTHONPATH=src python experiments/ppo_gap.py --variant "paper=runs/paper" \\
        --variant "minibatches 32=runs/abl-mb32" --setup TEXT --finding TEXT --out ablation.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from safeplatoon.evaluation.sweep import t_interval

KEYS = ("unseen_return", "unseen_time_headway", "sine_sin_time_headway", "sine_cos_time_headway",
        "train_return")


def variant(spec: str) -> tuple[str, dict[str, Any]]:
    label, _, rest = spec.partition("=")
    folder, _, tail = rest.partition(":")
    method, _, seeds = tail.partition(":")
    runs = json.loads((Path(folder) / "summary.json").read_text(encoding="utf-8"))["runs"]
    keep = {int(x) for x in seeds.split(",")} if seeds else None
    rows = [r for r in runs if r["method"] == (method or "m2") and (keep is None or r["seed"] in keep)]
    rows.sort(key=lambda r: r["seed"])
    out: dict[str, Any] = {"source": rest, "seeds": [r["seed"] for r in rows]}
    for k in KEYS:
        vals = [float(r[k]) for r in rows]
        mean, lo, hi = t_interval(vals)
        out[k] = {"mean": mean, "ci95": [lo, hi], "values": vals}
    return label, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", action="append", required=True)
    ap.add_argument("--setup", required=True, help="one paragraph: budget, evaluation, what differs")
    ap.add_argument("--finding", default="", help="one paragraph: what the numbers show")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    variants = dict(variant(v) for v in args.variant)
    for name, v in variants.items():
        r = v["unseen_return"]
        print(f"{name:40s} seeds {v['seeds']}: unseen return {r['mean']:.3f} "
              f"[{r['ci95'][0]:.3f}, {r['ci95'][1]:.3f}]  per seed "
              + ", ".join(f"{x:.3f}" for x in r["values"]))
    Path(args.out).write_text(json.dumps({"setup": args.setup, "finding": args.finding, "variants": variants},
                                         indent=1) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
