"""SUMO backend (safeplatoon.backends.sumo) against the native simulator and a textbook IDM.

The agreement tests need the optional extra (``pip install 'safeplatoon[sumo]'``) and skip
cleanly without it; the refusal tests (missing extra, bad config) run everywhere.
"""

from __future__ import annotations

import math
import sys

import pytest
import torch

from safeplatoon.backends import sumo as sb
from safeplatoon.commands.simulate import metrics_to_json, trajectory_rows
from safeplatoon.config import Config, ConfigError, build_config
from safeplatoon.loop.controllers import CarFollowingController
from safeplatoon.loop.rollout import RunResult, run
from safeplatoon.platoon.scenarios import Scenario

D = torch.float64
TOL_V = 1e-9  # velocity agreement demanded of the SUMO backend


class ConstantCAVs:
    """CAVs commanded constant accelerations (while faster than ``v_stop``; then 0)."""

    name = "const"

    def __init__(self, u: list[float], v_stop: float = -1.0) -> None:
        self.u = torch.tensor(u, dtype=D)
        self.v_stop = v_stop
        self.B = 1

    def reset(self, batch_size: int) -> None:
        self.B = batch_size

    def act(self, view) -> torch.Tensor:  # type: ignore[no-untyped-def]
        _, v, _ = view.ego
        return torch.where(v > self.v_stop, self.u.expand_as(v), torch.zeros_like(v))

    def stats(self) -> dict[str, torch.Tensor]:
        return {}


def _idm_cfg(**over: object) -> Config:
    plat = {"hdv_model": "idm", "m1_model": "idm", "integrator": "semi-implicit"}
    plat |= over.pop("platoon", {})  # type: ignore[arg-type]
    return build_config({"platoon": plat, **over})


def _both(cfg: Config, ctrl: object, batch_size: int = 1) -> tuple[RunResult, RunResult]:
    rn = run(cfg, ctrl, batch_size=batch_size, record=True)  # type: ignore[arg-type]
    rs = sb.run(cfg, ctrl, batch_size=batch_size, record=True)  # type: ignore[arg-type]
    return rn, rs


def _max_dv(rn: RunResult, rs: RunResult, env: int = 0) -> float:
    """max |v_native - v_sumo| over the steps SUMO simulated (all of them without a collision)."""
    K = int(rs.metrics["episode_steps"][env])
    tn, ts = rn.trajectory, rs.trajectory
    assert tn is not None and ts is not None
    dv = (tn.v[: K, env] - ts.v[: K, env]).abs().max()
    if K == tn.v.shape[0]:
        dv = torch.maximum(dv, (tn.final_v[env] - ts.final_v[env]).abs().max())
    return float(dv)


# ----------------------------------------------------------------------------- everywhere
def test_missing_extra_is_one_line(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "libsumo", None)  # `import libsumo` raises ImportError
    with pytest.raises(sb.SumoUnavailable) as ei:
        sb.import_libsumo()
    msg = str(ei.value)
    assert "\n" not in msg and msg.startswith("field 'backend'")
    assert "pip install 'safeplatoon[sumo]'" in msg
    assert isinstance(ei.value, ConfigError)  # the CLI turns it into exit code 2
    cfg = _idm_cfg(scenario={"name": "brake"})
    with pytest.raises(sb.SumoUnavailable):  # refused before any step
        sb.run(cfg, CarFollowingController(cfg.platoon))


def test_refusals_before_work() -> None:
    with pytest.raises(ConfigError, match=r"^field 'platoon.hdv_noise_std'"):
        sb.check_sumo_config(_idm_cfg(platoon={"hdv_noise_std": 0.3}))
    with pytest.raises(ConfigError, match=r"^field 'drivers.population'"):
        sb.check_sumo_config(_idm_cfg(drivers={"population": "noisy"}))
    with pytest.raises(ConfigError, match=r"^field 'platoon.steps'"):
        sb.check_sumo_config(_idm_cfg(platoon={"steps": 10_000}))  # 1000 s at 15 m/s > 10 km
    with pytest.raises(ConfigError, match=r"^field 'sumo.net_file'"):
        sb.check_sumo_config(_idm_cfg(sumo={"net_file": "/nonexistent/net.xml"}))
    with pytest.raises(ConfigError, match=r"^field 'sumo.hdv_type_params'"):
        build_config({"sumo": {"hdv_type_params": {"tau": 1.0}}})  # a mapped attribute
    with pytest.raises(ConfigError, match=r"^field 'sumo.hdv_model'"):
        build_config({"sumo": {"hdv_model": "fvd"}})
    sb.check_sumo_config(_idm_cfg())  # the paper's 1000 steps fit the committed lane


