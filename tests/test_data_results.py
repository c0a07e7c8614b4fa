"""The results the README reports, pinned on the shipped files: the paper's case studies and
Table I sine of M1-M5 (shipped ``m2.pt`` .. ``m5.pt`` and ``default.pt``) and the case studies of
the robust-mix policies, each number recomputed
from the recorded trajectory by a second, plain-numpy derivation (not the metrics accumulator), and
every paper claim's verdict on that real evidence equal to the full ``reproduce`` run.

Expected values are those of a full ``safeplatoon reproduce`` (``cases.json``, ``extras.json``,
``table.csv``, ``claims.json``) and of the README table "What the reproduction finds". Tolerance:
``ABS`` (1e-6 in m, s, m/s) for every float: the runs are deterministic, the slack only absorbs a different
summation order on another CPU; booleans and step counts are exact. The region claims take the
region grids of that run (``tests/data/shipped/regions.json``: M1, M2, M4, M5 and the braking
variants), of which the test re-simulates a whole row per scenario and requires the same cells.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from safeplatoon.config import Config, build_config
from safeplatoon.evaluation.case_studies import CaseStudy, run_case, sine_table
from safeplatoon.evaluation.claims import CLAIMS, Evidence, evaluate_claims
from safeplatoon.evaluation.controllers import make_controller
from safeplatoon.evaluation.figures import training_summary
from safeplatoon.evaluation.regions import DEFAULT_RANGES, safety_regions
from safeplatoon.marl.policy import shipped_log_path
from safeplatoon.methods import get_method

ABS = 1e-6
DATA = Path(__file__).parent / "data" / "shipped"
METHODS = ("m1", "m2", "m3", "m4", "m5")

# ---- a full reproduce's cases.json (scenario 1: M1, M2, M5; scenario 2: M1-M5), seed 0; the
# headway and AAVE of a run that collided are means up to its collision
# (collision, first collision time s, min spacing m, min h m, avg time headway s, aave m/s,
#  relaxed steps, focus vehicle's min h m)
CASE1 = {
    "m1": (False, None, 11.951705542714237, 10.508985130495999, 1.3788894538891328, 0.6121712402155519, 0,
           10.508985130495999),
    "m2": (True, 5.6, -26.137374892455608, -30.637036941686855, 1.1807634188764637, 4.784929170918802, 0,
           -30.637036941686855),
    "m5": (False, None, 0.9734487810489445, -0.5946636671071723, 0.562296741503351, 0.583871196171598, 28,
           -0.5946636671071723),
}
CASE2 = {
    "m1": (True, 5.1, -17.974999999999998, -22.625, 1.333333333333334, 1.196805708511356, 0, -22.625),
    "m2": (True, 5.1, -17.804290445311462, -22.48444278829219, 1.3355652822885513, 1.2243282249523388, 0,
           -22.48444278829219),
    "m3": (True, 6.6, -2.633167947048684, -7.458027742903388, 1.156251448211193, 2.11933895267613, 0,
           -7.458027742903388),
    "m4": (False, None, 4.482674304617382, -8.881784197001252e-16, 0.4387071775497447, 0.33144237409667815, 0,
           2.21338111858009),
    "m5": (False, None, 4.482692340621434, -1.7763568394002505e-15, 0.4383758122262651, 0.3314189772850914, 0,
           2.2164163138376187),
}
# ---- extras.json: the robust-mix policies (m2-robust.pt, m5-robust.pt) in both case studies
ROBUST1 = {
    "m2-robust": (True, 6.7, -10.706956823393528, -15.307347934469407, 1.3329166618038253,
                  4.280958530545336, 0, -15.307347934469407),
    "m5-robust": (False, None, 2.500196509701426, -8.881784197001252e-16, 0.5642697524732617,
                  0.456664084305348, 8, -8.881784197001252e-16),
}
ROBUST2 = {
    "m2-robust": (True, 5.3, -62.05154345479321, -66.77478070474926, 1.2342420396811928,
                  1.6107256212573797, 0, -17.145170243513494),
    "m5-robust": (False, None, 4.253189773890816, 2.6645352591003757e-15, 0.5060010397670001,
                  0.37952301634067603, 9, 2.07294215759193),
}
# ---- table.csv (Table I sine): avg time headway s, aave m/s
TABLE = {
    "m1": (1.2241814894297105, 3.1155196975556985),
    "m2": (6.414392099620345, 2.787310335588312),
    "m3": (2.457935657243054, 2.4335891572471926),
    "m4": (1.4465660633880921, 2.2877904818815296),
    "m5": (1.4466099248784106, 2.2874409519738617),
}
# ---- claims.json verdicts (seed 0) of the paper's claims; README: 9 of 13 hold
VERDICTS = {
    "sc1_m2_collides": True,
    "sc1_m1_safe": True,
    "sc1_m5_safe": False,
    "sc1_m5_headway_below_m1": True,
    "sc2_m1_m2_collide": True,
    "sc2_m3_h_negative": True,
    "sc2_m4_m5_h_nonnegative": True,
    "sc2_cp_improves": True,
    "region_sc1_m5_over_m2": True,
    "region_sc2_m5_over_m2": True,
    "table_th_m5_near_m2": False,
    "table_th_m5_lowest_of_safe": False,
    "table_aave_m5_small_cost": False,
    "training_converges": True,
}


@pytest.fixture(scope="module")
def cfg() -> Config:
    return build_config({"platoon": {"steps": 1000}})  # reproduce's full run (Plan.config)


@pytest.fixture(scope="module")
def ctrls(cfg: Config) -> dict[str, Any]:
    return {m: make_controller(get_method(m), cfg) for m in METHODS}


@pytest.fixture(scope="module")
def cases(cfg: Config, ctrls: dict[str, Any]) -> dict[int, CaseStudy]:
    """The two case studies exactly as reproduce's ``paper`` job runs them."""
    first = min(cfg.platoon.cavs)
    return {
        1: run_case(cfg, "brake", {m: ctrls[m] for m in ("m1", "m2", "m5")}, focus=first),
        2: run_case(cfg, "hdv-accel", dict(ctrls), focus=int(cfg.scenario.vehicle or 5)),
    }


