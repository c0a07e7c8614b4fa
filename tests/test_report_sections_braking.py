"""The braking section of the report (:mod:`safeplatoon.report.sections.braking`): its declared
claims, checked first on made-up evidence (each verdict follows its test; short key numbers), then
on real evidence from the shipped ``m4``/``m5`` and ``m4-braking``/``m5-braking`` policies, whose
verdicts and numbers must be those of the full ``reproduce`` run (``claims.json``; README: zero
relaxed steps and CAV ``h >= 0`` for the variants in scenario 1, every held-out case and every
brake-grid cell, the brake region 625/625 vs M5's 280, 342 vs 430 safe cells in scenario 2 and no
larger gap, 20.29 vs 20.53 m).

The case studies of the four are simulated here; the region grids (``tests/data/shipped/regions.json``,
of which ``test_data_results`` re-simulates cells), the held-out braking runs and the equilibrium
gap (``braking_cases.json``: the full run's ``cases.json`` records; six 1000-step runs of four
layered controllers, minutes of CPU, too slow to repeat here) are the full run's measurements.
Tolerance 1e-6 on every float (deterministic runs), exact on counts and verdicts. The runs'
helpers (:mod:`safeplatoon.evaluation.braking`) are tested in ``tests/test_evaluation_braking.py``.
"""

from __future__ import annotations

import json
import re
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from safeplatoon.config import Config, build_config
from safeplatoon.evaluation import braking as bk
from safeplatoon.evaluation.case_studies import CaseMetrics, run_case
from safeplatoon.evaluation.controllers import make_controller
from safeplatoon.evaluation.figures import training_summary
from safeplatoon.marl.policy import shipped_log_path
from safeplatoon.methods import get_method
from safeplatoon.report.reproduction import SECTIONS
from safeplatoon.report.section import ClaimRecord
from safeplatoon.report.sections import braking as brk

DATA = Path(__file__).parent / "data" / "shipped"
FOUR = ("m4", "m4-braking", "m5", "m5-braking")
FLOAT = re.compile(r"-?\d+\.(\d+)")


# ----------------------------------------------------------------------------- made-up evidence


def _case(relaxed: float, cav_min_h: float) -> CaseMetrics:
    return CaseMetrics(
        False,
        False,
        None,
        5.0,
        0.5,
        True,
        1.2,
        2.0,
        -1.0,
        2,
        0.5,
        5.0,
        {"relaxed_steps": relaxed, "cav_min_h": cav_min_h},
    )


def _grid(safe: list[int], relaxed: float = 0.0, cav_min_h: float | None = 0.1) -> brk.Grid:
    return brk.Grid(
        tuple(safe),
        (relaxed,) * len(safe),
        None if cav_min_h is None else (cav_min_h,) * len(safe),
        sum(safe),
        len(safe),
    )


def _braking_evidence() -> brk.BrakingEvidence:
    cases = {
        m: _case(0.0 if m.endswith("braking") else 28.0, 0.1 if m.endswith("braking") else -0.59)
        for m in brk.FOUR
    }
    row = brk.HeldOutRow(0.0, 0.2, 0.1, False)
    held = {
        "head brakes 5 m/s^2 for 8 s": {
            m: row if m.endswith("braking") else replace(row, relaxed_steps=3.0) for m in brk.FOUR
        }
    }
    grids = {
        "brake": {
            "m1": _grid([1, 1, 1, 1], cav_min_h=None),
            "m4": _grid([1, 0, 0, 0], 2.0, None),
            "m5": _grid([1, 0, 0, 0], 2.0, None),
            "m4-braking": _grid([1, 1, 1, 0]),
            "m5-braking": _grid([1, 1, 1, 1]),
        },
        "hdv-accel": {"m5": _grid([1, 1, 0, 0], cav_min_h=None), "m5-braking": _grid([1, 0, 1, 0])},
    }
    gap = {m: brk.Gap(20.0 + (m == "m5"), 1.3, 2.0, -1.0) for m in brk.FOUR}
    training = {v: {"converged": True} for v in brk.VARIANTS}
    return brk.BrakingEvidence(cases, cases, held, grids, gap, training)


