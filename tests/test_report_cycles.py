"""Report section "Drive cycles" (:mod:`safeplatoon.report.sections.cycles`): its claims on
hand-made evidence, its files and markdown, and its job on the quick budget."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

from safeplatoon.config import PROFILES
from safeplatoon.evaluation.cycles import CycleRow
from safeplatoon.report.plan import Plan
from safeplatoon.report.reproduction import SECTIONS
from safeplatoon.report.section import ClaimRecord, Context
from safeplatoon.report.sections.cycles import (
    CLAIMS,
    CyclesEvidence,
    CyclesResult,
    CyclesSeedsResult,
    cycles_key,
    job_cycles,
    job_cycles_seeds,
    per_seed_evidence,
    seed_methods,
)

OK = CycleRow(collision=False, first_collision_time=None, relaxed_steps=0, th_mean=1.4, th_max=2.2,
              cav_min_spacing=3.0, cav_max_spacing=30.0, min_spacing=3.0, min_h=0.0, aave=0.5, fuel_rate=1.2)
CRASH = replace(OK, collision=True, first_collision_time=17.6, min_h=-500.0, min_spacing=-490.0)
FAR = replace(OK, th_max=36.5, th_mean=9.8, cav_max_spacing=560.0)


def _ev(m2: dict[str, CycleRow] | None = None, m5: dict[str, CycleRow] | None = None) -> CyclesEvidence:
    rows = {p: {"m1": OK, "m2": (m2 or {}).get(p, OK), "m5": (m5 or {}).get(p, OK)} for p in PROFILES}
    return CyclesEvidence(rows)


def _check(ev: CyclesEvidence) -> dict[str, ClaimRecord]:
    return {c.id: ClaimRecord.of(c.check(ev), "cycles") for c in CLAIMS}


def test_claims_hold_on_safe_evidence() -> None:
    got = _check(_ev())
    assert list(got) == ["cycles_m5_no_collision", "cycles_m2_no_collision", "cycles_m5_headway_below_2.5",
                         "cycles_m2_headway_below_2.5", "cycles_m5_h_nonnegative"]
    assert all(c.reproduced and c.evaluated for c in got.values())
    assert got["cycles_m5_headway_below_2.5"].measured["urban"] == {"th_max": 2.2, "th_mean": 1.4}


def test_each_claim_fails_on_the_evidence_it_is_about() -> None:
    # today's M2 (measured): collides where the cruise speed falls, falls behind where it rises
    got = _check(_ev(m2={"cruise-down": CRASH, "cruise-up": FAR}))
    assert not got["cycles_m2_no_collision"].reproduced and not got["cycles_m2_headway_below_2.5"].reproduced
    assert got["cycles_m5_no_collision"].reproduced and got["cycles_m5_h_nonnegative"].reproduced
    assert got["cycles_m2_no_collision"].measured["cruise-down"] == {"collision": True,
                                                                     "first_collision_time": 17.6}
    assert cycles_key(got["cycles_m2_no_collision"]) == "M2 collides on 1 of 5 profiles"
    assert cycles_key(got["cycles_m2_headway_below_2.5"]) == "M2 largest CAV TH 36.50 s"
    # the headway limit is strict, h >= 0 up to the rounding tolerance 1e-9 m
    got = _check(_ev(m5={"highway": replace(OK, th_max=2.5, min_h=-1e-10)}))
    assert not got["cycles_m5_headway_below_2.5"].reproduced and got["cycles_m5_h_nonnegative"].reproduced
    got = _check(_ev(m5={"urban": replace(OK, min_h=-1e-6), "stop-and-go": CRASH}))
    assert not got["cycles_m5_h_nonnegative"].reproduced and not got["cycles_m5_no_collision"].reproduced
    assert cycles_key(got["cycles_m5_h_nonnegative"]) == "M5 smallest h -500.00 m"


def test_a_claim_without_its_controller_is_not_evaluated() -> None:
    ev = CyclesEvidence({p: {"m1": OK} for p in PROFILES})
    got = _check(ev)
    assert not any(c.evaluated or c.reproduced for c in got.values())


def test_finish_writes_cycles_json_and_the_table(tmp_path: Path) -> None:
    plan = Plan(True, tmp_path)
    rows = {p: {"m2": CRASH if p == "urban" else OK, "m5": OK} for p in PROFILES}
    ctx = Context(plan, plan.config(), {"cycles": CyclesResult(rows, 300)}, {"cycles": 1.5}, tmp_path, False)
    lines = SECTIONS["cycles"].finish(ctx)
    assert lines[0] == "## Drive cycles\n"
    assert [c.id for c in ctx.claims] == [c.id for c in CLAIMS]
    assert all(c.section == "cycles" for c in ctx.claims)
    assert [c.reproduced for c in ctx.claims] == [True, False, True, True, True]
    data = json.loads((tmp_path / "cycles.json").read_text())
    assert data["steps"] == 300 and list(data["rows"]) == list(PROFILES)
    assert data["rows"]["urban"]["m2"]["first_collision_time"] == 17.6 and data["seconds"] == 1.5
    sg = {"magnitude": 1.0, "speed": 5.0, "duration": 10.0, "start": 10.0}
    assert data["profiles"]["stop-and-go"] == sg
    table = [x for x in lines if x.startswith("| urban | M2 |")]
    assert table == ["| urban | M2 | at 17.6 | 0 | 1.40 / 2.20 | 3.0 / 30.0 | -500.00 | 0.500 | 1.200 |"]


def test_claims_carry_every_seed_of_the_rows_they_read(tmp_path: Path) -> None:
    plan = Plan(True, tmp_path)
    rows = {p: {"m1": OK, "m2": OK, "m5": OK} for p in PROFILES}
    # seed 2's M5 falls behind on the highway cycle, seed 1's M2 collides on cruise-down
    seeds = {p: {"m2/seed1": CRASH if p == "cruise-down" else OK, "m5/seed1": OK,
                 "m2/seed2": OK, "m5/seed2": FAR if p == "highway" else OK} for p in PROFILES}
    ev = per_seed_evidence(seeds)
    assert list(ev) == [1, 2] and ev[2].rows["highway"] == {"m2": OK, "m5": FAR}
    results = {"cycles": CyclesResult(rows, 300), "cycles_seeds": CyclesSeedsResult(seeds)}
    ctx = Context(plan, plan.config(), results, {"cycles": 1.5}, tmp_path, False)
    lines = SECTIONS["cycles"].finish(ctx)
    got = {c.id: c for c in ctx.claims}
    assert {k: c.holds_in for k, c in got.items()} == {
        "cycles_m5_no_collision": (3, 3), "cycles_m2_no_collision": (2, 3),
        "cycles_m5_headway_below_2.5": (2, 3), "cycles_m2_headway_below_2.5": (3, 3),
        "cycles_m5_h_nonnegative": (3, 3)}
    rec = got["cycles_m5_headway_below_2.5"].to_json()
    assert [r["seed"] for r in rec["per_seed"]] == [0, 1, 2] and rec["verdict"] == "holds in 2 of 3 seeds"
    assert rec["per_seed"][2]["measured"]["highway"] == {"th_max": 36.5, "th_mean": 9.8}
    assert rec["per_seed"][0]["measured"] == rec["measured"]  # seed 0: the record itself
    data = json.loads((tmp_path / "cycles.json").read_text())
    assert data["seed_rows"]["cruise-down"]["m2/seed1"]["first_collision_time"] == 17.6
    assert "| cruise-down | M2 | 1 of 3 | 2.20, 2.20, 2.20 |" in lines
    assert "| highway | M5 | 0 of 3 | 2.20, 2.20, 36.50 |" in lines


def test_seed_methods_only_where_the_row_runs_the_seeds_policy(tmp_path: Path) -> None:
    from safeplatoon.evaluation.seeds import shipped_seeds

    assert sorted(shipped_seeds()) == [1, 2, 3, 4]
    assert seed_methods(Plan(True, tmp_path)) == ("m2", "m5")
    # m5-braking runs its own policy (seed 0 only); m5-jerk runs m5's, so m5's seeds
    assert seed_methods(Plan(True, tmp_path, cav_barrier="braking")) == ("m2",)
    assert seed_methods(Plan(True, tmp_path, cav_barrier="jerk")) == ("m2", "m5")
    # retrained: seed 0 is the new policy, the shipped seeds are not its seeds
    retrained = Plan(True, tmp_path, {"m2": "x.pt"}, tmp_path / "p.pt", {})
    assert retrained.retrain and seed_methods(retrained) == ()
    assert job_cycles_seeds(retrained) is None


@pytest.mark.slow
def test_job_on_the_quick_budget(tmp_path: Path) -> None:
    res = job_cycles(Plan(True, tmp_path))
    assert res.steps == 300 and list(res.rows) == list(PROFILES)
    for p, rs in res.rows.items():
        assert list(rs) == ["m1", "m2", "m3", "m4", "m5"]
        for m, r in rs.items():
            assert r.fuel_rate > 0.444 and r.th_max >= r.th_mean > 0, (p, m)
            assert r.collision == (r.first_collision_time is not None)
    # M1 (FVD CAVs) follows every profile without a collision; 30 s of cruise-down: M2 crashes (measured)
    assert not any(rs["m1"].collision for rs in res.rows.values())
