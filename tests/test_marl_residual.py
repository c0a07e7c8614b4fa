"""The residual action on a car-following prior (``mappo.action: residual``,
safeplatoon.marl.residual): with a zero residual the policy is the CTH-ACC baseline, the prior is
computed from the view the policy sees, its settings travel with the checkpoint, and the policy
acts like the trainer."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from safeplatoon.config import build_config
from safeplatoon.config.linear import LinearConfig
from safeplatoon.loop.controllers import LinearController
from safeplatoon.loop.view import make_view
from safeplatoon.marl import MAPPOTrainer, PolicyController
from safeplatoon.marl.checkpoint import export_policy, load_checkpoint, save_checkpoint
from safeplatoon.marl.mappo import reproducible
from safeplatoon.methods import get_method
from safeplatoon.platoon.simulator import PlatoonState

TINY: dict[str, Any] = {
    "episodes": 2, "envs": 4, "batch_size": 64, "minibatches": 2, "epochs": 1, "hidden": [16, 16],
    "tensorboard": False,
}
NOMINAL = {"k_s": 0.4, "k_v": 0.3, "time_headway": 1.2, "standstill": 2.0}  # not the defaults


def _policy(tmp: Path, **mappo: Any) -> tuple[MAPPOTrainer, dict[str, Any]]:
    cfg = build_config({"platoon": {"steps": 50},
                        "mappo": {**TINY, "observation": "predecessor", "action": "residual", **mappo}})
    with reproducible(1):
        tr = MAPPOTrainer(cfg, cfg.mappo, get_method("m2"), 0)
        tr.iterate()
    save_checkpoint(tmp / "pol.pt", export_policy(tr.state_dict()), kind="policy")
    return tr, load_checkpoint(tmp / "pol.pt", kind="policy")


@pytest.fixture(scope="module")
def zero_residual(tmp_path_factory: pytest.TempPathFactory) -> tuple[PolicyController, LinearController]:
    """A residual M2 policy (non-default prior) whose actor outputs exactly 0, and the baseline
    with that prior's settings."""
    _, pol = _policy(tmp_path_factory.mktemp("zero"), nominal=NOMINAL)
    last = max(k for k in pol["actor"] if k.startswith("net.") and k.endswith(".weight"))
    pol["actor"][last].zero_()
    pol["actor"][last.replace("weight", "bias")].zero_()
    cfg = build_config({"mappo": {"observation": "predecessor"}})  # the config does not say "residual"
    ctrl = PolicyController(pol, cfg, get_method("m2"))
    return ctrl, LinearController(cfg.platoon, LinearConfig(**NOMINAL))


@settings(max_examples=25, deadline=None)
@given(data=st.data())
def test_a_zero_residual_acts_as_the_linear_controller(
    zero_residual: tuple[PolicyController, LinearController], data: st.DataObject
) -> None:
    """On random platoon states the residual policy with a zero actor commands the CTH-ACC law of
    its checkpoint's ``mappo.nominal`` (to the simulator's clip: the prior is applied unclipped)."""
    ctrl, lin = zero_residual
    n, B = 7, 3
    f = st.floats
    s = torch.tensor(data.draw(st.lists(f(0.5, 60.0), min_size=B * n, max_size=B * n)),
                     dtype=torch.float64).reshape(B, n)
    v = torch.tensor(data.draw(st.lists(f(0.0, 30.0), min_size=B * (n + 1), max_size=B * (n + 1))),
                     dtype=torch.float64).reshape(B, n + 1)
    view = make_view(ctrl.layout, PlatoonState(s, v, torch.zeros_like(v), 0), 0.1)
    ctrl.reset(B)
    u = ctrl.act(view)
    pc = ctrl.cfg.platoon
    torch.testing.assert_close(u.clamp(pc.a_min, pc.a_max), lin.act(view), rtol=1e-5, atol=1e-5)
    cav = torch.tensor(pc.cavs)
    by_hand = 0.4 * (s[:, cav - 1] - 2.0 - 1.2 * v[:, cav]) + 0.3 * (v[:, cav - 1] - v[:, cav])
    torch.testing.assert_close(u, by_hand, rtol=1e-5, atol=1e-5)  # unclipped: the sum is clipped later


def test_checkpoint_keeps_the_priors_settings_and_the_policy_acts_like_the_trainer(tmp_path: Path) -> None:
    """A residual run stores ``action``, its ``nominal`` and ``residual_bound`` in the checkpoint
    (both the ``mappo`` entry and the config); its policy, loaded under a config that says nothing
    about the action, adds that prior and commands what the trainer's mean is; a resumed trainer
    gets the same."""
    tr, pol = _policy(tmp_path, nominal=NOMINAL, residual_bound=0.3)
    sd = tr.state_dict()
    for m in (sd["mappo"], sd["config"]["mappo"], pol["mappo"]):
        assert m["action"] == "residual" and m["nominal"] == NOMINAL and m["residual_bound"] == 0.3
    assert build_config(sd["config"]).mappo == tr.mcfg
    cfg = build_config({"mappo": {"observation": "predecessor"}})
    ctrl = PolicyController(pol, cfg, get_method("m2"))
    nom = None if ctrl.residual is None else ctrl.residual.law
    assert nom is not None and (nom.k_s, nom.k_v, nom.s_0) == (0.4, 0.3, 2.0)
    assert ctrl.residual is not None and ctrl.residual.bound == 0.3
    view = make_view(tr.layout, tr.env.sim.state, cfg.platoon.dt)
    with torch.no_grad():
        obs_n = tr.obs_rms.normalize(tr.env._obs(tr.env.sim.state)[0])
        u_tr, _ = tr.safe_mean(obs_n, view, tr.head.predict(view))
        u_abs = tr.actor(obs_n)
    ctrl.reset(view.s.shape[0])
    torch.testing.assert_close(ctrl.act(view).float(), u_tr.float())
    lin = LinearController(cfg.platoon, LinearConfig(**NOMINAL))
    torch.testing.assert_close(u_tr, 0.3 * torch.tanh(u_abs / 0.3) + lin.feedback(view).float())
    assert float((u_tr - u_abs).abs().max()) > 1e-3  # the prior is really there
    save_checkpoint(tmp_path / "ck.pt", sd, kind="train")
    with reproducible(1):
        tr2 = MAPPOTrainer(tr.cfg, tr.mcfg, get_method("m2"), 0)
        tr2.load_state_dict(load_checkpoint(tmp_path / "ck.pt", kind="train"))
        u2, _ = tr2.safe_mean(obs_n, view, tr2.head.predict(view))
    assert torch.equal(u2, u_tr)
