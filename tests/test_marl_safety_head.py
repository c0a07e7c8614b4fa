"""The safety layer of the any-layout methods (safeplatoon.marl.safety_head.AnyLayoutSafetyHead):
one layer per layout group on two shared gains, the padded agents kept out of every QP."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch

from safeplatoon.config import ConfigError, PlatoonConfig, build_config
from safeplatoon.conformal import ConformalPredictor, default_predictor_path
from safeplatoon.conformal.nets import EnsembleMLP
from safeplatoon.evaluation.controllers import make_controller
from safeplatoon.loop.rollout import run
from safeplatoon.marl.checkpoint import export_policy, save_checkpoint
from safeplatoon.marl.mappo import MAPPOTrainer, reproducible
from safeplatoon.marl.safety_head import AnyLayoutSafetyHead, make_safety_head
from safeplatoon.methods import M5, get_method
from safeplatoon.rl.layouts import LayoutMixEnv
from safeplatoon.safety import CBFLayer

TINY: dict[str, Any] = {
    "episodes": 2, "envs": 4, "batch_size": 64, "minibatches": 2, "epochs": 1, "hidden": [16, 16],
    "tensorboard": False,
}
MIX = {"n": 5, "n_max": 9, "cavs": 1, "cavs_max": 3, "groups": 2}


@pytest.fixture(scope="module")
def type_predictor(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A type-shared predictor file (untrained nets: the layer needs predictions, not good ones)."""
    g = torch.Generator().manual_seed(0)
    hdv, cav = EnsembleMLP(1, 3, [8], generator=g), EnsembleMLP(1, 4, [8], generator=g)
    pred = ConformalPredictor(PlatoonConfig(), hdv, cav, "type",
                              torch.linspace(0, 0.2, 201, dtype=torch.float64), 0.05)
    path = tmp_path_factory.mktemp("pred") / "type.pt"
    pred.save(path)
    return path


def _cfg(pfile: Path, **mappo: Any) -> Any:
    return build_config({"platoon": {"steps": 40},
                         "mappo": {**TINY, "predictor_file": str(pfile), "observation": "neighbours",
                                   **mappo}})


def test_grouped_head_is_each_groups_own_layer_and_keeps_padded_agents_out(type_predictor: Path) -> None:
    """Two layout groups of different n and CAV counts in one padded batch: every real CAV's safe
    action is exactly that of a plain CBFLayer of its group's layout (same initial gains) on the
    group's own unpadded view and predictions; padded agents get u_safe 0, never relaxed; the
    gradient reaches both shared gains."""
    m5any = get_method("m5-any")
    cfg = _cfg(type_predictor, layouts=MIX)
    env = LayoutMixEnv(cfg, 8, seed=2)  # n = 8 with CAVs 2, 5, 7 and n = 6 with CAVs 3, 6
    assert len({e.m for e in env.envs}) == 2  # the groups differ in their CAV count (agents padded)
    head = AnyLayoutSafetyHead(m5any, cfg, [e.pc for e in env.envs])
    group = torch.repeat_interleave(torch.arange(2), torch.tensor([e.E for e in env.envs]))
    _, _, view = env.reset()
    for _ in range(30):  # the CAVs close on their predecessors (an episode is 40 steps)
        view = env.step(torch.full((8, env.m), 2.0)).view
    u = torch.full((8, env.m), 3.0, dtype=torch.float64, requires_grad=True)  # a hard push: the layer acts
    pred = head.predict(view, group)
    out = head(u, view, pred, group)
    safety = cfg.safety.model_copy(update={"mode": "coop-cp", "k_rule": "scale"})  # 3 CAVs ahead of HDV 8
    lo = 0
    acted = 0
    for g, e in enumerate(env.envs):
        rows = slice(lo, lo + e.E)
        _, _, v_g = e._obs(e.sim.state)
        p_g = head._predictors[g].predict(v_g)
        ref = CBFLayer(e.pc, safety)(u.detach()[rows, : e.m], v_g, p_g)
        assert torch.equal(out.u_safe.detach()[rows, : e.m], ref.u_safe)
        assert torch.equal(out.relaxed[rows, : e.m], ref.relaxed.bool())
        assert torch.equal(pred.a_hat[rows, : e.m, env.layout.ahead - e.layout.ahead:][..., : e.layout.W],
                           p_g.a_hat)
        assert bool((out.u_safe[rows, e.m:] == 0).all()) and not bool(out.relaxed[rows, e.m:].any())
        acted += int((ref.u_safe.abs() > 1e-6).sum())
        lo += e.E
    assert acted > 0
    out.u.sum().backward()
    assert head.gamma_cav_raw.grad is not None and head.gamma_hdv_raw.grad is not None
    assert bool(torch.isfinite(head.gamma_cav_raw.grad).all())
    assert {k for k, _ in head.named_parameters()} == {"gamma_cav_raw", "gamma_hdv_raw"}


