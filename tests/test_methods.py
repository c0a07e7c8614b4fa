"""The method registry (safeplatoon.methods): SPEC section 4, a variant is one entry, and the
braking-barrier variants `m4-braking` / `m5-braking` with their one lookup."""

from __future__ import annotations

import pytest
import torch

from safeplatoon.config import ConfigError, build_config
from safeplatoon.evaluation.controllers import make_controller
from safeplatoon.loop.rollout import run
from safeplatoon.marl.policy import PolicyController, shipped_log_path, shipped_policy_path
from safeplatoon.methods import (
    BARRIER_VARIANTS,
    BENCHMARK,
    BENCHMARK_WITH_LINEAR,
    BRAKING,
    LEARNED,
    M1,
    M2,
    M5,
    M5_BRAKING,
    METHOD_IDS,
    PAPER_LEARNED,
    REGISTRY,
    ROBUST,
    SHIPPED,
    TRAINABLE,
    UNLAYERED,
    Method,
    _index,
    get_method,
    require_method,
    resolve_method,
)


def test_registry_is_the_spec_table() -> None:
    # SPEC section 4 / paper Sec. IV, written out independently of the registry
    spec = {"m1": ("none", False), "m2": ("none", True), "m3": ("noncoop", True),
            "m4": ("coop", True), "m5": ("coop-cp", True)}
    assert BENCHMARK == tuple(spec) and METHOD_IDS[:5] == tuple(spec)
    assert {k: (REGISTRY[k].safety, REGISTRY[k].learned) for k in BENCHMARK} == spec
    # the paper's learned methods, the braking-barrier variants, the robust-mix ones
    assert TRAINABLE == ("m2", "m3", "m4", "m5", "m4-braking", "m5-braking", "m2-robust", "m5-robust",
                         "m2-any", "m3-any", "m4-any", "m5-any")
    assert SHIPPED == TRAINABLE[:-4]  # the any-layout policies are not shipped
    # the E_con ablation and the lead-bounded barrier variants run m4's / m5's policies
    lead = ("m4-informed", "m5-informed", "m4-jerk", "m5-jerk")
    assert LEARNED == (*TRAINABLE[:4], "m5-no-econ", *TRAINABLE[4:6], *lead, *TRAINABLE[6:])
    assert M1.label == "M1 pure car-following" and M5.label == "M5 safe-MARL with CP"
    for m in SHIPPED:
        mt = get_method(m)
        assert shipped_policy_path(mt).name == f"{m}.pt" and shipped_log_path(mt).name == f"{m}.log.csv"


def test_bad_entries_are_refused() -> None:
    with pytest.raises(ValueError, match="safety"):
        Method("x", "x", "fast", "car-following")
    with pytest.raises(ValueError, match="policy"):
        Method("x", "x", "none", "mappo")
    with pytest.raises(ValueError, match="twice"):
        _index(M1, M1)
    with pytest.raises(ValueError, match="unknown method"):
        _index(M1, M5.variant("m5-x"))  # its policy m5 is not registered


def test_a_variant_is_one_entry(monkeypatch: pytest.MonkeyPatch) -> None:
    """M5's trained policy behind the layer without the conformal margin (the E_con ablation)."""
    v = M5.variant("m5-no-econ", name="safe-MARL with CP, layer w/o E_con", safety="coop")
    assert (v.base, v.policy, v.benchmark, v.trainable, v.policy_file) == ("m5", "m5", False, False, "m5.pt")
    monkeypatch.setitem(REGISTRY, v.id, v)
    cfg = build_config({"platoon": {"steps": 60}, "scenario": {"name": "brake"}})
    ctrl = make_controller(get_method(v.id), cfg)
    assert isinstance(ctrl, PolicyController) and ctrl.name == v.id and ctrl.head.mode == "coop"
    m5 = make_controller(get_method("m5"), cfg)
    assert m5.head.mode == "coop-cp"
    # same weights, only the margin differs: the bound the ablation's layer sees is zero
    assert all(torch.equal(a, b) for a, b in zip(ctrl.actor.state_dict().values(),
                                                 m5.actor.state_dict().values(), strict=True))
    view = run(cfg, ctrl, batch_size=1, record=True)
    assert view.trajectory is not None
    # M1 behind a layer is one entry too: the factory wraps the car-following CAVs
    c = M1.variant("m1-coop", name="car-following + cooperative layer", safety="coop")
    monkeypatch.setitem(REGISTRY, c.id, c)
    assert make_controller(get_method(c.id), cfg).layer.mode == "coop"


def test_issue13_entries() -> None:
    """The robust-mix policies and the CTH-ACC baseline (alone and behind each layer)."""
    from safeplatoon.config import Config, ConfigError

    for m, base in (("m2-robust", "m2"), ("m5-robust", "m5")):
        r = REGISTRY[m]
        assert r.trainable and r.safety == REGISTRY[base].safety and not r.benchmark
        assert r.training_config(Config()).train_mix.name == "robust"
        with pytest.raises(ConfigError, match="field 'train_mix'"):
            r.training_config(Config(), explicit_mix="paper")
    assert REGISTRY["m2"].training_config(Config()) == Config()  # no mix of its own: unchanged
    lin = {k: REGISTRY[k].safety for k in ("linear", "linear-noncoop", "linear-coop", "linear-cp")}
    assert lin == {"linear": "none", "linear-noncoop": "noncoop", "linear-coop": "coop",
                   "linear-cp": "coop-cp"}
    assert all(REGISTRY[k].controller == "linear" and not REGISTRY[k].learned for k in lin)
    assert REGISTRY["linear"].label == "CTH-ACC (Milanés & Shladover 2014)"