def test_committed_network_is_one_long_lane() -> None:
    cfg = Config()
    assert sb.lane_length(sb.net_file(cfg.sumo)) == 10_000.0


def test_vtype_mapping() -> None:
    """Our IDM fields -> SUMO vType attributes (sumo_config docstring)."""
    cfg = _idm_cfg()
    vals = {"v0": 31.0, "T": 1.2, "s0": 1.7, "a": 0.9, "b": 1.8, "delta": 4.0}
    t = sb.hdv_type(vals, cfg)
    assert t["carFollowModel"] == "IDM"
    assert (float(t["maxSpeed"]), float(t["desiredMaxSpeed"]), float(t["tau"]), float(t["minGap"])) == (
        31.0, 31.0, 1.2, 1.7)
    assert (float(t["accel"]), float(t["decel"]), float(t["apparentDecel"]), float(t["delta"])) == (
        0.9, 1.8, 1.8, 4.0)
    assert float(t["emergencyDecel"]) == 5.0 == -cfg.platoon.a_min
    assert float(t["stepping"]) == cfg.platoon.dt and t["speedDev"] == "0" and float(t["sigma"]) == 0.0
    k = sb.hdv_type(vals, _idm_cfg(sumo={"hdv_model": "krauss"}))
    assert k["carFollowModel"] == "Krauss" and float(k["sigma"]) == 0.5 and "delta" not in k


# ----------------------------------------------------------------------------- with libsumo
@pytest.fixture
def needs_sumo() -> None:
    """Skip cleanly without the optional extra (CI installs it)."""
    pytest.importorskip("libsumo")


@pytest.mark.usefixtures("needs_sumo")
@pytest.mark.parametrize("scenario", [{"name": "brake"}, {"name": "sine"},
                                      {"name": "brake", "magnitude": 5.0, "duration": 6.0}])
def test_idm_agrees_with_native_semi_implicit(scenario: dict[str, object]) -> None:
    """IDM HDVs, M1 (IDM) CAVs, 1000 steps: the whole run to 1e-9 in velocity."""
    cfg = _idm_cfg(scenario=scenario)
    rn, rs = _both(cfg, CarFollowingController(cfg.platoon))
    assert int(rs.metrics["episode_steps"][0]) == cfg.platoon.steps
    assert _max_dv(rn, rs) < TOL_V
    assert rn.trajectory is not None and rs.trajectory is not None
    assert (rn.trajectory.s - rs.trajectory.s).abs().max() < 1e-7
    for k in ("collision", "collision_any_vehicle", "h_nonnegative"):
        assert torch.equal(rn.metrics[k], rs.metrics[k])
    for k in ("min_spacing", "min_h", "avg_time_headway", "aave"):
        assert rn.metrics[k].item() == pytest.approx(rs.metrics[k].item(), abs=1e-7)
    # and the native Euler run is measurably different (the comparison can fail)
    re = run(cfg.model_copy(update={"platoon": cfg.platoon.model_copy(update={"integrator": "euler"})}),
             CarFollowingController(cfg.platoon), record=True)
    assert _max_dv(re, rs) > 1e-3