def _verdicts(ev: brk.BrakingEvidence) -> dict[str, tuple[bool, bool]]:
    return {c.id: (r.reproduced, r.evaluated) for c in brk.CLAIMS if c.applies(ev) for r in [c.check(ev)]}


def test_braking_claims_are_checked_on_their_evidence() -> None:
    ev = _braking_evidence()
    v = _verdicts(ev)
    assert v == {
        "braking_sc1_no_relaxation": (True, True),
        "braking_held_out_no_relaxation": (True, True),
        "braking_brake_grid_no_relaxation": (True, True),
        "braking_brake_region_near_full": (True, True),
        "braking_sc2_no_cells_lost": (False, True),
        "braking_equilibrium_gap_price": (False, True),
        "braking_training_converges": (True, True),
    }
    sc2 = next(c for c in brk.CLAIMS if c.id == "braking_sc2_no_cells_lost").check(ev)
    assert sc2.measured == {"m5_safe_cells": 2, "m5_braking_safe_cells": 2, "lost": 1, "gained": 1}
    # one relaxed step of M5-braking in scenario 1, one failing grid cell: those claims fail
    bad1 = dict(ev.case1, **{"m5-braking": _case(1.0, 0.1)})
    grids = {**ev.grids, "brake": {**ev.grids["brake"], "m5-braking": _grid([1, 1, 1, 1], cav_min_h=-0.01)}}
    v2 = _verdicts(replace(ev, case1=bad1, grids=grids))
    assert v2["braking_sc1_no_relaxation"] == (False, True)
    assert v2["braking_brake_grid_no_relaxation"] == (False, True)
    # without the grids the grid claims are not evaluated; without training logs no training claim
    v3 = _verdicts(replace(ev, grids={}, training=None))
    assert v3["braking_brake_grid_no_relaxation"] == (False, False)
    assert v3["braking_brake_region_near_full"] == (False, False)
    assert "braking_training_converges" not in v3


def test_braking_key_numbers_are_short() -> None:
    ev = _braking_evidence()
    sec = SECTIONS["braking"]
    for c in brk.CLAIMS:
        rec = ClaimRecord.of(c.check(ev), "braking")
        text = sec.key_number(rec)
        assert text and "{" not in text, (c.id, text)
        assert all(len(d) <= 3 for d in FLOAT.findall(text)), (c.id, text)


# ----------------------------------------------------------------------------- real evidence

# claims.json of the full run: verdict of every braking claim
VERDICTS = {
    "braking_sc1_no_relaxation": True,
    "braking_held_out_no_relaxation": True,
    "braking_brake_grid_no_relaxation": True,
    "braking_brake_region_near_full": True,
    "braking_sc2_no_cells_lost": False,
    "braking_equilibrium_gap_price": False,
    "braking_training_converges": True,
}


