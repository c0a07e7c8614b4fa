"""Evaluation under SUMO drivers (evaluation.sumo_drivers): the Wilson interval against the score
test it inverts, the SUMO claims rows on hand-made evidence, the report section's schema on a
tiny run, and the clean skip without libsumo."""

from __future__ import annotations

import math
import sys
from dataclasses import replace

import pytest
from hypothesis import given
from hypothesis import strategies as st

from safeplatoon.config import build_config
from safeplatoon.evaluation import sumo_drivers as sd
from safeplatoon.evaluation.claims import CLAIMS, SUMO_CLAIMS, DriverEvidence, evaluate_claims
from safeplatoon.evaluation.statistics import wilson_interval
from safeplatoon.methods import M1, M2
from test_evaluation_claims import _evidence, _m


@given(st.integers(1, 400), st.data())
def test_wilson_ends_solve_the_score_test(n: int, data: st.DataObject) -> None:
    """Each finite end p of the interval satisfies |k/n - p| = z sqrt(p (1 - p) / n) (the roots of
    the score test's quadratic), and the interval holds k/n."""
    k = data.draw(st.integers(0, n))
    lo, hi = wilson_interval(k, n, z=sd.Z95)
    z, ph = sd.Z95, k / n
    assert lo <= ph <= hi
    for p in (lo, hi):
        if 0 < p < 1:
            assert abs(ph - p) == pytest.approx(z * math.sqrt(p * (1 - p) / n), rel=1e-9, abs=1e-12)
    assert (lo == 0) == (k == 0) and (hi == 1) == (k == n)


def _rates(m2: float, m5: float) -> dict[str, dict[str, object]]:
    return {m: {"collision_rate": r, "collision_ci": (0.0, 1.0), "episodes": 10}
            for m, r in (("m2", m2), ("m5", m5))}


def test_sumo_claim_rows_follow_the_base_tests() -> None:
    base = _evidence()
    plain = evaluate_claims(base)
    assert [r.id for r in plain] == [c.id for c in CLAIMS]  # no SUMO evidence: no SUMO rows
    c2 = dict(base.case2)
    sumo = {"sumo-idm": DriverEvidence(base.case1 | {"m3": _m(), "m4": _m()}, c2, _rates(0.5, 0.1)),
            "sumo-krauss": DriverEvidence(base.case1, c2 | {"m5": _m(min_h=-0.2)}, _rates(0.1, 0.1))}
    rows = evaluate_claims(replace(base, sumo=sumo))
    assert [r.to_json() for r in rows[: len(plain)]] == [r.to_json() for r in plain]  # the 14 unchanged
    got = {r.id: r.reproduced for r in rows[len(plain):]}
    assert list(got) == [c.id for c in SUMO_CLAIMS]
    assert got["sumo_idm_sc2_m4_m5_h_nonnegative"] and not got["sumo_krauss_sc2_m4_m5_h_nonnegative"]
    assert got["sumo_idm_randomized_m5_fewer_collisions"]
    assert not got["sumo_krauss_randomized_m5_fewer_collisions"]  # equal rates: not fewer
    only = evaluate_claims(replace(base, sumo={"sumo-idm": sumo["sumo-idm"]}))
    assert not any(r.id.startswith("sumo_krauss") for r in only)


def test_section_skipped_cleanly_without_libsumo(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "libsumo", None)
    monkeypatch.setattr(sd, "under_sumo_drivers", lambda *a, **k: pytest.fail("ran without libsumo"))
    assert sd.sumo_section_or_none(build_config(), sd.QUICK_EVAL) is None
    # (the report's skip note: test_report.py::test_sumo_section_without_libsumo_is_a_note_and_no_claims)


@pytest.mark.slow
def test_section_schema_on_a_tiny_run() -> None:
    pytest.importorskip("libsumo")
    ev = sd.SumoEvalConfig(steps=30, episodes=1, workers=1)
    sec = sd.under_sumo_drivers(build_config(), ev, methods=(M1, M2))
    js = sec.to_json()
    assert set(js) == {"config", "seconds", *sd.SETTINGS}
    assert js["config"]["steps"] == 30
    for s in sd.SETTINGS:
        d = js[s]
        assert ("case1" in d) == (s != "native-fvd") and set(d["randomized"]) == {"m1", "m2"}
        for r in d["randomized"].values():
            assert r["episodes"] == 2
            for key in ("collision", "violation"):
                assert r[f"{key}s"] == round(r[f"{key}_rate"] * 2) and r[f"{key}_rate"] * 2 == r[f"{key}s"]
                ci = wilson_interval(r[f"{key}s"], 2, z=sd.Z95)
                assert r[f"{key}_ci"] == pytest.approx(list(ci), abs=1e-12)
        for case in ("case1", "case2"):
            if case in d:
                assert set(d[case]) == {"m1", "m2"} and "min_h" in d[case]["m1"]
    assert js["sumo-idm"]["case1"]["m1"]["episode_steps"] == 30  # SUMO's own metric came through
    assert "episode_steps" not in js["native-idm"]["case1"]["m1"]
    assert set(sec.evidence) == {"sumo-idm", "sumo-krauss", "native-idm"}
    from types import SimpleNamespace

    from safeplatoon.report.reproduction import SECTIONS
    from safeplatoon.report.sections.sumo import SumoSetting

    st = {s: SumoSetting.of(sec.settings[s]) for s in sd.SETTINGS}
    ctx = SimpleNamespace(result=lambda *_: SimpleNamespace(case1={}, case2={}),
                          plan=SimpleNamespace(steps=1000))
    md = SECTIONS["sumo"].render(ctx, st, ev, 0.0)
    assert md[0] == "## Under SUMO drivers\n"
    assert sum(ln.startswith("| 1 | M") or ln.startswith("| 2 | M") for ln in md) == 4
    assert sum(ln.startswith("| M1 |") or ln.startswith("| M2 |") for ln in md) == 2
