"""The report layer (:mod:`safeplatoon.report`): number formatting, the summary (every claim once,
its verdict, k/n seeds, its key number with an interval), the typed claim records, the typed job
results of every section and the braking section's declared claims."""

from __future__ import annotations

import math
import re
import typing
from dataclasses import replace
from pathlib import Path

import pytest

from safeplatoon.evaluation.case_studies import CaseMetrics
from safeplatoon.report import fmt
from safeplatoon.report.reproduction import SECTIONS, jobs
from safeplatoon.report.section import ClaimRecord, Section, SeedVerdict, key
from safeplatoon.report.sections import braking as brk
from safeplatoon.report.summary import summary

FLOAT = re.compile(r"-?\d+\.(\d+)")


# ---- fmt -------------------------------------------------------------------------------------------


def test_numbers_have_the_digits_asked_for() -> None:
    assert fmt.num(0.3093514451469222, 3) == "0.309"
    assert fmt.num(-4.52, 2) == "-4.52"
    assert fmt.num(-1e-12, 2) == "0.00"  # no "-0.00" for a rounding residue
    assert fmt.num(12, 2) == "12" and fmt.num(True) == "yes" and fmt.num(False) == "no"
    assert fmt.num(None) == fmt.num(math.nan) == "n/a"
    assert fmt.num(math.inf) == "inf" and fmt.num(-math.inf) == "-inf"
    assert fmt.estimate(0.3093514451469222, [0.30935, 0.36788842460239773], 3) == "0.309 [0.309, 0.368]"
    assert fmt.signed(0.0123, 3) == "+0.012" and fmt.signed(-0.0001, 3) == "+0.000"
    assert fmt.sig(4.1234e-6) == "4.1e-06" and fmt.sig(0.0015) == "0.0015"


def test_table_refuses_a_row_that_does_not_fit_its_header() -> None:
    assert fmt.table(["a", "b"], [["1", "2"]]) == ["| a | b |", "| --- | --- |", "| 1 | 2 |"]
    with pytest.raises(ValueError, match="row of 1 cells"):
        fmt.table(["a", "b"], [["1"]])


# ---- claims and the summary -----------------------------------------------------------------------


def _claim(i: int, ok: bool, seeds: list[bool] | None = None, evaluated: bool = True) -> ClaimRecord:
    measured = {"ratio": 2.0 + i / 7, "ratio_ci": [1.9, 2.3 + i / 3]}
    c = ClaimRecord(
        f"c{i}", f"Claim number {i} holds.", "about 2", measured, "ratio > 1", ok, evaluated, "toy"
    )
    if seeds is None:
        return c
    per = tuple(SeedVerdict(k, {"ratio": 2.0 + i / 7 + k / 3}, r) for k, r in enumerate(seeds))
    return replace(c, per_seed=per)


class Toy(Section):
    def jobs(self) -> list:  # type: ignore[type-arg]
        return []

    def finish(self, ctx: object) -> list[str]:  # type: ignore[override]
        return []

    def key_number(self, claim: ClaimRecord) -> str:
        return key("ratio", "ratio", nd=2)(claim)


def test_summary_lists_every_claim_once_with_its_verdict_and_seeds() -> None:
    claims = [
        _claim(0, True, [True, True, False, True, True]),
        _claim(1, False, [False] * 5),
        _claim(2, True),
        _claim(3, False, evaluated=False),
        _claim(4, False, [False]),
    ]
    lines = summary(claims, {"toy": Toy()})
    assert lines[0] == "## Summary\n"
    assert lines[1].startswith("2 of 5 claims hold")
    rows = [ln for ln in lines if ln.startswith("| Claim number")]
    assert len(rows) == 5
    cells = [[x.strip() for x in r.strip("|").split("|")] for r in rows]
    assert [c[0] for c in cells] == [c.claim for c in claims]  # each once, in order
    assert [c[1] for c in cells] == [
        "**holds**",
        "does not hold",
        "**holds**",
        "not evaluated",
        "does not hold",
    ]
    assert [c[2] for c in cells] == ["4/5", "0/5", "-", "-", "-"]  # k/n only where several seeds were checked
    # the key number of a claim checked on 5 seeds: seed 0, then mean and Student-t interval over the seeds
    assert cells[0][3].startswith("ratio 2.00; over 5 seeds 2.67 [")
    assert cells[2][3] == "ratio 2.29"


def test_key_number_with_a_measured_interval_and_comparisons() -> None:
    c = _claim(1, True)
    assert key("ratio", "ratio", nd=3, ci="ratio_ci")(c) == "ratio 2.143 [1.900, 2.633]"
    assert key("a vs b", "ratio", "ratio_ci", nd=1)(c).startswith("a vs b 2.1 vs [")  # a list shown as text
    nested = replace(c, measured={"m5": {"rate": 0.25, "ci": [0.1, 0.5]}, "m2": {"rate": 0.5}})
    assert key("M5", "m5.rate", nd=2, ci="m5.ci")(nested) == "M5 0.25 [0.10, 0.50]"
    assert key("gone", "missing")(nested) == "gone n/a"


def test_claim_record_json_is_the_claims_json_record() -> None:
    c = _claim(0, True)
    assert c.to_json() == {
        "id": "c0",
        "claim": c.claim,
        "paper": "about 2",
        "measured": c.measured,
        "test": "ratio > 1",
        "reproduced": True,
        "evaluated": True,
    }
    assert c.holds_in == (1, 1)
    s = c.with_seeds(
        {
            "per_seed": [
                {"seed": 0, "measured": c.measured, "reproduced": True},
                {"seed": 1, "measured": {"ratio": 0.5}, "reproduced": False},
            ]
        }
    )
    js = s.to_json()
    assert js["holds_in"] == [1, 2] and js["verdict"] == "holds in 1 of 2 seeds"
    assert js["per_seed"][1] == {"seed": 1, "measured": {"ratio": 0.5}, "reproduced": False}


# ---- typed job results ----------------------------------------------------------------------------


def test_every_job_returns_a_typed_result_not_a_dict_of_any() -> None:
    for job in jobs():
        ret = typing.get_type_hints(job.fn)["return"]
        assert "Any" not in str(ret), (job.name, ret)
        for t in typing.get_args(ret) or (ret,):
            typed = (
                t is type(None)
                or hasattr(t, "__dataclass_fields__")
                or (typing.get_origin(t) is dict and typing.get_args(t) == (str, float))
            )  # region areas by controller
            assert typed, (job.name, ret)
    assert set(SECTIONS) == {"paper", "uncertainty", "sumo", "braking", "seeds", "cycles"}


# ---- the braking section's declared claims ---------------------------------------------------------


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


# ---- sections on a context ------------------------------------------------------------------------


def test_sumo_section_without_libsumo_is_a_note_and_no_claims(tmp_path: Path) -> None:
    from safeplatoon.evaluation.sumo_drivers import SETTINGS
    from safeplatoon.report.plan import Plan
    from safeplatoon.report.section import Context

    plan = Plan(True, tmp_path)
    ctx = Context(plan, plan.config(), {f"sumo:{s}": None for s in SETTINGS}, {}, tmp_path, False)
    lines = SECTIONS["sumo"].finish(ctx)
    assert lines[0] == "## Under SUMO drivers\n" and "libsumo is not installed" in lines[1]
    assert ctx.claims == [] and not (tmp_path / "sumo.json").exists()
    ctx = Context(plan, plan.config(), {"paper": {"c1": {}}}, {}, tmp_path, False)
    with pytest.raises(TypeError, match="job 'paper' returned dict, not PaperResult"):
        SECTIONS["paper"].finish(ctx)