@pytest.fixture(scope="module")
def table(cfg: Config, ctrls: dict[str, Any]) -> dict[str, dict[str, float]]:
    return sine_table(cfg, dict(ctrls))


def _numpy_metrics(case: CaseStudy, name: str, cfg: Config) -> dict[str, Any]:
    """The case study's metrics recomputed from its recorded trajectory with numpy only (SPEC
    metrics: safety over the vehicles at or behind the first CAV, every state 0..T; headway and
    AAVE over the states 0..T-1 the actions are applied at, before the first collision)."""
    pc = cfg.platoon
    tr = case.trajectory(name)  # this controller's episode (B = 1)
    b = 0
    s = np.concatenate([tr.s[:, b].numpy(), tr.final_s[b : b + 1].numpy()])  # (T+1, n)
    v = np.concatenate([tr.v[:, b].numpy(), tr.final_v[b : b + 1].numpy()])  # (T+1, n+1)
    f = pc.first_cav
    sb, hb = s[:, f - 1 :], s[:, f - 1 :] - pc.tau * v[:, f:]
    hit = np.flatnonzero((sb <= 0).any(axis=1))
    cav = np.array(pc.cavs)
    T = tr.s.shape[0]
    # means over the action states 0..T-1 before the first collision (a collided run's headway
    # and AAVE stop there; 0 for a run collided in its initial state)
    K = min(int(hit[0]), T) if hit.size else T
    th = s[:K, cav - 1] / np.maximum(v[:K, cav], pc.th_v_min)
    aave = np.abs(v[:K, 1:] - v[:K, :1]).mean(axis=1)
    return {
        "collision": hit.size > 0,
        "first_collision_time": float(hit[0] * pc.dt) if hit.size else None,
        "min_spacing": float(sb.min()),
        "min_h": float(hb.min()),
        "avg_time_headway": float(th.mean(axis=1).mean()) if K else 0.0,
        "aave": float(aave.mean()) if K else 0.0,
        "focus_min_h": float((s[:, case.focus - 1] - pc.tau * v[:, case.focus]).min()),
    }


def _check_case(case: CaseStudy, expected: dict[str, tuple[Any, ...]], cfg: Config) -> None:
    assert case.names == list(expected)
    for name, (col, fct, ms, mh, th, aave, relaxed, fmh) in expected.items():
        m = case.metrics(name)
        got = (m.collision, m.first_collision_time, m.min_spacing, m.min_h, m.avg_time_headway, m.aave,
               m.stats["relaxed_steps"], m.focus_min_h)
        assert got == pytest.approx((col, fct, ms, mh, th, aave, relaxed, fmh), abs=ABS), name
        ref = _numpy_metrics(case, name, cfg)  # the second derivation agrees with the first
        for k, x in ref.items():
            assert getattr(m, k) == pytest.approx(x, abs=1e-9), (name, k)


