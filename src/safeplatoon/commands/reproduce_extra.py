"""The parts of ``safeplatoon reproduce`` beyond the paper's single seed (issue 13), assembled by
:func:`extra_finish` from their jobs (:mod:`.reproduce_jobs`), so that the paper's files keep
their bytes:

- every shipped seed of M2-M5 (:mod:`safeplatoon.evaluation.seeds`): each claim in
  ``claims.json`` gains ``per_seed``, ``holds_in`` and ``verdict`` (its seed-0 fields unchanged);
  ``seeds.json`` and ``table_seeds.csv`` hold Table I and the region ratios as mean and 95 % CI
  over the seeds beside the paper's values;
- the extra controllers, as extra rows of every table (``extras.json``, the report) and their own
  figures: the classical CTH-ACC baseline alone and behind each layer, and the robust-mix
  policies ``m2-robust`` / ``m5-robust`` when they are shipped;
- the robust-mix table: M1, the CTH-ACC baseline, M2, M5 and their robust-mix versions on the
  100 unseen training-disturbance episodes and on sine disturbances inside and outside the mix's
  ranges (:data:`~.reproduce_jobs.OUTSIDE_SINES`).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

from ..evaluation.claims import PAPER_REGION_RATIO, PAPER_TABLE, Evidence
from ..evaluation.seeds import SEED_METHODS, across_seeds, seed_evidence_from, seed_statistics, shipped_seeds
from ..io import atomic_open, write_json
from ..marl.policy import shipped_policy_path
from ..methods import REGISTRY


def extra_finish(
    base: Evidence, claims: list[dict[str, Any]], extra: dict[str, Any], robust: dict[str, Any],
    seed_runs: dict[str, Any] | None, seed_areas: dict[str, dict[str, float]] | None, out_dir: Path,
) -> tuple[list[dict[str, Any]], list[str]]:
    """The extra experiments' files from their jobs' results (:mod:`.reproduce_jobs`: ``extra``
    controllers, the ``robust`` table, the extra seeds' case runs and region areas, ``None``
    without extra seeds): write ``extras.json``, ``seeds.json``, ``table_seeds.csv``. Returns the
    claims with their per-seed fields and the report's lines."""
    seeds = shipped_seeds() if seed_runs is not None and seed_areas is not None else {}
    seed_ev = seed_evidence_from(seeds, base, seed_runs or {}, seed_areas or {}) if seeds else {}
    claims = across_seeds(claims, seed_ev)
    stats = seed_statistics({0: base, **seed_ev}, SEED_METHODS)
    write_json(out_dir / "extras.json", {
        "scenario1": {n: m.to_json() for n, m in extra["case1"].items()},
        "scenario2": {n: m.to_json() for n, m in extra["case2"].items()},
        "areas": extra["areas"], "table": extra["table"], "robust": robust})
    write_json(out_dir / "seeds.json", stats)
    with atomic_open(out_dir / "table_seeds.csv") as fh:
        w = csv.writer(fh)
        w.writerow(["method", "n_seeds", "avg_time_headway_mean", "avg_time_headway_ci95_lo",
                    "avg_time_headway_ci95_hi", "avg_time_headway_paper", "aave_mean", "aave_ci95_lo",
                    "aave_ci95_hi", "aave_paper"])
        for m in SEED_METHODS:
            t, a = stats["table"][m]["avg_time_headway"], stats["table"][m]["aave"]
            w.writerow([m, t["n"], *(f"{x:.6f}" for x in (t["mean"], *t["ci95"])),
                        f"{PAPER_TABLE[m]['avg_time_headway']:.2f}",
                        *(f"{x:.6f}" for x in (a["mean"], *a["ci95"])), f"{PAPER_TABLE[m]['aave']:.2f}"])
    lines = _report_lines(claims, stats, extra, robust, out_dir)
    lines += ppo_gap_lines(ablation_path())
    return claims, lines


def ablation_path() -> Path:
    """The shipped PPO-gap ablation (measured by ``safeplatoon sweep``, not rerun by reproduce)."""
    return shipped_policy_path("m2").with_name("ablation.json")


def ppo_gap_lines(path: Path) -> list[str]:
    """The report's "Why M2 trails a standard PPO" paragraph from the shipped ablation file."""
    if not path.is_file():
        return []
    ab = json.loads(path.read_text(encoding="utf-8"))
    L = ["## Why M2 trails a standard PPO\n", ab["setup"] + "\n",
         "| M2 variant | seeds | unseen return, mean [95 % CI] | per seed | unseen TH (s) "
         "| Table I sine TH (s) |",
         "| --- | --- | --- | --- | --- | --- |"]
    for name, v in ab["variants"].items():
        r = v["unseen_return"]
        per = ", ".join(f"{x:.3f}" for x in r["values"])
        th, sine = v["unseen_time_headway"]["mean"], v["sine_sin_time_headway"]["mean"]
        L.append(f"| {name} | {len(r['values'])} | {_ci_text(r, 3)} | {per} | {_f(th)} | {_f(sine)} |")
    L += ["", ab["finding"], ""]
    return L