# claims.json "measured" of the claims whose evidence is simulated here
MEASURED: dict[str, dict[str, Any]] = {
    "braking_sc1_no_relaxation": {
        "m4-braking_relaxed_steps": 0.0, "m4-braking_cav_min_h": 1.4665522130030695e-09,
        "m5-braking_relaxed_steps": 0.0, "m5-braking_cav_min_h": 8.440173004942153e-10,
        "m4_relaxed_steps": 28.0, "m4_cav_min_h": -0.5967694410255244,
        "m5_relaxed_steps": 28.0, "m5_cav_min_h": -0.5946636671071723},
    "braking_brake_grid_no_relaxation": {
        "cells": 625, "relaxed_steps_total": {"m4-braking": 0.0, "m5-braking": 0.0},
        "cav_min_h": {"m4-braking": -4.440892098500626e-15, "m5-braking": -4.440892098500626e-15},
        "cells_failing": {"m4-braking": 0, "m5-braking": 0},
        "paper_relaxed_steps_total": {"m4": 23186.0, "m5": 23164.0}},
    "braking_brake_region_near_full": {
        "m1_safe_fraction": 1.0, "m5_safe_fraction": 0.448, "m5-braking_safe_fraction": 1.0,
        "m1_safe_cells": 625, "m5_safe_cells": 280, "m5-braking_safe_cells": 625},
    "braking_sc2_no_cells_lost": {"m5_safe_cells": 430, "m5_braking_safe_cells": 342, "lost": 88,
                                  "gained": 0},
    "braking_equilibrium_gap_price": {
        "m5_mean_spacing": 20.525643336333875, "m5_braking_mean_spacing": 20.288723846840256,
        "m5_avg_time_headway": 1.3684757740155653, "m5_braking_avg_time_headway": 1.3526630381633882,
        "m5_return": -1.0562658711239594, "m5_braking_return": -0.948763901289185},
}


# held-out braking (claims.json): relaxed steps of the paper-barrier M4/M5, and the variants' CAV min h
HELD_PAPER_RELAXED = {"head brakes 5 m/s^2 for 8 s": 88.0, "vehicle 1 brakes 4 m/s^2 for 3 s": 16.0,
                      "vehicle 1 brakes 5 m/s^2 for 3 s": 40.0, "vehicle 3 brakes 4 m/s^2 for 3 s": 16.0}


HELD_CAV_MIN_H = {("head brakes 5 m/s^2 for 8 s", "m5-braking"): 0.015839858689909836,
                  ("vehicle 1 brakes 5 m/s^2 for 3 s", "m4-braking"): 0.7173007135126417,
                  ("vehicle 3 brakes 5 m/s^2 for 3 s", "m5-braking"): 1.7779675874781005}


def close(got: Any, want: Any, tol: float = 1e-6) -> bool:
    """Nested dicts / lists / numbers equal up to ``tol`` (bools and strings exactly)."""
    if isinstance(want, dict):
        return isinstance(got, dict) and set(got) == set(want) and all(
            close(got[k], want[k], tol) for k in want)
    if isinstance(want, list | tuple):
        return len(got) == len(want) and all(close(a, b, tol) for a, b in zip(got, want, strict=True))
    if isinstance(want, bool) or want is None or isinstance(want, str):
        return bool(got == want and type(got) is type(want))
    return abs(float(got) - float(want)) <= tol


def _stored_grids() -> dict[str, dict[str, dict[str, Any]]]:
    """regions.json records of the full run (the safe strings back to 0/1 rows; M1 and M2 have no
    QP layer: the full run records 0 relaxed steps in each of their cells, which the shipped copy
    leaves out)."""
    raw = json.loads((DATA / "regions.json").read_text())
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for s, recs in raw.items():
        out[s] = {}
        for m, r in recs.items():
            safe = [[int(c) for c in row] for row in r["safe"]]
            zeros = [[0.0] * len(row) for row in safe]
            out[s][m] = {"relaxed_steps": zeros, **r, "safe": safe}
    return out


def braking_claims(ev: brk.BrakingEvidence) -> list[dict[str, Any]]:
    """The claims.json records of the section's claims, as ``BrakingSection.finish`` makes them."""
    return [c.check(ev).to_json() for c in brk.CLAIMS if c.applies(ev)]