@pytest.mark.slow
def test_scenario1_case_study_numbers(cases: dict[int, CaseStudy], cfg: Config) -> None:
    """README: M2 collides at 5.6 s; M1's min spacing 12 m; M5 does not collide but relaxes its QP
    for 28 steps and the CAV's h dips to -0.59 m; headway M5 0.56 s vs M1 1.38 s."""
    _check_case(cases[1], CASE1, cfg)


@pytest.mark.slow
def test_scenario2_case_study_numbers(cases: dict[int, CaseStudy], cfg: Config) -> None:
    """README: M1 and M2 collide at 5.1 s; M3's min h -7.5 m (it collides); M4/M5 min h 0 to 1e-9
    m; HDV 5's min h M5 2.216 vs M4 2.213 m."""
    _check_case(cases[2], CASE2, cfg)


@pytest.mark.slow
def test_robust_mix_policies_case_study_numbers(cfg: Config) -> None:
    """The robust-mix policies (README "Extra controllers"): M2-robust collides in both scenarios,
    M5-robust does not (8 and 9 relaxed steps)."""
    robust = {m: make_controller(get_method(m), cfg) for m in ROBUST1}
    first = min(cfg.platoon.cavs)
    _check_case(run_case(cfg, "brake", robust, focus=first), ROBUST1, cfg)
    _check_case(run_case(cfg, "hdv-accel", robust, focus=int(cfg.scenario.vehicle or 5)), ROBUST2, cfg)


@pytest.mark.slow
def test_recorded_trajectories_obey_forward_euler(cases: dict[int, CaseStudy], cfg: Config) -> None:
    """The evidence is a physical run: every recorded step satisfies the simulator's update (SPEC
    1: ``v' = max(v + dt a, 0)`` with the effective ``a``, ``s' = s + dt (v_ahead - v)``) and the
    accelerations stay within ``[a_min, a_max]``."""
    pc = cfg.platoon
    for case in cases.values():
        for name in case.names:
            tr = case.trajectory(name)
            s = torch.cat([tr.s, tr.final_s[None]]).numpy()
            v = torch.cat([tr.v, tr.final_v[None]]).numpy()
            a = tr.a.numpy()
            assert np.abs(v[1:] - (v[:-1] + pc.dt * a)).max() < 1e-9
            assert np.abs(s[1:] - (s[:-1] + pc.dt * (v[:-1, :, :-1] - v[:-1, :, 1:]))).max() < 1e-9
            assert a.min() >= pc.a_min - 1e-9 and a.max() <= pc.a_max + 1e-9


@pytest.mark.slow
def test_table1_sine_numbers(table: dict[str, dict[str, float]]) -> None:
    """README: sine TH M5 1.45 vs M2 6.41 s, M1 1.22, M3 2.46, M4 1.45; AAVE M5 2.29, the best."""
    for m, (th, aave) in TABLE.items():
        assert (table[m]["avg_time_headway"], table[m]["aave"]) == pytest.approx((th, aave), abs=ABS), m
        assert not table[m]["collision"]
    assert min(TABLE, key=lambda m: table[m]["aave"]) == "m5"


def _training() -> dict[str, dict[str, Any]]:
    return training_summary({m: shipped_log_path(get_method(m)) for m in METHODS[1:]})


def test_training_convergence_recomputed_from_the_shipped_logs() -> None:
    """Fig. 7's claim from the shipped ``mX.log.csv``, recomputed with the csv module: over the
    updates that finished an episode (``ep_return`` set), the mean return of the last tenth moves
    by at most 5 % of the gain over the first tenth."""
    summ = _training()
    for m in METHODS[1:]:
        rows = list(csv.DictReader(shipped_log_path(get_method(m)).open()))
        assert len(rows) == 220
        ys = [float(r["ep_return"]) for r in rows if r["ep_return"] != ""]
        w = len(ys) // 10
        first, prev, last = (sum(x) / w for x in (ys[:w], ys[-2 * w : -w], ys[-w:]))
        assert summ[m]["updates"] == len(ys) and summ[m]["last_return"] == pytest.approx(last, abs=1e-12)
        assert abs(last - prev) <= 0.05 * abs(last - first) and summ[m]["converged"] is True, m
        assert last > first, m  # training improved the return


def _stored_regions() -> dict[str, dict[str, Any]]:
    return json.loads((DATA / "regions.json").read_text())


def _grid(rec: dict[str, Any]) -> np.ndarray:
    return np.array([[c == "1" for c in row] for row in rec["safe"]])


def _area(rec: dict[str, Any]) -> float:
    mags, durs = rec["magnitudes"], rec["durations"]
    return float(_grid(rec).sum()) * (mags[1] - mags[0]) * (durs[1] - durs[0])


