"""evaluation.seeds: a seed whose files are the shipped seed-0 policies measures exactly what seed 0
measures (the per-seed path is the same experiment), and the across-seeds fields count right."""

from __future__ import annotations

import math

import pytest
import torch

from safeplatoon.config import build_config
from safeplatoon.evaluation.case_studies import run_case, sine_table
from safeplatoon.evaluation.claims import Evidence, check_claims
from safeplatoon.evaluation.controllers import make_controller
from safeplatoon.evaluation.figures import training_summary
from safeplatoon.evaluation.regions import safety_regions
from safeplatoon.evaluation.seeds import SEED_METHODS, across_seeds, seed_evidence, seed_statistics
from safeplatoon.marl.policy import shipped_log_path, shipped_policy_path
from safeplatoon.methods import get_method


@pytest.mark.slow
def test_seed_copy_of_seed0_measures_the_same() -> None:
    cfg = build_config({"platoon": {"steps": 300}})
    ctrls = {m: make_controller(get_method(m), cfg) for m in ("m1", *SEED_METHODS)}
    grids = {s: (torch.linspace(1, 6, 3, dtype=torch.float64), torch.linspace(1, 8, 3, dtype=torch.float64))
             for s in ("brake", "hdv-accel")}
    case1, case2 = run_case(cfg, "brake", ctrls, 2), run_case(cfg, "hdv-accel", ctrls, 5)
    c1 = {n: case1.metrics(n) for n in ctrls}
    c2 = {n: case2.metrics(n) for n in ctrls}
    areas = {s: {n: r.area for n, r in safety_regions(cfg, ctrls, s, *g).items()} for s, g in grids.items()}
    table = sine_table(cfg, ctrls)
    training = training_summary({m: shipped_log_path(get_method(m)) for m in SEED_METHODS})
    base = Evidence(c1, c2, areas, table, training)
    files = {m: (shipped_policy_path(get_method(m)), shipped_log_path(get_method(m))) for m in SEED_METHODS}
    ev, _ = seed_evidence(cfg, {3: files}, base, grids, (2, 5))
    claims = across_seeds(check_claims(c1, c2, areas, table, training), ev)
    for c in claims:
        s0, s3 = c["per_seed"]
        assert s3["seed"] == 3 and s3["measured"] == s0["measured"], c["id"]
        assert c["holds_in"] == ([2, 2] if c["reproduced"] else [0, 2])
    st = seed_statistics({0: base, **ev}, SEED_METHODS)
    t = st["table"]["m5"]["avg_time_headway"]
    assert t["values"] == [table["m5"]["avg_time_headway"]] * 2 and t["ci95"] == [t["mean"], t["mean"]]
    r = st["region_ratio"]["brake"]
    a = areas["brake"]
    assert r["n"] == 2 and (math.isinf(r["values"][0]) or r["values"][0] == a["m5"] / a["m2"])
