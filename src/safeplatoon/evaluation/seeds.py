"""Every shipped seed of M2-M5 through the paper's experiments, and the claims across seeds.

Shipped seeds (``safeplatoon/data/policies``): seed 0 of ``mX`` is the main ``mX.pt`` (the one
every single-seed number uses), seeds ``k >= 1`` are ``seeds/mX/seed<k>.pt`` with their logs
``seeds/mX/seed<k>.log.csv`` (:func:`shipped_seeds`; how they were trained: the policies README).

:func:`seed_evidence` runs the extra seeds through the same case studies, regions and sine test
as ``reproduce`` (one batched run per experiment for all of them; regions of M2 and M5 only,
:data:`REGION_METHODS`) and builds one
:class:`~safeplatoon.evaluation.claims.Evidence` per seed, M1 shared (it is not learned).
:func:`across_seeds` adds ``per_seed`` and ``holds_in`` to each claim record;
:func:`seed_statistics` gives Table I and the region ratios as mean and 95 % CI over the seeds
(the Student-t interval of :func:`safeplatoon.evaluation.statistics.t_interval`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from importlib import resources
from pathlib import Path
from typing import Any

import torch

from ..config import REGION_SCENARIOS, Config
from ..loop.controllers import Controller
from ..methods import PAPER_LEARNED, REGISTRY
from .case_studies import CaseMetrics, run_case, sine_table
from .claims import Evidence, evaluate_claims
from .controllers import check_checkpoint, make_controller
from .figures import training_summary
from .regions import safety_regions
from .statistics import t_interval

SEED_METHODS: tuple[str, ...] = PAPER_LEARNED  # the learned benchmark methods (registry)
# methods whose safety-guaranteed regions are measured per seed: the region claims and the ratio
# read only M5 and M2 (M1 is the same in every seed); M3/M4's areas are seed 0's only
REGION_METHODS: tuple[str, ...] = ("m2", "m5")


def seeds_dir() -> Path:
    return Path(str(resources.files("safeplatoon") / "data" / "policies" / "seeds"))


def shipped_seeds(root: str | Path | None = None) -> dict[int, dict[str, tuple[Path, Path]]]:
    """``{seed: {method: (policy, log)}}`` of the extra seeds (``k >= 1``) every method has."""
    base = Path(root) if root is not None else seeds_dir()
    found: dict[int, dict[str, tuple[Path, Path]]] = {}
    for m in SEED_METHODS:
        for p in sorted((base / m).glob("seed*.pt")):
            k = p.stem.removeprefix("seed")
            if k.isdigit() and int(k) >= 1:
                found.setdefault(int(k), {})[m] = (p, p.with_name(f"{p.stem}.log.csv"))
    return {k: v for k, v in sorted(found.items()) if set(v) == set(SEED_METHODS)}


def seed_name(method: str, seed: int) -> str:
    return f"{method}/seed{seed}"


SeedFiles = Mapping[int, Mapping[str, tuple[Path, Path]]]


def seed_controllers(cfg: Config, seeds: SeedFiles, methods: Sequence[str] = SEED_METHODS,
                     rows: Mapping[str, str] | None = None) -> dict[str, Controller]:
    """The controllers of ``methods`` for every extra seed, by :func:`seed_name`; ``rows`` maps a
    method to the registry id its seeds' policies run as (a variant with another barrier that
    runs the method's policy: ``m5 -> m5-jerk``), default the method itself."""
    ids = rows or {}
    return {seed_name(m, k): make_controller(REGISTRY[ids.get(m, m)], cfg, check_checkpoint(str(files[m][0])))
            for k, files in seeds.items() for m in methods}


def seed_case_runs(cfg: Config, seeds: SeedFiles, focus: tuple[int, int]) -> dict[str, Any]:
    """The case studies (``focus``: the focus vehicles of scenarios 1 and 2) and the sine table of
    every extra seed, one batched run per experiment: ``{"case1": {name: CaseMetrics}, "case2":
    ..., "table": {name: row}}`` keyed by :func:`seed_name`."""
    ctrls = seed_controllers(cfg, seeds)
    c1 = run_case(cfg, "brake", ctrls, focus=focus[0])
    c2 = run_case(cfg, "hdv-accel", ctrls, focus=focus[1])
    return {"case1": {n: c1.metrics(n) for n in c1.names}, "case2": {n: c2.metrics(n) for n in c2.names},
            "table": sine_table(cfg, ctrls)}


def seed_region_areas(cfg: Config, seeds: SeedFiles, scenario: str, magnitudes: torch.Tensor,
                      durations: torch.Tensor) -> dict[str, float]:
    """Region areas of one scenario for the methods a claim or the ratio reads (M2, M5:
    :data:`REGION_METHODS`; they dominate the cost) of every extra seed, by :func:`seed_name`."""
    ctrls = {n: c for n, c in seed_controllers(cfg, seeds).items() if n.split("/")[0] in REGION_METHODS}
    return {n: r.area for n, r in safety_regions(cfg, ctrls, scenario, magnitudes, durations).items()}