def test_m5_any_trains_over_layout_groups_and_runs_on_a_three_cav_layout(type_predictor: Path,
                                                                         tmp_path: Path) -> None:
    """m5-any collects over layout groups with the layer acting and its gains learned; its (short)
    policy runs on 10 vehicles with CAVs 2, 5, 8 (a layout it never saw) under the brake scenario:
    the layer intervenes, nothing is NaN."""
    m = get_method("m5-any")
    c0 = _cfg(type_predictor, layouts=MIX, batch_size=800)  # 200 steps of 4 envs: the gaps close
    cfg = m.training_config(c0.model_copy(update={"platoon": c0.platoon.model_copy(update={"steps": 300})}))
    assert cfg.safety.k_rule == "scale"  # recorded: the layer scales k where 3 CAVs are ahead of an HDV
    with reproducible(1):
        tr = MAPPOTrainer(cfg, cfg.mappo, m, 0)
        row = tr.iterate()
        sd = tr.state_dict()
    assert row["interventions"] > 0 and torch.isfinite(torch.tensor(row["pg_loss"]))
    assert row["gamma_cav"] != 1.0  # the shared gain moved: the gradient went through the QPs
    assert set(sd["safety"]) == {"gamma_cav_raw", "gamma_hdv_raw"}
    assert sd["predictor"]["share"] == "type"
    pol = tmp_path / "m5any.pt"
    save_checkpoint(pol, export_policy(sd), kind="policy")
    run_cfg = build_config({"platoon": {"n": 10, "cavs": [2, 5, 8], "steps": 120},
                            "scenario": {"name": "brake"},
                            "mappo": {"predictor_file": str(type_predictor),
                                      "policy_files": {"m5-any": str(pol)}}})
    ctrl = make_controller(m, run_cfg)
    res = run(run_cfg, ctrl, batch_size=3, record=True, seed=7)
    assert int(res.stats["interventions"].sum()) > 0
    tr_ = res.trajectory
    assert tr_ is not None and bool(torch.isfinite(tr_.a).all()) and bool(torch.isfinite(tr_.s).all())


def test_any_layout_layer_refusals(type_predictor: Path) -> None:
    """Without a predictor file, or with the shipped (vehicle-keyed) one, a layered any-layout
    method is refused naming the field; a layered paper method with mappo.layouts too."""
    m5any = get_method("m5-any")
    with pytest.raises(ConfigError, match=r"^field 'mappo.predictor_file': m5-any needs a predictor for "
                                          r"any layout \(conformal.share: type; "):
        make_safety_head(m5any, build_config({}))
    with pytest.raises(ConfigError, match=r"^field 'predictor': '.*default\.pt': 'conformal.share': this "
                                          r"predictor has share 'vehicle'"):
        make_safety_head(m5any, build_config({"mappo": {"predictor_file": str(default_predictor_path())}}),
                         [PlatoonConfig(n=9, cavs=[1, 5])])
    cfg = _cfg(type_predictor, layouts=MIX)
    with pytest.raises(ConfigError, match=r"^field 'mappo.layouts': training over layouts runs a layer per "
                                          r"layout group only for the any-layout methods .* allowed: m2, "
                                          r"m2-any, m3-any, m4-any, m5-any, or no mappo.layouts$"):
        MAPPOTrainer(cfg, cfg.mappo, M5, 0)


def test_registry_has_a_layered_any_layout_method_per_safety_mode() -> None:
    for mid, mode in (("m3-any", "noncoop"), ("m4-any", "coop"), ("m5-any", "coop-cp")):
        m = get_method(mid)
        assert m.any_layout and m.layer == mode and m.trainable and not m.benchmark
        assert m.training_config(build_config({})).mappo.observation == "neighbours"