def _f(x: float, nd: int = 2) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{nd}f}"


def _ci_text(d: dict[str, Any], nd: int = 2) -> str:
    lo, hi = d["ci95"]
    return f"{_f(d['mean'], nd)} [{_f(lo, nd)}, {_f(hi, nd)}]"


def _report_lines(claims: list[dict[str, Any]], stats: dict[str, Any], extra: dict[str, Any], robust: dict,
                  out_dir: Path) -> list[str]:
    areas, table, figs = extra["areas"], extra["table"], extra["figures"]
    n = len(stats["seeds"])
    L = ["## Across seeds\n",
         f"Seeds {stats['seeds']} of M2-M5 (seed 0: the shipped `mX.pt` every number above uses; the "
         "others: `data/policies/seeds/`). M1 is not learned and is the same in every seed. Intervals: "
         "mean and two-sided 95 % Student-t interval over the seeds, `mean +- t(0.975, n-1) s / sqrt(n)`.\n",
         "| claim | verdict | per seed (0, 1, ...) |", "| --- | --- | --- |"]
    for c in claims:
        marks = " ".join("yes" if r["reproduced"] else "no" for r in c["per_seed"])
        L.append(f"| {c['id']} | {c['verdict']} | {marks} |")
    L += ["", f"Table I over {n} seeds (sine `A sin(2 pi t / T)`, A = 2, T = 10):\n",
          "| method | avg time headway (s): paper | mean [95 % CI] | AAVE (m/s): paper | mean [95 % CI] |",
          "| --- | --- | --- | --- | --- |"]
    for m in SEED_METHODS:
        t, a = stats["table"][m]["avg_time_headway"], stats["table"][m]["aave"]
        L.append(f"| {stats['labels'][m]} | {PAPER_TABLE[m]['avg_time_headway']:.2f} | {_ci_text(t)} | "
                 f"{PAPER_TABLE[m]['aave']:.2f} | {_ci_text(a)} |")
    L += ["", "| region ratio M5/M2 | paper | mean [95 % CI] | per seed |", "| --- | --- | --- | --- |"]
    for scen, r in stats["region_ratio"].items():
        L.append(f"| {scen} | {PAPER_REGION_RATIO[scen]:.1f} | {_ci_text(r)} | "
                 + ", ".join(_f(v) for v in r["values"]) + " |")
    L += ["", "## Extra controllers: the CTH-ACC baseline and the robust-mix policies\n",
          "Not in the paper. CTH-ACC: `u = k_s (s - s_0 - T_h v) + k_v (v_prev - v)`, Milanés & Shladover "
          "(2014) gains; robust mix: `--train-mix robust` (policies README).\n",
          "| method | Table I TH (s) | AAVE (m/s) | sine collision | sc. 1 collision | sc. 1 min h (m) | "
          "sc. 2 collision | sc. 2 min h (m) | region sc. 1 | region sc. 2 |",
          "| --- " * 10 + "|"]
    for name in extra["names"]:
        m1, m2 = extra["case1"][name], extra["case2"][name]
        t = table[name]
        L.append(f"| {REGISTRY[name].label} | {_f(t['avg_time_headway'])} | {_f(t['aave'])} "
                 f"| {'yes' if t['collision'] else 'no'} | {'yes' if m1.collision else 'no'} | "
                 f"{_f(m1.min_h)} | {'yes' if m2.collision else 'no'} | {_f(m2.min_h)} | "
                 f"{_f(areas['brake'][name], 1)} | {_f(areas['hdv-accel'][name], 1)} |")
    L.append("")
    L += [f"![{p.stem}]({p.relative_to(out_dir).as_posix()})\n" for p in figs]
    L += ["## Robust-mix policies\n",
          f"{next(iter(robust.values()))['unseen']['episodes']} unseen training-disturbance episodes "
          "(seeds 1001-1010 x 10 envs, quick: 1001-1002; paired) and sines "
          "`A sin|cos(2 pi t / T)` (the mix draws A in [0.5, 3], T in [5, 15] and holds out A = 2, T = 10). "
          "TH: average CAV time headway (s); max s: largest CAV spacing (m); coll: collision.\n"]
    cells = [(r["phase"], r["period"], r["amplitude"]) for r in next(iter(robust.values()))["sine"]]
    L.append("| method | unseen return | unseen TH | " + " | ".join(
        f"{p} A={a:g} T={t:g}: TH / max s / coll" for p, t, a in cells) + " |")
    L.append("| --- " * (3 + len(cells)) + "|")
    for name, r in robust.items():
        u = r["unseen"]
        head = f"| {REGISTRY[name].label} | {u['mean_return']:.3f} | {u['avg_time_headway']:.2f} | "
        L.append(head + " | ".join(
            f"{s['avg_time_headway']:.2f} / {s['max_spacing']:.0f} / {'yes' if s['collision'] else 'no'}"
            for s in r["sine"]) + " |")
    L.append("")
    return L
