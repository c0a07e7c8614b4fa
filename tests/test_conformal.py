"""Conformal behaviour prediction (paper Sec. III-C, SPEC 8): threshold, scores, E_con, coverage,
checkpoints, adaptive conformal inference. Tiny data throughout (the module fixture trains once)."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from safeplatoon.config import Config, ConfigError, PlatoonConfig, ScenarioConfig, build_config
from safeplatoon.conformal import (
    ConformalConfig,
    ConformalPredictor,
    bound_trace,
    collect_rollouts,
    conformal_index,
    conformal_threshold,
    coverage_report,
    default_predictor_path,
    e_con,
    fit_predictor,
    load_default_predictor,
    load_predictor,
    nonconformity_scores,
    recalibrate_for_controller,
    threshold_at_levels,
    window_gather,
)
from safeplatoon.loop.controllers import CarFollowingController
from safeplatoon.loop.prediction import AccelerationPredictor, OraclePredictor
from safeplatoon.loop.view import CAVView, Layout, make_view
from safeplatoon.platoon.scenarios import make_scenario
from safeplatoon.platoon.simulator import PlatoonSimulator

# --------------------------------------------------------------------------- threshold


def test_threshold_hand_made_scores() -> None:
    r = torch.tensor([0.5, 0.1, 0.3, 0.9, 0.7])  # sorted: 0.1 0.3 0.5 0.7 0.9, N = 5
    assert conformal_threshold(r, 0.5) == pytest.approx(0.5)  # p = ceil(6 * 0.5) = 3
    assert conformal_threshold(r, 0.34) == pytest.approx(0.7)  # p = ceil(3.96) = 4
    assert conformal_threshold(r, 0.2) == pytest.approx(0.9)  # p = ceil(4.8) = 5 = N
    assert conformal_threshold(r, 0.1) == math.inf  # p = ceil(5.4) = 6 > N: the appended +inf
    assert conformal_threshold(torch.zeros(0), 0.5) == math.inf  # no calibration data
    # exact boundaries of the rank: (N+1)(1-eps) integral
    assert conformal_index(99, 0.01) == 99
    assert conformal_index(98, 0.01) == 99  # ceil(98.01): infinite with 98 scores
    assert conformal_threshold(torch.arange(98.0), 0.01) == math.inf
    assert conformal_threshold(torch.arange(99.0), 0.01) == 98.0
    assert conformal_index(999, 0.1) == 900  # 1000 * 0.9 in floats is 900.0000000000001


@pytest.mark.parametrize("eps", [0.0, 1.0, -0.1, 1.5, float("nan"), float("inf")])
def test_threshold_refuses_eps_outside_open_unit_interval(eps: float) -> None:
    with pytest.raises(ValueError, match="eps"):
        conformal_threshold(torch.rand(10), eps)


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(0, 10, allow_nan=False, width=32), min_size=0, max_size=60),
    st.integers(1, 999),
)
def test_threshold_matches_formula_with_exact_rank(scores: list[float], k: int) -> None:
    eps = k / 1000
    n = len(scores)
    p = -(-((n + 1) * (1000 - k)) // 1000)  # ceil((N+1)(1-eps)) in integers
    expected = [*sorted(scores), math.inf][p - 1]
    got = conformal_threshold(torch.tensor(scores, dtype=torch.float64), eps)
    assert got == expected


def test_threshold_at_levels_agrees_and_extends() -> None:
    r = torch.sort(torch.rand(200, dtype=torch.float64)).values
    alphas = torch.tensor([0.01, 0.05, 0.1, 0.5, 0.9])
    got = threshold_at_levels(r, alphas, cap=10.0)
    want = torch.tensor([min(conformal_threshold(r, float(a)), 10.0) for a in alphas], dtype=torch.float64)
    assert torch.equal(got, want)
    edge = threshold_at_levels(r, torch.tensor([-0.2, 0.0, 1.0, 1.3]), cap=10.0)
    assert edge.tolist() == [10.0, 10.0, 0.0, 0.0]  # whole space (cap) / empty set


# --------------------------------------------------------------------------- scores and E_con


def test_nonconformity_score_ignores_ego_and_padding() -> None:
    lay = Layout.from_config(PlatoonConfig(n=4, cavs=[2, 3], comm_ahead=1, comm_behind=1))
    # windows: CAV 2 sees 1 | 2 | 3, CAV 3 sees 2 | 3 | 4
    a_true = torch.tensor([[[1.0, 0.0, 2.0], [0.5, 0.0, -1.0]]])
    a_hat = torch.tensor([[[0.8, 9.0, 2.5], [0.5, -7.0, 0.5]]])  # big ego errors must not count
    R = nonconformity_scores(a_true, a_hat, lay)
    assert R[0].tolist() == pytest.approx([0.5, 1.5])
    lay2 = Layout.from_config(PlatoonConfig(n=3, cavs=[1], comm_ahead=2, comm_behind=0))
    # CAV 1 sees two padded slots and itself only: no neighbour, score 0
    R2 = nonconformity_scores(torch.full((2, 1, 3), 4.0), torch.zeros(2, 1, 3), lay2)
    assert R2.tolist() == [[0.0], [0.0]]


def test_e_con_hand_computation() -> None:
    # n = 2, x = [s1, v1, s2, v2]; HDV-2 candidate h = s2 - tau v2 - k (s1 - tau v1), tau .3, k .4
    c1 = torch.tensor([-0.4, 0.12, 1.0, -0.3], dtype=torch.float64)
    g = torch.tensor([[0.0], [1.0], [0.0], [0.0]], dtype=torch.float64)  # vehicle 1 is the CAV
    # |c1|'1 = 1.82, |c1|'|g|1 = 0.12 -> E = C * 1.94
    C = torch.tensor([[0.5, 2.0], [0.0, 1.0]], dtype=torch.float64)  # (B=2, m=2)
    c1_qp = torch.stack([torch.stack([c1, 2 * c1, 0 * c1]), torch.stack([c1, c1, c1])])  # (m, NH=3, 4)
    E = e_con(C, c1_qp, g)
    assert E.shape == (2, 2, 3)
    want = torch.tensor(
        [[[0.97, 1.94, 0.0], [3.88, 3.88, 3.88]], [[0.0, 0.0, 0.0], [1.94, 1.94, 1.94]]], dtype=torch.float64
    )
    assert torch.allclose(E, want)
    Eb = e_con(C, c1_qp.expand(2, 2, 3, 4), g)  # batched forms give the same
    assert torch.allclose(Eb, want)
    E0 = e_con(C, c1.expand(2, 2, 4), g, constraint_dims=0)  # one constraint per QP
    assert torch.allclose(E0, C * 1.94)


def test_oracle_predictor_gives_zero_scores_and_zero_margin() -> None:
    cfg = Config()
    pc = cfg.platoon
    B = 3
    sim = PlatoonSimulator(pc, B, seed=1)
    scen = make_scenario(ScenarioConfig(name="hdv-accel"), pc, B, generator=sim.generator)
    lay = Layout.from_config(pc)
    ctrl = CarFollowingController(pc)
    ctrl.reset(B)
    oracle = OraclePredictor(sim, scen)
    c1 = torch.rand(lay.m, 4, 2 * pc.n, dtype=torch.float64)
    g = torch.rand(2 * pc.n, lay.m, dtype=torch.float64)
    worst = 0.0
    for _ in range(80):  # through the start of HDV 5's acceleration (t = 1 s)
        view = make_view(lay, sim.state, pc.dt)
        u = ctrl.act(view)
        full = torch.zeros(B, pc.n + 1, dtype=torch.float64)
        full[:, list(pc.cavs)] = u
        oracle.cav_accel = full
        pred = oracle.predict(view)
        new = sim.step(u, scen)
        R = nonconformity_scores(window_gather(lay, new.a), pred.a_hat, lay)
        worst = max(worst, float(R.max()))
        assert torch.equal(e_con(pred.bound, c1, g), torch.zeros(B, lay.m, 4, dtype=torch.float64))
    assert worst < 1e-9


# --------------------------------------------------------------------------- config


def test_conformal_config_defaults_and_one_line_errors() -> None:
    c = Config().conformal
    assert (c.eps, c.lr, c.share) == (0.01, 1e-3, "vehicle")
    assert c.scenario.name == "training"
    for bad, field in (
        ({"eps": 1.2}, "conformal.eps"),
        ({"bogus": 1}, "conformal.bogus"),
        ({"train_frac": 0.9}, "conformal.train_frac"),
        ({"hidden": []}, "conformal.hidden"),
        ({"scenario": {"name": "nope"}}, "conformal.scenario.name"),
    ):
        with pytest.raises(ConfigError) as ei:
            build_config({"conformal": bad})
        msg = str(ei.value)
        assert field in msg and "\n" not in msg


# --------------------------------------------------------------------------- learned predictor

NOISY = {"platoon": {"hdv_noise_std": 0.1}}
TINY = {
    "envs": 10,
    "steps": 300,
    "hidden": [16, 16],
    "max_epochs": 12,
    "patience": 4,
    "train_frac": 0.4,
    "val_frac": 0.1,
    "cal_frac": 0.4,
    "test_frac": 0.1,
    "eps": 0.1,
    "seed": 3,
}


@pytest.fixture(scope="module")
def fitted() -> tuple[Config, ConformalConfig, ConformalPredictor]:
    cfg = build_config({**NOISY, "conformal": TINY})
    ccfg = cfg.conformal
    res = fit_predictor(cfg, CarFollowingController(cfg.platoon), ccfg)
    return cfg, ccfg, res.predictor


@pytest.fixture(scope="module")
def fresh(fitted):  # fresh held-out rollouts, another seed than any fitting data
    cfg, ccfg, _ = fitted
    return collect_rollouts(cfg, CarFollowingController(cfg.platoon), ccfg, envs=8, steps=300, seed=12345)


def test_predictor_protocol_and_shapes(fitted) -> None:
    cfg, _, pred = fitted
    assert isinstance(pred, AccelerationPredictor)
    sim = PlatoonSimulator(cfg.platoon, 4, seed=0)
    view = make_view(pred.layout, sim.state, cfg.platoon.dt)
    p = pred.predict(view)
    assert p.a_hat.shape == (4, 2, 13) and p.bound.shape == (4, 2)
    assert bool((p.a_hat[:, ~pred.layout.mask] == 0).all())  # padded slots hold 0
    assert torch.all(p.bound == pred.threshold) and 0 < pred.threshold < 10
    # one net per vehicle in range (share="vehicle"): 5 HDVs, 2 CAVs
    assert pred.hdv_net is not None and pred.hdv_net.K == 5
    assert pred.cav_net is not None and pred.cav_net.K == 2
    # a vehicle gets the same prediction in every window it appears in (shared state)
    lay = pred.layout
    v3 = p.a_hat[:, lay.idx == 3]
    assert torch.allclose(v3, v3[:, :1].expand_as(v3))


@pytest.mark.parametrize("eps", [0.1, 0.01])
def test_empirical_coverage_on_fresh_rollouts(fitted, fresh, eps: float) -> None:
    _, _, pred0 = fitted
    pred = pred0.with_eps(eps)
    n_cal = pred.cal_scores.numel()
    assert conformal_index(n_cal, eps) <= n_cal  # a finite threshold
    rep = coverage_report(pred, fresh, torch.arange(fresh.E))
    cov = rep["test"]["coverage"]
    # Tolerance: 3 standard deviations of the coverage estimate, counting both the binomial
    # spread of the test estimate and that of the calibration quantile, each at the number of
    # (rollout, step) rows (the m scores of one step share most vehicles, so they count once).
    n_test_rows = rep["test"]["n"] / pred.layout.m
    n_cal_rows = n_cal / pred.layout.m
    tol = 3 * math.sqrt(eps * (1 - eps) * (1 / n_test_rows + 1 / n_cal_rows))
    assert cov >= 1 - eps - tol, (cov, tol)
    # and not trivially conservative: at most 1 - eps + 1/(N_cal+1) (exchangeable, no ties) + tol
    assert cov <= 1 - eps + 1 / (n_cal + 1) + tol, (cov, tol)
    assert rep["per_type"]["hdv"]["coverage"] >= cov  # single errors are covered more often
    assert rep["per_type"]["cav"]["n"] > 0


def test_coverage_test_can_fail_with_a_too_small_threshold(fitted, fresh) -> None:
    _, _, pred = fitted
    p = pred.with_eps(0.1)
    p.threshold = float(torch.quantile(p.cal_scores, 0.5))  # a wrong, median threshold
    rep = coverage_report(p, fresh, torch.arange(fresh.E))
    assert rep["test"]["coverage"] < 0.7


def test_save_load_predict_identical(fitted, tmp_path) -> None:
    cfg, _, pred = fitted
    path = tmp_path / "p.pt"
    pred.save(path)
    back = load_predictor(path, cfg.platoon)
    sim = PlatoonSimulator(cfg.platoon, 5, seed=2)
    scen = make_scenario(ScenarioConfig(), cfg.platoon, 5, generator=sim.generator)
    ctrl = CarFollowingController(cfg.platoon)
    a, b = pred.with_eps(0.1, adaptive=True), load_predictor(path, cfg.platoon, adaptive=True)
    for _ in range(20):
        view = make_view(pred.layout, sim.state, cfg.platoon.dt)
        p1, p2 = pred.predict(view), back.predict(view)
        assert torch.equal(p1.a_hat, p2.a_hat) and torch.equal(p1.bound, p2.bound)
        q1, q2 = a.predict(view), b.predict(view)
        assert torch.equal(q1.bound, q2.bound)
        sim.step(ctrl.act(view), scen)
    assert back.threshold == pred.threshold and back.eps == pred.eps
    c = pred.with_eps(0.1, adaptive=True)
    c.aci_max_bound = 2.5
    c.save(tmp_path / "aci.pt")
    back_c = load_predictor(tmp_path / "aci.pt")
    assert back_c.adaptive and back_c.aci_max_bound == 2.5 and back_c.aci_gamma == c.aci_gamma
    prov = back.provenance
    assert prov["controller"] == "m1" and prov["seed"] == 3 and prov["samples"]["cal"] > 0
    assert prov["config"]["platoon"]["hdv_noise_std"] == 0.1 and prov["torch_version"] == torch.__version__
    ck = torch.load(path, weights_only=True)
    assert ck["format"] == "safeplatoon.conformal_predictor" and ck["version"] == 1


def test_a_threshold_floor_raises_C_only_below_it_and_survives_a_save(fitted, tmp_path) -> None:
    cfg, _, pred = fitted
    q = pred.threshold
    assert pred.threshold_floor is None and "threshold_floor" not in pred.to_checkpoint()
    hi, lo = pred.with_threshold_floor(q + 0.25), pred.with_threshold_floor(q / 2)
    assert hi.threshold == q + 0.25 and lo.threshold == q  # max(quantile, floor)
    assert pred.with_threshold_floor(1e6).threshold == pred.cap  # still capped at a_max - a_min
    assert torch.equal(hi.cal_scores, pred.cal_scores)
    hi.save(tmp_path / "hi.pt")
    back = load_predictor(tmp_path / "hi.pt", cfg.platoon)
    assert back.threshold == q + 0.25 and back.threshold_floor == q + 0.25
    assert back.with_eps(0.1).threshold == max(pred.with_eps(0.1).threshold, q + 0.25)
    sim = PlatoonSimulator(cfg.platoon, 3, seed=4)
    got = back.predict(make_view(pred.layout, sim.state, cfg.platoon.dt))
    assert torch.all(got.bound == q + 0.25)
    # a predictor saved without a floor keeps its bytes (the key is written only where set)
    pred.save(tmp_path / "a.pt")
    pred.with_eps(pred.eps).save(tmp_path / "b.pt")
    assert (tmp_path / "a.pt").read_bytes() == (tmp_path / "b.pt").read_bytes()
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ConfigError, match="field 'threshold_floor'"):
            pred.with_threshold_floor(bad)


def _one_line_error(path, platoon=None) -> str:
    with pytest.raises(ConfigError) as ei:
        load_predictor(path, platoon)
    msg = str(ei.value)
    assert "\n" not in msg and msg.startswith("field 'predictor'")
    return msg


def test_bad_checkpoints_are_refused(fitted, tmp_path) -> None:
    _, _, pred = fitted
    good = tmp_path / "good.pt"
    pred.save(good)
    raw = good.read_bytes()
    (tmp_path / "trunc.pt").write_bytes(raw[: len(raw) // 2])
    (tmp_path / "junk.pt").write_bytes(b"definitely not a checkpoint" * 10)
    torch.save({"format": "safeplatoon.policy", "version": 1}, tmp_path / "policy.pt")
    torch.save(torch.zeros(3), tmp_path / "tensor.pt")
    ck = pred.to_checkpoint()
    ck["version"] = 99
    torch.save(ck, tmp_path / "future.pt")
    ck = pred.to_checkpoint()
    del ck["nets"]
    torch.save(ck, tmp_path / "nonets.pt")
    assert "not a readable checkpoint" in _one_line_error(tmp_path / "trunc.pt")
    assert "not a readable checkpoint" in _one_line_error(tmp_path / "junk.pt")
    assert "safeplatoon.policy" in _one_line_error(tmp_path / "policy.pt")
    assert "not a conformal predictor checkpoint" in _one_line_error(tmp_path / "tensor.pt")
    assert "version 99" in _one_line_error(tmp_path / "future.pt")
    assert "malformed" in _one_line_error(tmp_path / "nonets.pt")
    assert "does not exist" in _one_line_error(tmp_path / "missing.pt")
    other = PlatoonConfig(n=7, cavs=[3, 5])
    msg = _one_line_error(good, other)
    assert "cavs=[2, 4]" in msg and "cavs=[3, 5]" in msg
    assert "range ahead=2" in _one_line_error(good, PlatoonConfig(comm_ahead=2))
    # a view of another layout is refused by predict as well
    sim = PlatoonSimulator(other, 1)
    with pytest.raises(ConfigError, match="made for"):
        pred.predict(make_view(Layout.from_config(other), sim.state, 0.1))


def test_shipped_default_predictor() -> None:
    path = default_predictor_path()
    assert path.is_file() and path.stat().st_size < 1_000_000
    assert (path.parent / "README.md").is_file()
    pred = load_default_predictor(PlatoonConfig())
    assert pred.eps == 0.01 and 0 < pred.threshold < 1.0
    assert pred.provenance["controller"] == "m1"
    with pytest.raises(ConfigError, match="made for n=7"):
        load_default_predictor(PlatoonConfig(n=8, cavs=[2, 4]))


# --------------------------------------------------------------------------- adaptive CI


def _view(lay: Layout, k: int, a_last: torch.Tensor) -> CAVView:
    z = torch.zeros(1, lay.m, lay.W, dtype=torch.float64)
    s = torch.full_like(z, 20.0) * lay.mask
    v = torch.full_like(z, 15.0) * lay.mask
    return CAVView(lay, s, v, v.clone(), a_last * lay.mask, k, 0.1)


def test_adaptive_update_rule_and_reset(fitted) -> None:
    _, _, pred = fitted
    eps, gam = 0.1, 0.05
    aci = pred.with_eps(eps, adaptive=True)
    aci.aci_gamma = gam
    lay = aci.layout
    zero = torch.zeros(1, lay.m, lay.W, dtype=torch.float64)
    p0 = aci.predict(_view(lay, 0, zero))
    assert torch.allclose(aci.alpha, torch.full((1, 2), eps, dtype=torch.float64))
    miss = p0.a_hat + 5.0  # both CAVs' neighbours far outside the bound
    aci.predict(_view(lay, 1, miss))
    assert torch.allclose(aci.alpha, torch.full((1, 2), eps - gam * (1 - eps), dtype=torch.float64))
    p2 = aci.predict(_view(lay, 1, miss))  # same step again: no second update
    assert torch.allclose(aci.alpha, torch.full((1, 2), eps - gam * (1 - eps), dtype=torch.float64))
    aci.predict(_view(lay, 2, p2.a_hat))  # perfect prediction: err = 0
    want = eps - gam * (1 - eps) + gam * eps
    assert torch.allclose(aci.alpha, torch.full((1, 2), want, dtype=torch.float64))
    aci.reset(mask=torch.tensor([True]))
    aci.predict(_view(lay, 3, miss))  # no previous prediction after the reset: no update
    assert torch.allclose(aci.alpha, torch.full((1, 2), eps, dtype=torch.float64))


def test_adaptive_bound_widens_in_scenario_2(fitted) -> None:
    cfg, _, pred = fitted
    ctrl = CarFollowingController(cfg.platoon)
    scen = ScenarioConfig(name="hdv-accel")
    static = bound_trace(pred, cfg, ctrl, scen, steps=120)
    adaptive = bound_trace(pred.with_eps(pred.eps, adaptive=True), cfg, ctrl, scen, steps=120)
    on = slice(12, 55)  # HDV 5 at +2.5 m/s^2 from t = 1 s for 4.5 s (outcomes one step later)
    assert torch.all(static["C"] == pred.threshold)
    assert static["covered"][on].float().mean() < 0.5  # the static bound misses the shift
    assert adaptive["C"][on].max() == pytest.approx(pred.cap)  # ACI widens up to the whole range
    assert adaptive["covered"][on].float().mean() > static["covered"][on].float().mean()
    assert torch.all(adaptive["C"][:10] <= pred.threshold + 1e-12)  # no misses yet: not wider
    capped = pred.with_eps(pred.eps, adaptive=True)
    capped.aci_max_bound = 1.0
    c1 = bound_trace(capped, cfg, ctrl, scen, steps=120)["C"]
    assert c1.max() == pytest.approx(1.0) and torch.equal(c1[:10], adaptive["C"][:10])


def test_type_sharing_builds_one_net_per_type() -> None:
    cfg = build_config(
        {**NOISY, "conformal": {**TINY, "share": "type", "envs": 6, "steps": 100, "max_epochs": 3}}
    )
    res = fit_predictor(cfg, CarFollowingController(cfg.platoon))
    p = res.predictor
    assert p.hdv_net is not None and p.hdv_net.K == 1 and p.cav_net is not None and p.cav_net.K == 1
    assert res.coverage["test"]["n"] > 0 and math.isfinite(p.threshold)


class _Renamed(CarFollowingController):
    name = "policy-v2"


def test_recalibrate_for_changed_controller_warm_starts(fitted) -> None:
    cfg, ccfg, pred = fitted
    small = ccfg.model_copy(update={"envs": 6, "steps": 100, "max_epochs": 2})
    res = recalibrate_for_controller(cfg, _Renamed(cfg.platoon), pred, small)
    new = res.predictor
    assert new.provenance["controller"] == "policy-v2" and new.provenance["data"]["envs"] == 6
    assert new.hdv_net is not pred.hdv_net  # a copy was trained, the old predictor is untouched
    assert new.cal_scores.numel() == res.splits["cal"].numel() * 100 * 2
