"""The layout-agnostic observation ``neighbours`` (actor window and the critic's per-vehicle rows)."""

from __future__ import annotations

import pytest
import torch

from safeplatoon.config import ConfigError, build_config
from safeplatoon.loop.view import Layout, make_view
from safeplatoon.marl.networks import PooledCritic
from safeplatoon.platoon.simulator import PlatoonState
from safeplatoon.rl.env import PlatoonVecEnv, global_state, observation
from safeplatoon.rl.neighbours import STATE_FEATURES, neighbour_state, obs_dim

S, V, TH = 20.0, 15.0, 1.1


def _state(n: int, gen: torch.Generator, B: int = 3) -> PlatoonState:
    s = 20.0 + 3.0 * torch.randn(B, n, generator=gen, dtype=torch.float64)
    v = 15.0 + torch.randn(B, n + 1, generator=gen, dtype=torch.float64)
    a = torch.randn(B, n + 1, generator=gen, dtype=torch.float64)
    return PlatoonState(s, v, a, 0)


def _obs(n: int, cavs: list[int], st: PlatoonState, **platoon: object) -> torch.Tensor:
    pc = build_config({"platoon": {"n": n, "cavs": cavs, **platoon}}).platoon
    lay = Layout.from_config(pc)
    return observation(lay, make_view(lay, st, pc.dt), S, V, "neighbours", TH, 3)


def test_observation_of_a_cav_is_the_same_in_a_reindexed_or_extended_platoon() -> None:
    """CAV 4 of the paper's 7-vehicle platoon and CAV 14 of a 20-vehicle platoon whose vehicles
    11..17 drive as vehicles 1..7 (the ego's predecessor included) see the same input; CAV 2 of
    the 7 sees what CAV 2 of a 12-vehicle platoon with one more CAV at 11 (out of its window) sees."""
    g = torch.Generator().manual_seed(0)
    small = _state(7, g)
    big = _state(20, g)
    big.s[:, 10:17] = small.s
    big.v[:, 10:18] = small.v  # v_10 .. v_17 = v_0 .. v_7
    o7 = _obs(7, [2, 4], small)
    o20 = _obs(20, [12, 14], big)
    assert o7.shape == o20.shape == (3, 2, obs_dim(3))
    torch.testing.assert_close(o7[:, 1], o20[:, 1], rtol=0, atol=0)
    ext = _state(12, g)
    ext.s[:, :7], ext.v[:, :8] = small.s, small.v
    o12 = _obs(12, [2, 4, 11], ext)
    torch.testing.assert_close(o7[:, 0], o12[:, 0], rtol=0, atol=0)
    # the paper's observation of the same CAV is another size in the other platoon
    lay7 = Layout.from_config(build_config({}).platoon)
    lay20 = Layout.from_config(build_config({"platoon": {"n": 20, "cavs": [12, 14]}}).platoon)
    p7 = observation(lay7, make_view(lay7, small, 0.1), S, V, "predecessor", TH)
    p20 = observation(lay20, make_view(lay20, big, 0.1), S, V, "predecessor", TH)
    assert p7.shape[-1] != p20.shape[-1]


def test_observation_hand_computed_and_cruise_invariant() -> None:
    """Slots of CAV 2 of the paper layout: -3, -2 (vehicles -1, 0) absent, -1 = HDV 1, +1 = HDV 3,
    +2 = CAV 4, +3 = HDV 5; deviations from v_ref = v_1 and s_eq(v_1); the same after shifting every
    vehicle by (T_h dv, dv) along the CAV's spacing rule."""
    g = torch.Generator().manual_seed(1)
    st = _state(7, g, B=1)
    o = _obs(7, [2, 4], st)[0, 0]
    v, s = st.v[0], st.s[0]
    v_ref = v[1]
    s_ref = S + TH * (v_ref - V)
    r = 3
    ego, present, cav = o[:2], o[2 : 2 + 2 * r], o[2 + 2 * r : 2 + 4 * r]
    ds, dv = o[2 + 4 * r : 2 + 6 * r], o[2 + 6 * r :]
    torch.testing.assert_close(ego.double(), torch.stack([s[1] - s_ref, v[2] - v_ref]), rtol=0, atol=1e-6)
    assert present.tolist() == [0, 0, 1, 1, 1, 1] and cav.tolist() == [0, 0, 0, 0, 1, 0]
    want_ds = [0, 0, s[0] - s_ref, s[2] - s_ref, s[3] - s_ref, s[4] - s_ref]
    want_dv = [0, 0, v[1] - v_ref, v[3] - v_ref, v[4] - v_ref, v[5] - v_ref]
    torch.testing.assert_close(ds.double(), torch.tensor([float(x) for x in want_ds], dtype=torch.float64),
                               rtol=0, atol=1e-5)
    torch.testing.assert_close(dv.double(), torch.tensor([float(x) for x in want_dv], dtype=torch.float64),
                               rtol=0, atol=1e-5)
    shifted = PlatoonState(st.s + TH * 2.0, st.v + 2.0, st.a, 0)
    torch.testing.assert_close(_obs(7, [2, 4], shifted), _obs(7, [2, 4], st), rtol=0, atol=1e-5)