def test_registry_variants_and_the_one_lookup() -> None:
    for base in ("m4", "m5"):
        v = get_method(f"{base}-braking")
        assert (v.base, v.cav_barrier, v.policy, v.safety) == (base, "braking", f"{base}-braking",
                                                                get_method(base).safety)
        assert v.policy_file == f"{base}-braking.pt" and v.trainable and not v.benchmark
        assert resolve_method(base, "braking").id == v.id and resolve_method(v.id, "paper").id == base
        assert resolve_method(v.id, "braking").id == v.id and resolve_method(v.id, None).id == v.id
        assert "braking" in v.label.lower()
    assert {k: v for k, v in BARRIER_VARIANTS.items() if k[1] == "braking"} == {
        ("m4", "braking"): "m4-braking", ("m5", "braking"): "m5-braking"}
    for bare in ("m1", "m2"):  # no layer: the barrier is irrelevant
        assert resolve_method(bare, "braking").id == bare
    msg = r"^field 'safety.cav_barrier': no m3 with the braking barrier.*m4, m5$"
    with pytest.raises(ConfigError, match=msg):
        resolve_method("m3", "braking")
    assert {"m4-braking", "m5-braking"} <= set(TRAINABLE)
    for m in REGISTRY.values():  # every other method runs the paper's barrier
        want = next((b for b in ("braking", "informed", "jerk") if m.id.endswith(f"-{b}")), "paper")
        assert m.cav_barrier == want


def test_lead_bounded_barrier_variants_run_the_paper_policies() -> None:
    """``--cav-barrier informed|jerk``: m4/m5 run their own (paper-barrier) policies behind the
    layer with that barrier; no policy is trained with it (not trainable, m4.pt / m5.pt)."""
    for b in ("informed", "jerk"):
        assert {k: v for k, v in BARRIER_VARIANTS.items() if k[1] == b} == {
            ("m4", b): f"m4-{b}", ("m5", b): f"m5-{b}"}
        for base in ("m4", "m5"):
            v = resolve_method(base, b)
            assert (v.id, v.base, v.cav_barrier, v.policy, v.safety) == (
                f"{base}-{b}", base, b, base, get_method(base).safety)
            assert v.policy_file == f"{base}.pt" and not v.trainable and not v.benchmark
            assert resolve_method(v.id, "paper").id == base
            assert resolve_method(v.id, "braking").id == f"{base}-braking"
        msg = rf"^field 'safety.cav_barrier': no m3 with the {b} barrier.*m4, m5$"
        with pytest.raises(ConfigError, match=msg):
            resolve_method("m3", b)
    msg = r"^field 'safety.cav_barrier': got 'nope'; allowed: paper, braking, informed, jerk$"
    with pytest.raises(ConfigError, match=msg):
        resolve_method("m5", "nope")
def test_resolve_method_is_the_one_lookup() -> None:
    """A user's name with its ``--cav-barrier``: the registered method, the barrier variant applied
    (a method without a layer is itself); the refusals are the one-line ConfigErrors of before."""
    assert resolve_method("m5", "braking", "controller") is M5_BRAKING
    assert resolve_method("m5-braking", "paper") is M5 and resolve_method("m5-braking") is M5_BRAKING
    assert resolve_method("m2", "braking") is M2 and resolve_method("m1", None) is M1
    assert M5.with_barrier("braking") is M5_BRAKING and M5_BRAKING.with_barrier(None) is M5_BRAKING
    with pytest.raises(ConfigError) as err:
        resolve_method("m9", None, "controller")
    assert str(err.value) == f"field 'controller': got 'm9'; allowed: {', '.join(METHOD_IDS)}"
    with pytest.raises(ConfigError) as err:
        resolve_method("m3", "braking", "controllers")
    assert str(err.value) == ("field 'safety.cav_barrier': no m3 with the braking barrier is registered; "
                              "braking is available for: m4, m5")
    with pytest.raises(ConfigError, match=r"^field 'safety.cav_barrier': got 'chord'; allowed: paper"):
        resolve_method("m5", "chord")
    assert require_method(M5, "x") is M5
    with pytest.raises(TypeError, match=r"^x takes a safeplatoon\.methods\.Method, got NoneType None$"):
        require_method(None, "x")


def test_named_sets_live_in_the_registry() -> None:
    """The method sets the sections, the commands and the evaluation read are the registry's."""
    from safeplatoon.commands import reproduce
    from safeplatoon.evaluation import seeds, sumo_drivers
    from safeplatoon.report import plan

    assert PAPER_LEARNED == ("m2", "m3", "m4", "m5") and BRAKING == ("m4-braking", "m5-braking")
    assert ROBUST == ("m2-robust", "m5-robust") and BENCHMARK_WITH_LINEAR == (*BENCHMARK, "linear")
    assert UNLAYERED == ("m1", "m2", "m2-robust", "m2-any", "linear")
    assert seeds.SEED_METHODS is PAPER_LEARNED and plan.METHODS is BENCHMARK
    assert reproduce.BRAKING is BRAKING and reproduce.PAPER_LEARNED is PAPER_LEARNED
    assert tuple(m.id for m in sumo_drivers.METHODS) == BENCHMARK_WITH_LINEAR
