"""Property test of the CBF layer: one step from a safe state stays safe (forward invariance)."""

from __future__ import annotations

import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from safeplatoon.config import PlatoonConfig
from safeplatoon.loop.prediction import OraclePredictor, Prediction
from safeplatoon.loop.view import KIND_CAV, make_view
from safeplatoon.platoon.scenarios import HeadCommand
from safeplatoon.platoon.simulator import PlatoonSimulator, PlatoonState
from safeplatoon.safety import CBFLayer, SafetyConfig
from safety_support import D, gather_slots, set_gains

TOL = 1e-9


class _Anything:
    """Test scenario: the head applies ``a0`` and follower ``veh`` ignores its model and applies
    ``a_veh`` (both anything within the physical limits)."""

    def __init__(self, a0: float, veh: int, a_veh: float) -> None:
        self.a0, self.veh, self.a_veh = a0, veh, a_veh

    def head(self, k: int, v0: torch.Tensor) -> HeadCommand:
        return HeadCommand("accel", torch.full_like(v0, self.a0))

    def override(self, k: int, v: torch.Tensor) -> tuple[int, torch.Tensor, torch.Tensor] | None:
        if self.veh == 0:
            return None
        B = v.shape[0]
        return self.veh, torch.ones(B, dtype=torch.bool), torch.full((B,), self.a_veh, dtype=v.dtype)


def _h(s: torch.Tensor, v: torch.Tensor, tau: float) -> torch.Tensor:
    return s - tau * v[:, 1:]  # (B, n): column i-1 = vehicle i


def _h_suf(layer: CBFLayer, h: torch.Tensor, kk: int, q: int) -> torch.Tensor:
    stc = layer.structure
    i = int(stc.hdv_vehicle[kk, q])
    out = h[:, i - 1].clone()
    for c in range(stc.NC):
        if stc.K[kk, q, c] != 0:
            out -= float(stc.K[kk, q, c]) * h[:, int(stc.cav_vehicle[kk, c]) - 1]
    return out


