"""The controller of a registered method (safeplatoon.evaluation.controllers): it takes the
resolved :class:`~safeplatoon.methods.Method`, never a name."""

from __future__ import annotations

from pathlib import Path

import pytest

from safeplatoon.config import ConfigError, build_config
from safeplatoon.evaluation.controllers import make_controller
from safeplatoon.loop.controllers import CarFollowingController, LinearController
from safeplatoon.marl.checkpoint import export_policy, save_checkpoint
from safeplatoon.marl.mappo import MAPPOTrainer, reproducible
from safeplatoon.methods import LINEAR, M1, M2, M5, M5_BRAKING, get_method, resolve_method


def test_make_controller_refuses_a_name() -> None:
    """A name below the commands is a programming error, said in one line with the way out."""
    msg = (r"^make_controller takes a safeplatoon\.methods\.Method, got str 'm5' "
           r"\(resolve it once: safeplatoon\.methods\.resolve_method\('m5'\)\)$")
    with pytest.raises(TypeError, match=msg):
        make_controller("m5", build_config({}))  # type: ignore[arg-type]


def test_make_controller_runs_the_method_it_is_given() -> None:
    """The method's own barrier, whatever the config's paper default; a config with the braking
    barrier takes the method resolved with it (``resolve_method("m5", "braking")``), and refuses
    a method whose layer runs another barrier in one line; a method without a layer takes any."""
    paper, braking = build_config({}), build_config({"safety": {"cav_barrier": "braking"}})
    ctrl = make_controller(M5_BRAKING, paper)
    assert ctrl.name == "m5-braking" and ctrl.head.cav_barrier == "braking"  # type: ignore[attr-defined]
    assert ctrl.head.layer.barrier.name == "braking"  # type: ignore[attr-defined]
    ctrl = make_controller(resolve_method("m5", "braking"), braking)
    assert ctrl.name == "m5-braking"  # type: ignore[attr-defined]
    refused = (r"^field 'safety\.cav_barrier': the config has the braking barrier, "
               r"controller m5 runs the paper one; ")
    with pytest.raises(ConfigError, match=refused):
        make_controller(M5, braking)
    assert isinstance(make_controller(M1, braking), CarFollowingController)
    assert isinstance(make_controller(LINEAR, braking), LinearController)
    assert make_controller(M2, braking).head.layer is None  # type: ignore[attr-defined]


def _any_layout_policy(path: Path) -> Path:
    """An (untrained) m2-any policy file: the layout-agnostic observation, drawn n = 7 layouts."""
    m = get_method("m2-any")
    cfg = m.training_config(build_config({"mappo": {"envs": 4, "batch_size": 64, "tensorboard": False}}))
    with reproducible(1):
        sd = MAPPOTrainer(cfg, cfg.mappo, m, 0).state_dict()
    save_checkpoint(path, export_policy(sd), kind="policy")
    return path


def test_policy_files_run_an_any_layout_policy_on_a_layout_it_never_saw(tmp_path: Path) -> None:
    """``mappo.policy_files`` gives every command's controller its policy: m2-any on 12 vehicles
    with three CAVs; an unknown key is refused naming the field and the allowed keys; without a
    file m2-any has no shipped policy and says so."""
    pol = _any_layout_policy(tmp_path / "any.pt")
    cfg = build_config({"platoon": {"n": 12, "cavs": [3, 7, 10]},
                        "mappo": {"policy_files": {"m2-any": str(pol)}}})
    ctrl = make_controller(get_method("m2-any"), cfg)
    assert ctrl.layout.cavs == (3, 7, 10)  # type: ignore[attr-defined]
    bad = build_config({"mappo": {"policy_files": {"m9": str(pol)}}})
    with pytest.raises(ConfigError,
                       match=r"^field 'mappo.policy_files': unknown policy 'm9'; allowed keys: m2, "):
        make_controller(M2, bad)
    with pytest.raises(ConfigError, match=r"no shipped m2-any policy"):
        make_controller(get_method("m2-any"), build_config({}))
    # the paper's m2 stays tied to its layout
    with pytest.raises(ConfigError, match=r"policy was trained with platoon.n=7, the config has 12$"):
        make_controller(M2, cfg)