def test_observation_respects_the_communication_range() -> None:
    """With one vehicle ahead and one behind in range, only slots -1 and +1 hold a vehicle."""
    st = _state(7, torch.Generator().manual_seed(2), B=1)
    o = _obs(7, [2, 4], st, comm_ahead=1, comm_behind=1)[0, 1]  # CAV 4
    assert o[2:8].tolist() == [0, 0, 1, 1, 0, 0]
    assert o[14:20][[0, 1, 4, 5]].abs().sum() == 0 and o[20:26][[0, 1, 4, 5]].abs().sum() == 0


def test_critic_state_rows_and_value_unchanged_by_padding() -> None:
    g = torch.Generator().manual_seed(3)
    st = _state(7, g)
    is_cav = torch.tensor([False, True, False, True, False, False, False])
    x7 = neighbour_state(st, is_cav, S, V, TH, 7).reshape(3, 7, STATE_FEATURES)
    v0 = st.v[:, :1]
    torch.testing.assert_close(x7[..., 2].double(), st.s - (S + TH * (v0 - V)), rtol=0, atol=1e-5)
    torch.testing.assert_close(x7[..., 4].double(), st.v[:, 1:] - st.v[:, :-1], rtol=0, atol=1e-5)
    assert x7[0, :, 1].tolist() == [0, 1, 0, 1, 0, 0, 0] and bool((x7[..., 0] == 1).all())
    x30 = neighbour_state(st, is_cav, S, V, TH, 30)
    assert x30.shape == (3, 30 * STATE_FEATURES) and float(x30[:, 7 * STATE_FEATURES :].abs().sum()) == 0
    critic = PooledCritic(STATE_FEATURES, [16, 16], "tanh", torch.Generator().manual_seed(0))
    with torch.no_grad():
        v7, v30 = critic(x7.reshape(3, -1)), critic(x30)
        other = neighbour_state(st, ~is_cav, S, V, TH, 7)
        assert float((critic(other) - v7).abs().max()) > 1e-4  # the rows' CAV flags count
    torch.testing.assert_close(v7, v30, rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="pad 5 below"):
        neighbour_state(st, is_cav, S, V, TH, 5)
    # the env's critic state is these rows; the paper kinds keep 2n + 1 entries
    cfg = build_config({"mappo": {"observation": "neighbours"}})
    env = PlatoonVecEnv(cfg, 2)
    _, state, _ = env.reset()
    assert state.shape == (2, 7 * STATE_FEATURES) and env.obs_dim == obs_dim(3)
    assert global_state(st, S, V, "predecessor", TH).shape == (3, 15)


def test_neighbours_config_is_refused_out_of_range() -> None:
    with pytest.raises(ConfigError, match=r"field 'mappo.neighbours'"):
        build_config({"mappo": {"observation": "neighbours", "neighbours": 0}})


def test_flags_reach_the_actor_as_zero_or_one_after_normalisation() -> None:
    """A slot kind never seen by the normaliser (a CAV two slots ahead) is read as 1, not as the
    clip value; the deviations are normalised as before."""
    from safeplatoon.marl.normalizers import RunningMeanStd
    from safeplatoon.rl.neighbours import flag_features

    g = torch.Generator().manual_seed(4)
    seen = _obs(7, [4, 5], _state(7, g, B=50))  # CAV 5's slot -1 is a CAV, no slot -2 ever is
    rms = RunningMeanStd(obs_dim(3), raw=flag_features(3))
    plain = RunningMeanStd(obs_dim(3))
    for r in (rms, plain):
        r.update(seen)
    new = _obs(7, [2, 4], _state(7, g, B=1))[:, 1]  # CAV 4: CAV 2 in slot -2
    cav_m2 = 2 + 2 * 3 + 1  # the cav flag of slot -2
    assert float(new[0, cav_m2]) == 1.0
    assert float(rms.normalize(new)[0, cav_m2]) == 1.0 and float(plain.normalize(new)[0, cav_m2]) == 10.0
    torch.testing.assert_close(rms.normalize(new)[:, 14:], plain.normalize(new)[:, 14:], rtol=0, atol=0)