# the re-simulated cells of each region grid: a magnitude row where M2 and M5 differ most, at the
# durations around both boundaries (indices into the 25 durations)
CHECK_ROW = {"brake": 4, "hdv-accel": 6}
CHECK_COLS = {"brake": (0, 6, 7, 17, 18, 24), "hdv-accel": (0, 12, 13, 17, 18, 23)}
CHECKED = ("m2", "m5", "m5-braking")


@pytest.mark.slow
@pytest.mark.parametrize("scen", ["brake", "hdv-accel"])
def test_stored_region_row_is_what_the_shipped_policies_give(scen: str, cfg: Config) -> None:
    """The stored grids are the shipped controllers': one whole row re-simulated (M2, M5 and
    M5-braking, the latter watched by :class:`~safeplatoon.evaluation.braking.CAVWatch`) gives the
    same safe cells, relaxed steps and CAV minimum ``h``; the axes are reproduce's."""
    from safeplatoon.evaluation.braking import grid_watch, watch_cells

    stored = _stored_regions()[scen]
    (mlo, mhi), (dlo, dhi) = DEFAULT_RANGES[scen]
    mags, durs = np.linspace(mlo, mhi, 25), np.linspace(dlo, dhi, 25)
    for m in stored:
        assert stored[m]["magnitudes"] == pytest.approx(mags.tolist(), abs=1e-12)
        assert stored[m]["durations"] == pytest.approx(durs.tolist(), abs=1e-12)
        assert _grid(stored[m]).sum() == stored[m]["safe_cells"] and stored[m]["cells"] == 625
    row, cols = CHECK_ROW[scen], list(CHECK_COLS[scen])
    watches = grid_watch(cfg, {m: make_controller(get_method(m), cfg) for m in CHECKED})
    regs = safety_regions(cfg, dict(watches), scen, torch.tensor(mags[row : row + 1]),  # type: ignore[arg-type]
                          torch.tensor(durs[cols]))
    for m in CHECKED:
        assert regs[m].safe[0].tolist() == _grid(stored[m])[row, cols].tolist(), m
        if "relaxed_steps" in stored[m]:
            assert regs[m].relaxed_steps[0].tolist() == [stored[m]["relaxed_steps"][row][j] for j in cols], m
    if scen == "brake":
        got = watch_cells(watches["m5-braking"], (1, len(cols)))["cav_min_h"][0]
        assert got == pytest.approx([stored["m5-braking"]["cav_min_h"][row][j] for j in cols], abs=1e-9)
    m2, m5 = _grid(stored["m2"])[row, cols], _grid(stored["m5"])[row, cols]
    assert m2.any() and not m5.all() and (m2 != m5).any()  # cells on both sides of both boundaries


def _evidence(cases: dict[int, CaseStudy], table: dict[str, dict[str, float]]) -> Evidence:
    stored = _stored_regions()
    areas = {s: {m: _area(stored[s][m]) for m in ("m2", "m5")} for s in stored}
    for s in stored:  # the stored area is the cells' (m/s^2 x s)
        assert areas[s]["m5"] == pytest.approx(stored[s]["m5"]["area"], abs=1e-9)
    c1 = {m: cases[1].metrics(m) for m in cases[1].names}
    c2 = {m: cases[2].metrics(m) for m in cases[2].names}
    return Evidence(c1, c2, areas, table, _training())


@pytest.mark.slow
def test_paper_claims_on_the_shipped_evidence(cases: dict[int, CaseStudy],
                                              table: dict[str, dict[str, float]]) -> None:
    """Every paper claim evaluated on the measured evidence gives the full run's verdict
    (README: 9 of the 13 rows hold), with the README's region ratios 2.01 and 1.59."""
    res = {r.id: r for r in evaluate_claims(_evidence(cases, table))}
    assert [c.id for c in CLAIMS if c.id in res] == list(VERDICTS)
    got = {k: (r.reproduced, r.evaluated) for k, r in res.items()}
    assert got == {k: (v, True) for k, v in VERDICTS.items()}
    assert res["region_sc1_m5_over_m2"].measured["ratio"] == pytest.approx(2.01, abs=0.005)
    assert res["region_sc2_m5_over_m2"].measured["ratio"] == pytest.approx(1.59, abs=0.005)
    assert res["sc1_m5_safe"].measured["m5_relaxed_steps"] == 28
    assert math.isclose(res["table_th_m5_near_m2"].measured["m2"], TABLE["m2"][0], abs_tol=ABS)