@pytest.mark.usefixtures("needs_sumo")
def test_heterogeneous_idm_population_agrees_per_env_and_splits() -> None:
    """Drawn IDM drivers (per env and vehicle): each env to 1e-9; a batch split into parts
    run separately and merged equals the whole batch exactly."""
    cfg = _idm_cfg(platoon={"steps": 400}, scenario={"name": "brake", "magnitude": 4.0},
                   drivers={"population": "heterogeneous", "heterogeneous_model": "idm"})
    ctrl = CarFollowingController(cfg.platoon)
    rn, rs = _both(cfg, ctrl, batch_size=3)
    for b in range(3):
        assert _max_dv(rn, rs, b) < TOL_V
    parts = [sb.run(cfg, ctrl, batch_size=3, record=True, envs=[2]),
             sb.run(cfg, ctrl, batch_size=3, record=True, envs=[0, 1])]
    merged = sb.merge_results([parts[1], parts[0]])
    for k in rs.metrics:
        assert torch.equal(merged.metrics[k], rs.metrics[k]), k
    assert merged.trajectory is not None and rs.trajectory is not None
    assert torch.equal(merged.trajectory.v, rs.trajectory.v)
    assert torch.equal(merged.trajectory.s, rs.trajectory.s)


@pytest.mark.usefixtures("needs_sumo")
@pytest.mark.parametrize(
    ("ctrl", "over"),
    [
        # CAV 2 accelerates into its leader (HDV 1)
        (ConstantCAVs([1.0, 0.0]), {"scenario": {"name": "brake", "magnitude": 0.0}}),
        # CAV 2 brakes hard to 10 m/s; HDV 3 (SUMO's IDM, weak b) runs into it
        (ConstantCAVs([-5.0, 0.0], v_stop=10.0),
         {"scenario": {"name": "brake", "magnitude": 0.0}, "platoon": {"hdv_params": {3: {"b": 1.0}}}}),
        # scenario 2 of the paper: HDV 5 accelerates into CAV 4 (M1 CAVs)
        (None, {"scenario": {"name": "hdv-accel", "magnitude": 2.5, "duration": 4.5}}),
    ],
)
def test_same_collision_step(ctrl: object, over: dict[str, object]) -> None:
    cfg = _idm_cfg(**over)
    ctrl = ctrl or CarFollowingController(cfg.platoon)
    rn, rs = _both(cfg, ctrl)
    fct_n = rn.metrics["first_collision_time"].item()
    assert fct_n > 0  # the scenario does collide natively
    assert rs.metrics["first_collision_time"].item() == pytest.approx(fct_n, abs=1e-12)
    K = int(rs.metrics["episode_steps"][0])
    assert K == round(fct_n / cfg.platoon.dt)  # the episode ended at that collision
    assert bool(rs.metrics["collision_any_vehicle"][0])
    assert _max_dv(rn, rs) < TOL_V  # up to and including the collision step
    ts = rs.trajectory
    assert ts is not None and torch.equal(ts.v[K:, 0], ts.final_v[0].expand(ts.v.shape[0] - K, -1))


@pytest.mark.usefixtures("needs_sumo")
def test_override_then_release_agrees() -> None:
    """hdv-accel: the HDV commanded for 2 s, then handed back to SUMO's IDM (speed mode 27) and
    braking harder than its ``b`` (but not beyond ``-a_min``, where a released vehicle is not
    clamped in SUMO: module docstring): agreement to 1e-9 over the run."""
    cfg = _idm_cfg(platoon={"steps": 400}, scenario={"name": "hdv-accel", "magnitude": 1.0, "duration": 2.0})
    rn, rs = _both(cfg, CarFollowingController(cfg.platoon))
    assert rn.trajectory is not None
    assert rn.trajectory.a[:, 0, 5].min() < -1.5  # it brakes harder than its b after release
    assert _max_dv(rn, rs) < TOL_V


