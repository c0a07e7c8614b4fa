"""The controller of a registered method (safeplatoon.evaluation.controllers): it takes the
resolved :class:`~safeplatoon.methods.Method`, never a name."""

from __future__ import annotations

import pytest

from safeplatoon.config import ConfigError, build_config
from safeplatoon.evaluation.controllers import make_controller
from safeplatoon.loop.controllers import CarFollowingController, LinearController
from safeplatoon.methods import LINEAR, M1, M2, M5, M5_BRAKING, resolve_method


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