@st.composite
def _case(draw: st.DrawFn) -> dict:
    n = draw(st.integers(2, 8))
    cavs = sorted(draw(st.sets(st.integers(1, n), min_size=1, max_size=n)))
    ahead = draw(st.one_of(st.none(), st.integers(0, n - 1)))
    behind = draw(st.one_of(st.none(), st.integers(0, n - 1)))
    mode = draw(st.sampled_from(["noncoop", "coop", "coop-cp"]))
    fl = lambda lo, hi: st.floats(lo, hi, allow_nan=False, allow_infinity=False)  # noqa: E731
    m, nh = len(cavs), n - len(cavs)
    return {
        "n": n, "cavs": cavs, "ahead": ahead, "behind": behind, "mode": mode,
        "v": draw(st.lists(fl(1.0, 30.0), min_size=n + 1, max_size=n + 1)),
        "h_cav": draw(st.lists(fl(0.0, 30.0), min_size=m, max_size=m)),
        "extra": draw(st.lists(fl(0.0, 20.0), min_size=n, max_size=n)),
        "g_cav": draw(st.lists(fl(0.05, 10.0), min_size=m, max_size=m)),  # gamma dt <= 1
        "g_hdv": draw(st.lists(fl(0.05, 10.0), min_size=nh, max_size=nh)),
        "u_nom": draw(st.lists(fl(-8.0, 8.0), min_size=m, max_size=m)),
        "cav_guess": draw(st.lists(fl(-5.0, 5.0), min_size=n + 1, max_size=n + 1)),
        "bound": draw(fl(0.0, 1.0)),
        "a0": draw(fl(-5.0, 5.0)),
        "veh": draw(st.sampled_from([0] + [i for i in range(1, n + 1) if i not in cavs])),  # head or HDV
        "a_veh": draw(fl(-5.0, 5.0)),
    }


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_case())
def test_one_step_forward_invariance(case: dict) -> None:
    """From a random safe state (``h_j >= 0`` for every CAV, ``h_suf >= 0`` for every HDV
    constraint of every QP) with oracle HDV predictions, the head and one follower doing anything
    within ``[a_min, a_max]`` and arbitrary predictions of the other CAVs:

    - every CAV whose QP needed no relaxation has ``h_j(k+1) >= (1 - gamma_j dt) h_j >= 0`` after
      the real simulator step (its constraint holds with its own applied input), and in general
      ``h_j(k+1) >= (1 - gamma_j dt) h_j - dt delta_j``;
    - every HDV constraint of the QP of CAV ``j_k`` has ``h_suf(k+1) >= (1 - gamma_i dt) h_suf -
      dt sigma_i``, so ``h_suf(k+1) >= 0`` when its slack is zero -- along the ego's own plan
      (every CAV of the QP applies ``u_hat + u_safe`` of that QP). In the non-cooperative layer
      ``S_i = {ego}``, so this also holds for the real step.

    Exact because forward Euler gives ``h(k+1) = h(k) + dt (L_f h + L_g h u)`` exactly (see
    ``test_lie_derivatives_match_simulated_differences``); with
    ``L_f h + L_g h u >= -gamma h - slack`` this is ``h(k+1) >= (1 - gamma dt) h(k) - dt slack``,
    and ``1 - gamma dt >= 0`` requires **gamma dt <= 1** (drawn gains are in [0.05, 10], dt = 0.1).
    Actuator clipping by the simulator does not interfere: the QP keeps every planned CAV
    acceleration inside ``[a_min, a_max]``, and the oracle's HDV accelerations are the clipped ones
    the simulator applies. Velocities start at >= 1 m/s > |a_min| dt, so the velocity floor at 0
    never acts. The coop-cp margin is only a tightening (``E_con >= 0``).
    """
    pc = PlatoonConfig(n=case["n"], cavs=case["cavs"], comm_ahead=case["ahead"], comm_behind=case["behind"])
    layer = CBFLayer(pc, SafetyConfig(mode=case["mode"], k_rule="scale"), debug=True)
    set_gains(layer, torch.tensor(case["g_cav"], dtype=D), torch.tensor(case["g_hdv"], dtype=D))
    stc, lay, tau, dt = layer.structure, layer.layout, pc.tau, pc.dt
    n, m = pc.n, lay.m
    # ---- a safe state: CAV h drawn >= 0, HDV h = (largest sum_j k_i h_j over the QPs) + extra
    v = torch.tensor([case["v"]], dtype=D)
    h = torch.zeros(1, n, dtype=D)
    for num, j in enumerate(pc.cavs):
        h[0, j - 1] = case["h_cav"][num]
    need = torch.zeros(n, dtype=D)
    for kk in range(m):
        for q in range(stc.NH):
            if stc.hdv_ok[kk, q]:
                i = int(stc.hdv_vehicle[kk, q])
                need[i - 1] = max(float(need[i - 1]), float(h[0, i - 1] - _h_suf(layer, h, kk, q)[0]))
    for i in pc.hdvs:
        h[0, i - 1] = need[i - 1] + case["extra"][i - 1]
    s = h + tau * v[:, 1:]
    state = PlatoonState(s, v, torch.zeros_like(v), 5)
    scen = _Anything(case["a0"], case["veh"], case["a_veh"])
    sim = PlatoonSimulator(pc, 1)
    sim.reset(state)
    oracle = OraclePredictor(sim, scen).predict(make_view(lay, state, dt)).a_hat
    guess = gather_slots(lay, torch.tensor([case["cav_guess"]], dtype=D))
    a_hat = torch.where(lay.kind == KIND_CAV, guess, oracle)  # other CAVs: arbitrary guesses
    pred = Prediction(a_hat, torch.full((1, m), case["bound"], dtype=D))
    view = make_view(lay, state, dt)
    u_nom = torch.tensor([case["u_nom"]], dtype=D)
    with torch.no_grad():
        out = layer(u_nom, view, pred)
        T = layer.cbf_terms(u_nom, view, pred)
    assert bool((out.qp_status == 0).all())
    assert bool(((out.u >= pc.a_min - TOL) & (out.u <= pc.a_max + TOL)).all())
    g_cav, g_hdv = layer.gamma_cav.detach(), layer.gamma_hdv.detach()
    hdv_no = {i: q for q, i in enumerate(layer.hdv_vehicles)}

    def delta_min(j: int) -> float:
        gj = float(g_cav[pc.cavs.index(j)])
        return max(0.0, tau * pc.a_min - float(v[0, j - 1] - v[0, j]) - gj * float(h[0, j - 1]))

    # ---- the real step: each CAV's own constraint
    sim.reset(state)
    new = sim.step(out.u, scen)
    h1 = _h(new.s, new.v, tau)
    for num, j in enumerate(pc.cavs):
        lower = (1 - float(g_cav[num]) * dt) * float(h[0, j - 1]) - dt * delta_min(j)
        assert float(h1[0, j - 1]) >= lower - TOL
        if not bool(out.relaxed[0, num]):
            assert float(h1[0, j - 1]) >= -TOL
    # ---- each QP's plan: its CAV and HDV constraints
    for kk in range(m):
        plan = out.u.clone()
        for c in range(stc.NC):
            if stc.cav_ok[kk, c]:
                plan[0, int(stc.cav_id[kk, c])] = T.u_hat[0, kk, c] + out.w[0, kk, c]
        sim.reset(state)
        new = sim.step(plan, scen)
        h1 = _h(new.s, new.v, tau)
        for c in range(stc.NC):
            if stc.cav_ok[kk, c]:
                j = int(stc.cav_vehicle[kk, c])
                gj = float(g_cav[int(stc.cav_id[kk, c])])
                lower = (1 - gj * dt) * float(h[0, j - 1]) - dt * delta_min(j)
                assert float(h1[0, j - 1]) >= lower - TOL
        for q in range(stc.NH):
            if not stc.hdv_ok[kk, q]:
                continue
            i = int(stc.hdv_vehicle[kk, q])
            hs0 = float(_h_suf(layer, h, kk, q)[0])
            hs1 = float(_h_suf(layer, h1, kk, q)[0])
            sigma = max(0.0, float(out.w[0, kk, stc.sig0 + q]))
            assert hs0 >= -TOL
            assert hs1 >= (1 - float(g_hdv[hdv_no[i]]) * dt) * hs0 - dt * sigma - TOL
            if sigma <= 1e-12:
                assert hs1 >= -TOL
        if case["mode"] == "noncoop":  # S_i = {ego}: the real step is the plan for its HDVs
            assert torch.allclose(plan[0, kk], out.u[0, kk])