@pytest.mark.usefixtures("needs_sumo")
def test_sumo_idm_is_textbook_idm_with_emergency_clamp() -> None:
    """One SUMO step of an IDM driver from random states against the textbook IDM
    ``a (1 - (v/v0)^delta - (s*/s)^2)``, ``s* = s0 + max(0, v T + v (v - v_l) / (2 sqrt(a b)))``,
    clipped below at ``-emergencyDecel`` (written out here, not taken from safeplatoon.platoon.models),
    and our ``models.idm`` against the same formula."""
    from safeplatoon.platoon.models import build_params, hdv_acceleration

    cfg = _idm_cfg(platoon={"n": 2, "cavs": [2], "steps": 1})
    pc = cfg.platoon
    vals = {"v0": 30.0, "T": 1.3, "s0": 2.0, "a": 1.2, "b": 1.6, "delta": 4.0}
    p = build_params(_idm_cfg(platoon={"n": 2, "cavs": [2], "hdv_params": {1: vals}}).platoon)
    g = torch.Generator().manual_seed(1)
    scen = Scenario("brake", pc, 1)  # magnitude 0: the head keeps its start velocity
    worst = 0.0
    with sb.SumoPlatoon(cfg) as sim:
        for _ in range(40):
            s1 = 3.0 + 40.0 * torch.rand((), generator=g, dtype=D).item()
            v1 = 25.0 * torch.rand((), generator=g, dtype=D).item()
            vl = 25.0 * torch.rand((), generator=g, dtype=D).item()
            hdv = [dict(vals), dict(vals)]
            st = sim.begin(hdv, torch.tensor([s1, 20.0], dtype=D), torch.tensor([vl, v1, 15.0], dtype=D), 1)
            new = sim.step(torch.zeros(1, 1, dtype=D), scen)
            a_sumo = (new.v[0, 1] - st.v[0, 1]).item() / pc.dt
            two_sqrt_ab = 2 * math.sqrt(vals["a"] * vals["b"])
            s_star = vals["s0"] + max(0.0, v1 * vals["T"] + v1 * (v1 - vl) / two_sqrt_ab)
            a_txt = vals["a"] * (1 - (v1 / vals["v0"]) ** vals["delta"] - (s_star / s1) ** 2)
            a_ref = max(a_txt, -5.0, -v1 / pc.dt)  # emergencyDecel = -a_min; v >= 0
            worst = max(worst, abs(a_sumo - a_ref))
            ours = hdv_acceleration(torch.tensor([[s1, 20.0]], dtype=D), torch.tensor([[v1, 15.0]], dtype=D),
                                    torch.tensor([[vl, v1]], dtype=D), p)[0, 0].item()
            assert ours == pytest.approx(a_txt, rel=1e-12, abs=1e-12)
    assert worst < 1e-8  # (v' - v) / dt loses ~1e-14 / 0.1


@pytest.mark.usefixtures("needs_sumo")
def test_krauss_runs_deterministically_per_seed() -> None:
    cfg = _idm_cfg(platoon={"steps": 300}, scenario={"name": "brake"}, sumo={"hdv_model": "krauss"})
    ctrl = CarFollowingController(cfg.platoon)
    r1 = sb.run(cfg, ctrl, batch_size=2, record=True)
    r2 = sb.run(cfg, ctrl, batch_size=2, record=True)
    assert r1.trajectory is not None and r2.trajectory is not None
    assert torch.equal(r1.trajectory.v, r2.trajectory.v)
    assert (r1.trajectory.v[:, 0] - r1.trajectory.v[:, 1]).abs().max() > 1e-3  # sigma: env seeds differ
    assert bool((r1.trajectory.v >= 0).all())
    r0 = sb.run(cfg.model_copy(update={"sumo": cfg.sumo.model_copy(update={"sigma": 0.0})}), ctrl,
                batch_size=2, record=True)
    assert r0.trajectory is not None and torch.equal(r0.trajectory.v[:, 0], r0.trajectory.v[:, 1])


@pytest.mark.usefixtures("needs_sumo")
def test_outputs_have_the_native_structure() -> None:
    """The same trajectory rows and metrics (plus episode_steps) as the native backend."""
    cfg = _idm_cfg(platoon={"steps": 50}, scenario={"name": "brake"})
    rn, rs = _both(cfg, CarFollowingController(cfg.platoon))
    rows_n, rows_s = trajectory_rows(rn, cfg), trajectory_rows(rs, cfg)
    assert len(rows_n) == len(rows_s) and [r[:3] for r in rows_n] == [r[:3] for r in rows_s]
    mn, ms = metrics_to_json(rn), metrics_to_json(rs)
    assert set(ms) == set(mn) | {"episode_steps"} and ms["episode_steps"] == 50
    assert all(type(ms[k]) is type(mn[k]) for k in mn)