def seed_evidence_from(
    seeds: SeedFiles, base: Evidence, runs: Mapping[str, Any], areas: Mapping[str, Mapping[str, float]],
) -> dict[int, Evidence]:
    """One :class:`Evidence` per extra seed from :func:`seed_case_runs` and, per scenario,
    :func:`seed_region_areas`; M1 (and M3/M4's areas) from ``base``, the seed-0 evidence."""
    out: dict[int, Evidence] = {}
    for k, files in seeds.items():
        def pick(src: Mapping[str, Any], dflt: Mapping[str, Any], methods: Sequence[str] = SEED_METHODS,
                 k: int = k) -> dict[str, Any]:
            return {**{n: v for n, v in dflt.items() if n not in SEED_METHODS},
                    **{m: src[seed_name(m, k)] for m in methods}}

        case1: dict[str, CaseMetrics] = pick(runs["case1"], base.case1)
        case2: dict[str, CaseMetrics] = pick(runs["case2"], base.case2)
        logs = {m: files[m][1] for m in SEED_METHODS}
        training = training_summary(logs) if base.training is not None else None
        out[k] = Evidence(case1, case2, {s: pick(a, base.areas[s], REGION_METHODS) for s, a in areas.items()},
                          pick(runs["table"], base.table), training)
    return out


def seed_evidence(
    cfg: Config, seeds: SeedFiles, base: Evidence,
    magnitudes: Mapping[str, tuple[torch.Tensor, torch.Tensor]], focus: tuple[int, int],
) -> tuple[dict[int, Evidence], dict[str, Any]]:
    """One :class:`Evidence` per extra seed (M1 from ``base``, the seed-0 evidence) and the raw
    per-seed measurements (case metrics, areas, table rows). ``magnitudes[scen] = (mags, durs)``
    of the region grids; ``focus``: the focus vehicles of scenarios 1 and 2. The three parts
    (:func:`seed_case_runs`, :func:`seed_region_areas`, :func:`seed_evidence_from`) in one call."""
    if not seeds:
        return {}, {}
    runs = seed_case_runs(cfg, seeds, focus)
    areas = {scen: seed_region_areas(cfg, seeds, scen, mg, du) for scen, (mg, du) in magnitudes.items()}
    return seed_evidence_from(seeds, base, runs, areas), {"areas": areas, "table": runs["table"]}


def across_seeds(claims: list[dict[str, Any]], evidence: Mapping[int, Evidence]) -> list[dict[str, Any]]:
    """Each seed-0 claim record with ``per_seed`` (``{seed, measured, reproduced}``, seed 0 first)
    and ``holds_in`` ``[k, n]`` added, and ``verdict`` "holds in k of n seeds"; the seed-0 fields
    stay as they were."""
    per: dict[int, dict[str, Any]] = {k: {r.id: r for r in evaluate_claims(ev)} for k, ev in evidence.items()}
    out = []
    for c in claims:
        rows = [{"seed": 0, "measured": c["measured"], "reproduced": c["reproduced"]}]
        for k, res in per.items():
            r = res.get(c["id"])
            if r is not None:
                rows.append({"seed": k, "measured": r.measured, "reproduced": r.reproduced})
        n_ok = sum(bool(r["reproduced"]) for r in rows)
        out.append({**c, "per_seed": rows, "holds_in": [n_ok, len(rows)],
                    "verdict": f"holds in {n_ok} of {len(rows)} seeds"})
    return out


def _ci(vals: Sequence[float]) -> dict[str, Any]:
    mean, lo, hi = t_interval(vals)
    return {"mean": mean, "ci95": [lo, hi], "n": len(vals), "values": list(vals)}


def seed_statistics(evidence: Mapping[int, Evidence], methods: Sequence[str]) -> dict[str, Any]:
    """Table I (average time headway, AAVE) and the M5/M2 region ratios over the seeds (``evidence``
    holds every seed, 0 included): per method mean, 95 % CI, n and the per-seed values."""
    ks = sorted(evidence)
    table = {m: {q: _ci([float(evidence[k].table[m][q]) for k in ks]) for q in ("avg_time_headway", "aave")}
             for m in methods}
    ratios = {}
    for scen in REGION_SCENARIOS:
        vals = []
        for k in ks:
            a = evidence[k].areas[scen]
            vals.append(a["m5"] / a["m2"] if a["m2"] > 0 else float("inf"))
        ratios[scen] = _ci(vals)
    return {"seeds": ks, "table": table, "region_ratio": ratios,
            "labels": {m: REGISTRY[m].label for m in methods}}
