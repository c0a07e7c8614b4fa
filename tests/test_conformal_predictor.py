"""The conformal predictor on any layout (safeplatoon.conformal.predictor): a type-shared predictor
(``share: type``) serves every layout through ``for_layout``; a ``share: vehicle`` one is refused."""

from __future__ import annotations

import pytest
import torch

from safeplatoon.config import ConfigError, PlatoonConfig
from safeplatoon.conformal import ConformalPredictor, default_predictor_path, load_predictor
from safeplatoon.conformal.nets import EnsembleMLP
from safeplatoon.loop.view import Layout, make_view
from safeplatoon.platoon.simulator import PlatoonState

PAPER = PlatoonConfig()  # n = 7, CAVs 2, 4, whole-platoon range
OTHER = PlatoonConfig(n=12, cavs=[3, 7, 10], comm_ahead=2, comm_behind=3)


def _nets(seed: int = 0) -> tuple[EnsembleMLP, EnsembleMLP]:
    g = torch.Generator().manual_seed(seed)
    hdv, cav = EnsembleMLP(1, 3, [8, 8], generator=g), EnsembleMLP(1, 4, [8], generator=g)
    with torch.no_grad():  # a normalisation of its own, so that the test sees it applied
        hdv.x_mean.copy_(torch.tensor([[20.0, 15.0, 15.0]]))
        hdv.x_std.copy_(torch.tensor([[5.0, 2.0, 2.0]]))
        hdv.y_std.fill_(0.7)
    return hdv, cav


def _type_predictor(platoon: PlatoonConfig = PAPER) -> ConformalPredictor:
    hdv, cav = _nets()
    scores = torch.linspace(0.0, 1.0, 401, dtype=torch.float64)
    return ConformalPredictor(platoon, hdv, cav, "type", scores, 0.05, provenance={"note": "test"})


def _state(n: int, B: int = 5, seed: int = 1) -> PlatoonState:
    g = torch.Generator().manual_seed(seed)
    s = 10 + 20 * torch.rand(B, n, generator=g, dtype=torch.float64)
    v = 10 + 10 * torch.rand(B, n + 1, generator=g, dtype=torch.float64)
    a = torch.randn(B, n + 1, generator=g, dtype=torch.float64)
    return PlatoonState(s, v, a, 3)


def test_type_shared_predictor_on_another_layout_is_its_nets_on_each_vehicles_own_inputs() -> None:
    """On 12 vehicles with CAVs 3, 7, 10 and a range of 2 ahead / 3 behind (never seen by the
    predictor, made for the paper's platoon), every HDV slot of every CAV's window holds exactly
    the HDV net's output on that vehicle's own ``(s_i, v_i, v_{i-1})`` (clipped to the
    acceleration bounds), computed here vehicle by vehicle from the state; the bound is ``C``."""
    base = _type_predictor()
    pred = base.for_layout(OTHER)
    lay = Layout.from_config(OTHER)
    st = _state(OTHER.n)
    out = pred.predict(make_view(lay, st, OTHER.dt))
    assert out.a_hat.shape == (5, 3, lay.W)
    assert torch.equal(out.bound, torch.full((5, 3), base.threshold, dtype=out.bound.dtype))
    assert pred.threshold == base.threshold and pred.cal_scores.equal(base.cal_scores)
    checked = 0
    for k in range(lay.m):
        for w in range(lay.W):
            i = int(lay.idx[k, w])
            if not bool(lay.mask[k, w]) or i == 0 or i in OTHER.cavs:
                continue
            x = torch.stack([st.s[:, i - 1], st.v[:, i], st.v[:, i - 1]], dim=-1).float()[None]
            want = base.hdv_net(x)[0].to(torch.float64).clamp(PAPER.a_min, PAPER.a_max)
            assert torch.equal(out.a_hat[:, k, w], want), (k, w, i)
            checked += 1
    assert checked == 13  # CAV 3: HDVs 1, 2, 4, 5, 6; CAV 7: 5, 6, 8, 9; CAV 10: 8, 9, 11, 12
    # the predictor for the paper's layout refuses the other view, pointing at for_layout
    with pytest.raises(ConfigError, match=r"\(serve another layout with for_layout\)$"):
        base.predict(make_view(lay, st, OTHER.dt))


def test_for_layout_is_refused_for_a_vehicle_shared_predictor_and_another_step() -> None:
    shipped = load_predictor(default_predictor_path(), PAPER)
    assert shipped.share == "vehicle" and not shipped.layout_agnostic
    with pytest.raises(ConfigError) as ei:
        shipped.for_layout(OTHER)
    msg = str(ei.value)
    assert "\n" not in msg
    assert msg.startswith("field 'conformal.share': this predictor has share 'vehicle' (one net per "
                          "vehicle index of n=7, cavs=[2, 4], ")
    assert msg.endswith("serves that layout only; allowed for any layout: share 'type' (safeplatoon "
                        "calibrate with conformal.share: type)")
    with pytest.raises(ConfigError, match=r"^field 'predictor': '.*default\.pt': 'conformal.share': "):
        load_predictor(default_predictor_path(), OTHER, any_layout=True)
    with pytest.raises(ConfigError, match=r"^field 'predictor': calibrated at dt=0\.1, a=\[-5, 5\]; this "
                                          r"platoon has dt=0\.2, a=\[-5, 5\]: recalibrate for it$"):
        _type_predictor().for_layout(OTHER.model_copy(update={"dt": 0.2}))


def test_type_shared_checkpoint_round_trip_on_another_layout(tmp_path) -> None:
    """Saved and loaded with ``any_layout=True`` for another platoon: the same nets, scores and
    threshold, the same predictions as ``for_layout``; without ``any_layout`` the other layout is
    still refused (the file's own layout is its signature)."""
    base = _type_predictor()
    path = tmp_path / "p.pt"
    base.save(path)
    back = load_predictor(path, OTHER, any_layout=True)
    direct = base.for_layout(OTHER)
    assert back.layout.cavs == (3, 7, 10) and back.share == "type"
    assert back.threshold == base.threshold and torch.equal(back.cal_scores, base.cal_scores)
    view = make_view(Layout.from_config(OTHER), _state(OTHER.n), OTHER.dt)
    assert torch.equal(back.predict(view).a_hat, direct.predict(view).a_hat)
    assert back.provenance["calibrated_layout"]["cavs"] == [2, 4]
    # a served predictor saves as one of its new layout and loads back the same
    direct.save(tmp_path / "q.pt")
    again = load_predictor(tmp_path / "q.pt", OTHER)
    assert torch.equal(again.predict(view).a_hat, direct.predict(view).a_hat)
    with pytest.raises(ConfigError, match=r"recalibrate with 'safeplatoon calibrate' for this layout$"):
        load_predictor(path, OTHER)


def test_type_shared_predictor_serves_a_layout_without_hdvs_in_range() -> None:
    """All three vehicles are CAVs: the HDV net has no vehicle to serve and is kept, not refused."""
    pc = PlatoonConfig(n=3, cavs=[1, 2, 3])
    pred = _type_predictor().for_layout(pc)
    out = pred.predict(make_view(Layout.from_config(pc), _state(3), pc.dt))
    assert out.a_hat.shape == (5, 3, 5) and bool(torch.isfinite(out.a_hat).all())
