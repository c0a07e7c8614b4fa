"""The report layer (:mod:`safeplatoon.report`): number formatting, the summary (every claim once,
its verdict, k/n seeds, its key number with an interval), the typed claim records and the typed job
results of every section (the braking section's declared claims:
``tests/test_report_sections_braking.py``)."""

from __future__ import annotations

import math
import typing
from dataclasses import replace
from pathlib import Path

import pytest

from safeplatoon.report import fmt
from safeplatoon.report.reproduction import SECTIONS, jobs
from safeplatoon.report.section import ClaimRecord, Section, SeedVerdict, key
from safeplatoon.report.summary import summary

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
    assert set(SECTIONS) == {"paper", "uncertainty", "sumo", "braking", "reference", "cycles", "seeds"}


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


# ---- the reference section on hand-made evidence ---------------------------------------------------


def test_reference_section_on_hand_made_comparisons(tmp_path: Path) -> None:
    import json

    from safeplatoon.evaluation.reference_regions import Comparison
    from safeplatoon.report.plan import Plan
    from safeplatoon.report.section import Context
    from safeplatoon.report.sections.reference import ReferenceResult

    def comp(scen: str, saved: int, ref: int, missed: int, beyond: int, outside: int) -> Comparison:
        cells = tuple((k // 12, k % 12) for k in range(missed + beyond + outside))
        return Comparison(scen, saved, 144, ref, 95 if scen == "hdv-accel" else None, cells[:missed],
                          cells[missed:missed + beyond + outside], cells[missed + beyond:])

    comps = {
        "brake": {"m1": comp("brake", 144, 144, 0, 0, 0), "m5": comp("brake", 61, 144, 83, 0, 0),
                  "m5-braking": comp("brake", 140, 144, 4, 0, 0),
                  "m5-jerk": comp("brake", 144, 144, 0, 0, 0)},
        "hdv-accel": {"m1": comp("hdv-accel", 37, 85, 48, 0, 0), "m5": comp("hdv-accel", 72, 85, 15, 2, 0),
                      "m5-braking": comp("hdv-accel", 50, 85, 36, 0, 1),
                      "m5-jerk": comp("hdv-accel", 70, 85, 15, 0, 0)},
    }
    fig = tmp_path / "figures" / "reference_regions_brake.png"
    fig.parent.mkdir()
    fig.write_bytes(b"png")
    plan = Plan(False, tmp_path)
    result = ReferenceResult(comps, 1000, (fig,))
    ctx = Context(plan, plan.config(), {"reference": result}, {}, tmp_path, False)
    lines = SECTIONS["reference"].finish(ctx)
    assert lines[0] == "## Against a clairvoyant reference\n"
    assert "saves 144 of 144 brake cells, 85 of 144 hdv-accel cells" in lines[1]
    assert "at most 95 hdv-accel cells" in lines[1] and "quick budget" not in lines[1]
    rows = [ln for ln in lines if ln.startswith("| ")]
    assert rows[0] == ("| controller | brake: saved of 144 | brake: missed | brake: beyond the reference "
                       "| hdv-accel: saved of 144 | hdv-accel: missed | hdv-accel: beyond the reference "
                       "| hdv-accel: outside the necessary bound |")
    assert rows[2] == "| reference (clairvoyant) | 144 | - | - | 85 | - | - | - |"
    assert rows[3] == "| M1 (CAVs drive FVD) | 144 | 0 | 0 | 37 | 48 | 0 | 0 |"
    assert rows[4] == "| M5 (paper barrier) | 61 | 83 | 0 | 72 | 15 | 2 | 0 |"
    assert rows[5] == "| M5-braking | 140 | 4 | 0 | 50 | 36 | 1 | 1 |"
    assert rows[6] == "| M5-jerk (jerk barrier) | 144 | 0 | 0 | 70 | 15 | 0 | 0 |"
    assert "![saved cells over the reference, brake](figures/reference_regions_brake.png)\n" in lines
    assert ctx.claims == []  # numbers, no claims
    d = json.loads((tmp_path / "reference_regions.json").read_text())
    assert d["steps"] == 1000
    assert d["hdv-accel"]["m5-braking"]["outside_bound"] == [[3, 0]]
    assert d["hdv-accel"]["m5"]["beyond"] == [[1, 3], [1, 4]] and d["brake"]["m5"]["saved"] == 61
    quick = Context(plan, plan.config(), {"reference": ReferenceResult(comps, 300, ())}, {}, tmp_path, False)
    assert "quick budget: the reference's episodes last 1000" in SECTIONS["reference"].finish(quick)[1]