@pytest.fixture(scope="module")
def evidence() -> brk.BrakingEvidence:
    cfg: Config = build_config({"platoon": {"steps": 1000}})
    ctrls = {m: make_controller(get_method(m), cfg) for m in FOUR}
    first = min(cfg.platoon.cavs)
    cases = {}
    for k, scen, focus in ((1, "brake", first), (2, "hdv-accel", 5)):  # as braking_runs
        case = run_case(cfg, scen, {m: bk.CAVWatch(ctrls[m], cfg) for m in FOUR}, focus=focus)  # type: ignore[misc]
        cases[k] = {m: case.metrics(m) for m in FOUR}
    recorded = json.loads((DATA / "braking_cases.json").read_text())
    # the typed results and grids as the section builds them (BrakingResult.of, Grid.of)
    runs = bk.BrakingRuns(cases, {}, recorded["held_out"], {}, recorded["equilibrium_gap"], [], {})
    r = brk.BrakingResult.of(runs)
    grids = {s: {m: brk.Grid.of(rec) for m, rec in recs.items()} for s, recs in _stored_grids().items()}
    training = training_summary({v: shipped_log_path(get_method(v)) for v in bk.VARIANTS})
    return brk.BrakingEvidence(r.case1, r.case2, r.held_out, grids, r.gap, training)


@pytest.mark.slow
def test_braking_claims_on_the_shipped_policies(evidence: brk.BrakingEvidence) -> None:
    claims = {c["id"]: c for c in braking_claims(evidence)}
    assert list(claims) == list(VERDICTS)
    assert {k: (c["reproduced"], c["evaluated"]) for k, c in claims.items()} == {
        k: (v, True) for k, v in VERDICTS.items()}
    for cid, want in MEASURED.items():
        assert close(claims[cid]["measured"], want), (cid, claims[cid]["measured"])
    assert all(c["paper"] == brk.NOT_IN_PAPER for c in claims.values())


@pytest.mark.slow
def test_held_out_braking_numbers(evidence: brk.BrakingEvidence) -> None:
    """Every held-out case: the braking variants never relax and keep the CAV's h >= 0, the paper
    barrier relaxes in every one (README: zero relaxed steps in every held-out braking case)."""
    held = evidence.held_out
    assert sorted(held) == sorted(
        f"{'head' if i == 0 else f'vehicle {i}'} brakes {a:g} m/s^2 for {d:g} s"
        for i, a, d in bk.held_out_cases(build_config({})))
    for lab, r in held.items():
        assert set(r) == set(FOUR)
        for v in bk.VARIANTS:
            assert r[v].relaxed_steps == 0 and r[v].cav_min_h >= -1e-9, (lab, v)
            assert not r[v].collision, (lab, v)
        assert r["m4"].relaxed_steps > 0 and r["m5"].relaxed_steps > 0, lab
    for lab, n in HELD_PAPER_RELAXED.items():
        assert held[lab]["m4"].relaxed_steps == held[lab]["m5"].relaxed_steps == n
    for (lab, v), h in HELD_CAV_MIN_H.items():
        assert held[lab][v].cav_min_h == pytest.approx(h, abs=1e-6)


@pytest.mark.slow
def test_braking_claim_verdicts_follow_the_evidence(evidence: brk.BrakingEvidence) -> None:
    """The same real evidence with one number moved past its test flips that verdict only."""
    from dataclasses import replace

    base = {c["id"]: c["reproduced"] for c in braking_claims(evidence)}
    m5b = evidence.case1["m5-braking"]
    c1 = dict(evidence.case1, **{"m5-braking": replace(m5b, stats={**m5b.stats, "relaxed_steps": 1.0})})
    gap = dict(evidence.gap, **{"m5-braking": replace(evidence.gap["m5-braking"], mean_spacing=21.0)})
    flipped = {c["id"]: c["reproduced"] for c in braking_claims(replace(evidence, case1=c1, gap=gap))}
    assert {k for k in base if base[k] != flipped[k]} == {"braking_sc1_no_relaxation",
                                                          "braking_equilibrium_gap_price"}
    none = braking_claims(replace(evidence, grids={}, gap={}, training=None))
    assert [c["id"] for c in none if not c["evaluated"]] == [
        "braking_brake_grid_no_relaxation", "braking_brake_region_near_full", "braking_sc2_no_cells_lost",
        "braking_equilibrium_gap_price"]
    assert "braking_training_converges" not in {c["id"] for c in none}
