"""``evaluation/braking.py`` (the runs of reproduce's section "A braking-aware barrier"): its helpers
against independent derivations (the held-out cases, the safe-set sizes, :class:`CAVWatch`). The
section's declared claims on the evidence of these runs are tested in
``tests/test_report_sections_braking.py``.
"""

from __future__ import annotations

import pytest
import torch

from safeplatoon.config import PlatoonConfig, build_config
from safeplatoon.evaluation import braking as bk
from safeplatoon.loop.controllers import CarFollowingController
from safeplatoon.loop.rollout import run
from safeplatoon.methods import REGISTRY
from safeplatoon.platoon.scenarios import make_scenario


def test_held_out_cases_are_the_hdvs_directly_ahead_of_a_cav_and_the_head() -> None:
    cfg = build_config({})  # CAVs {2, 4}: HDVs 1 and 3 are directly ahead
    assert bk.held_out_cases(cfg) == [(1, 4.0, 3.0), (1, 5.0, 3.0), (3, 4.0, 3.0), (3, 5.0, 3.0),
                                      (0, 5.0, 8.0)]
    # a CAV behind a CAV has no HDV case; a CAV behind the head only the head's
    cfg = build_config({"platoon": {"n": 8, "cavs": [1, 4, 5]}})
    assert bk.held_out_cases(cfg) == [(3, 4.0, 3.0), (3, 5.0, 3.0), (0, 5.0, 8.0)]


def _spacing_loop(v: float, v_l: float, tau: float, b_e: float, b_l: float, dt: float) -> float:
    """``S_B`` by stepping the worst-case continuation (barriers docstring, section 2) in plain Python:
    the ego brakes at ``b_e``, the vehicle ahead at ``b_l``, both floored at 0, until both stop."""
    need, gap, e, w = tau * v, 0.0, v, v_l  # gap = s_m - s
    while e > 0 or w > 0:
        gap += dt * (w - e)
        e, w = max(0.0, e - b_e * dt), max(0.0, w - b_l * dt)
        need = max(need, tau * e - gap)
    return need


def test_safe_set_sizes_match_a_stepped_worst_case() -> None:
    cfg = build_config({})
    pc = cfg.platoon
    rows = bk.safe_set_sizes(cfg)
    assert [r["closing_speed"] for r in rows] == list(bk.CLOSING_SPEEDS)
    for r in rows:
        vl = 15.0 - r["closing_speed"]
        assert r["paper"] == pytest.approx(pc.tau * 15.0, abs=1e-12)
        b_e = -pc.a_min
        assert r["braking"] == pytest.approx(_spacing_loop(15.0, vl, pc.tau, b_e, b_e, pc.dt), abs=1e-9)
        assert r["braking_lead8"] == pytest.approx(_spacing_loop(15.0, vl, pc.tau, b_e, 8.0, pc.dt), abs=1e-9)
        assert r["braking"] >= r["paper"] - 1e-12 and r["braking_lead8"] >= r["braking"] - 1e-12
    assert rows[0]["braking"] == pytest.approx(pc.tau * 15.0, abs=1e-12)  # equal braking: the paper's
    assert rows[-1]["braking"] > rows[-1]["paper"] + 1.0  # closing at 5 m/s needs more than tau v


def test_cav_watch_tracks_each_cavs_own_minima_without_changing_the_run() -> None:
    """CAVWatch around M1 in scenario 1: the same trajectory as M1 alone, and its minima are those
    of the recorded CAV states (``h = s - tau v``, ``h_B`` of barriers.braking_h, mean spacing)."""
    from safeplatoon.safety.barriers import braking_h

    cfg = build_config({"scenario": {"name": "brake"}, "platoon": {"steps": 120}})
    pc = cfg.platoon
    scen = make_scenario(cfg.scenario, pc, 1)
    plain = run(cfg, CarFollowingController(pc), batch_size=1, scenario=scen, record=True)
    watch = bk.CAVWatch(CarFollowingController(pc), cfg)
    scen = make_scenario(cfg.scenario, pc, 1)
    res = run(cfg, watch, batch_size=1, scenario=scen, record=True)
    tp, tw = plain.trajectory, res.trajectory
    assert tp is not None and tw is not None
    assert torch.equal(tp.s, tw.s) and torch.equal(tp.v, tw.v)
    cav = torch.tensor(pc.cavs)
    s, v, vl = tw.s[:, 0, cav - 1], tw.v[:, 0, cav], tw.v[:, 0, cav - 1]  # states 0..T-1, the acting ones
    st = watch.stats()
    assert watch.steps == pc.steps
    assert float(st["cav_min_h"][0]) == pytest.approx(float((s - pc.tau * v).min()), abs=1e-12)
    hb = braking_h(s, v, vl, tau=pc.tau, a_min=pc.a_min, lead_brake=-pc.a_min, dt=pc.dt)
    assert float(st["cav_min_h_braking"][0]) == pytest.approx(float(hb.min()), abs=1e-12)
    assert float(st["cav_min_h_braking"][0]) <= float(st["cav_min_h"][0])  # h_B <= h (barriers P1)
    assert float(st["cav_mean_spacing"][0]) == pytest.approx(float(s.mean()), abs=1e-12)
    cells = bk.watch_cells(watch, (1, 1))
    assert cells == {"cav_min_h": [[float(st["cav_min_h"][0])]],
                     "cav_min_h_braking": [[float(st["cav_min_h_braking"][0])]]}


def test_pairs_are_the_registered_braking_variants() -> None:
    assert bk.PAIRS == (("m4", "m4-braking"), ("m5", "m5-braking"))
    assert bk.VARIANTS == ("m4-braking", "m5-braking")
    assert REGISTRY["m5-braking"].label != REGISTRY["m5"].label  # the section's table labels


def test_layouts_of_the_watch_config() -> None:
    """CAVWatch reads ``lead_brake`` from the safety section (default ``|a_min|``)."""
    cfg = build_config({"safety": {"lead_brake": 8.0}})
    w = bk.CAVWatch(CarFollowingController(PlatoonConfig()), cfg)
    assert w._kw["lead_brake"] == 8.0
    assert bk.CAVWatch(CarFollowingController(PlatoonConfig()), build_config({}))._kw["lead_brake"] == 5.0
