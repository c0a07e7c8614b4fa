"""The benchmark methods (paper Sec. IV; SPEC.md section 4): the one registry every command,
the evaluation, the training logs and the figures read.

A :class:`Method` says what a method *is*: its id and name, the safety layer behind its nominal
controller, whether that controller is a learned (MAPPO) policy and which policy it runs. The
CLI choices, ``reproduce``'s tables, the shipped files and the training-curve labels all come
from :data:`REGISTRY`.

Adding a method is one entry in :data:`REGISTRY`. A *variant* of an existing method is
``base.variant(id, ...)``: the same method with some fields changed, e.g.

- an ablation that runs M5's trained policy behind the layer without the conformal margin:
  ``M5.variant("m5-no-econ", name="safe-MARL with CP, layer w/o E_con", safety="coop")``
  (``policy`` stays ``"m5"``: it loads ``m5.pt``);
- a separately trained policy: ``M5.variant("m5-robust", name="...", policy="m5-robust")``
  (``safeplatoon train --method m5-robust`` trains it; it ships as ``m5-robust.pt``).

Variants are not part of the paper's benchmark set (:data:`BENCHMARK`, the M1-M5 rows of
``reproduce``) unless they say ``benchmark=True``.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass
from typing import Literal

from .config import SAFETY_MODES, Config, ConfigError, SafetyConfig, build_config

CAV_BARRIER_NAMES: tuple[str, ...] = typing.get_args(SafetyConfig.model_fields["cav_barrier"].annotation)

ControllerKind = Literal["car-following", "linear", "mappo"]


@dataclass(frozen=True)
class Method:
    """One benchmark method.

    ``safety``: the CBF layer behind the nominal controller (``none`` / ``noncoop`` / ``coop`` /
    ``coop-cp``, :class:`~safeplatoon.config.SafetyConfig` ``mode``); for a learned method it is
    also the layer it is trained with (SPEC 4: M2-M5 are each trained with their own layer).
    ``controller``: ``car-following`` (CAVs drive the HDV model, M1), ``linear`` (the classical
    CTH-ACC feedback, :class:`~safeplatoon.loop.controllers.LinearController`) or ``mappo`` (a trained
    policy). ``policy``: id of the trained policy it runs (its checkpoint's ``method`` and the
    shipped ``data/policies/<policy>.pt``); ``None`` for an unlearned method. ``train_mix``: the
    training mix (config ``train_mix.name``) a trainable method is trained with, ``None``: the
    config's (:meth:`training_config`). ``display``: the label, when it is not ``"ID name"``.
    """

    id: str
    name: str
    safety: str
    controller: ControllerKind
    policy: str | None = None
    benchmark: bool = False  # one of the paper's M1-M5 (the rows of reproduce's tables)
    base: str | None = None  # the method this one is a variant of
    # the CAV barrier of its layer (SafetyConfig.cav_barrier; irrelevant without a layer): a
    # learned method is trained and run with it (its policy's layer)
    cav_barrier: str = "paper"
    train_mix: str | None = None  # training mix of its policy (None: the config's)
    display: str | None = None  # label, when not "ID name"
    # [ours] a policy for any platoon layout: trained with the layout-agnostic observation
    # (mappo.observation neighbours) over drawn layouts (mappo.layouts; ANY_LAYOUT_GROUPS by default)
    any_layout: bool = False

    def __post_init__(self) -> None:
        if self.safety not in SAFETY_MODES:
            raise ValueError(f"method {self.id}: safety {self.safety!r} not in {SAFETY_MODES}")
        if (self.controller == "mappo") != (self.policy is not None):
            raise ValueError(f"method {self.id}: a policy is given exactly for a learned method")
        if self.cav_barrier not in CAV_BARRIER_NAMES:
            raise ValueError(f"method {self.id}: cav_barrier {self.cav_barrier!r} not in {CAV_BARRIER_NAMES}")

    @property
    def label(self) -> str:
        """``"M1 pure car-following"``: id and name (or ``display``), as the report and the figures
        print them."""
        return self.display if self.display is not None else f"{self.id.upper()} {self.name}"

    @property
    def learned(self) -> bool:
        return self.controller == "mappo"

    @property
    def trainable(self) -> bool:
        """``safeplatoon train --method`` trains it (its policy is its own)."""
        return self.learned and self.policy == self.id

    @property
    def layer(self) -> str | None:
        """The safety mode, ``None`` for no layer."""
        return None if self.safety == "none" else self.safety

    @property
    def policy_file(self) -> str | None:
        """File name of the shipped policy (under ``safeplatoon/data/policies``)."""
        return None if self.policy is None else f"{self.policy}.pt"

    @property
    def log_file(self) -> str | None:
        """File name of the shipped training log of the policy (paper Fig. 7)."""
        return None if self.policy is None else f"{self.policy}.log.csv"

    def training_config(self, cfg: Config, explicit_mix: str | None = None) -> Config:
        """``cfg`` as this method is trained with it (``train``, every ``sweep`` run, ``reproduce
        --retrain``): its layer's CAV barrier recorded in ``safety.cav_barrier`` (the layer runs the
        method's own barrier whatever the config says; the recorded config then says which one)
        and its training mix (``train_mix.name``); unchanged for a method with neither.
        ``explicit_mix``: a mix the user asked for (``--train-mix``); a different one than the
        method's is one :class:`ConfigError` line."""
        if self.layer is not None and cfg.safety.cav_barrier != self.cav_barrier:
            safety = cfg.safety.model_copy(update={"cav_barrier": self.cav_barrier})
            cfg = cfg.model_copy(update={"safety": safety})
        if self.any_layout:
            cfg = _any_layout_config(cfg, self.layer is not None)
        if self.train_mix is None:
            return cfg
        if explicit_mix is not None and explicit_mix != self.train_mix:
            raise ConfigError(
                f"field 'train_mix': method {self.id} is trained with the {self.train_mix} mix, got "
                f"{explicit_mix!r}; allowed: {self.train_mix} (or leave it out)")
        return build_config(cfg.model_dump(mode="json"), {"train_mix": {"name": self.train_mix}})

    def with_barrier(self, cav_barrier: str | None) -> Method:
        """The registered method that runs this one with the CAV barrier ``cav_barrier``: the one
        rule behind every ``--cav-barrier`` flag (``m5`` with ``braking`` -> ``m5-braking``;
        ``m5-braking`` with ``paper`` -> ``m5``). ``None``, or a method without a layer (its
        barrier is irrelevant): this method. A layered method with no variant for that barrier is
        one :class:`ConfigError` line."""
        return _barrier_variant(self, cav_barrier)

    def variant(self, id: str, **changes: object) -> Method:
        """This method with ``changes`` (not a benchmark method unless ``benchmark=True``)."""
        return dataclasses.replace(self, id=id, base=self.id, **{"benchmark": False, **changes})


M1 = Method("m1", "pure car-following", "none", "car-following", benchmark=True)
M2 = Method("m2", "MARL w/o safety", "none", "mappo", policy="m2", benchmark=True)
M3 = Method("m3", "safe-MARL non-cooperative", "noncoop", "mappo", policy="m3", benchmark=True)
M4 = Method("m4", "safe-MARL w/o CP", "coop", "mappo", policy="m4", benchmark=True)
M5 = Method("m5", "safe-MARL with CP", "coop-cp", "mappo", policy="m5", benchmark=True)
# The E_con ablation: M5's trained policy (m5.pt) behind the cooperative layer without
# the conformal margin, so that M5 vs this isolates the margin's own effect from the policy's.
M5_NO_ECON = M5.variant("m5-no-econ", name="M5 policy, layer w/o E_con", safety="coop")
# M2 and M5 trained on the robust training mix (safeplatoon.config.train_mix)
M2_ROBUST = M2.variant("m2-robust", name="MARL w/o safety, robust training mix", policy="m2-robust",
                       display="M2-robust MARL w/o safety, robust training mix",
                       train_mix="robust")
M5_ROBUST = M5.variant("m5-robust", name="safe-MARL with CP, robust training mix", policy="m5-robust",
                       display="M5-robust safe-MARL with CP, robust training mix",
                       train_mix="robust")
# M2-M5 for any platoon layout (safeplatoon.rl.neighbours): one policy whose input exists for every n
# and CAV set. The layered ones share one CAV and one HDV gain over all vehicles and run a type-shared
# predictor (conformal.share: type, mappo.predictor_file) on every layout (marl.safety_head).
M2_ANY = M2.variant("m2-any", name="MARL w/o safety, any layout", policy="m2-any", any_layout=True,
                    display="M2-any MARL w/o safety, any layout")
M3_ANY = M3.variant("m3-any", name="safe-MARL non-cooperative, any layout", policy="m3-any",
                    any_layout=True, display="M3-any safe-MARL non-cooperative, any layout")
M4_ANY = M4.variant("m4-any", name="safe-MARL w/o CP, any layout", policy="m4-any", any_layout=True,
                    display="M4-any safe-MARL w/o CP, any layout")
M5_ANY = M5.variant("m5-any", name="safe-MARL with CP, any layout", policy="m5-any", any_layout=True,
                    display="M5-any safe-MARL with CP, any layout")
# [ours] layout groups an any-layout method trains over when the config sets no mappo.layouts:
# 4 placements of the config's CAV count in its n (a few groups keep the step's loop short). Not
# chosen by measurement: 4 groups at 80 episodes collided on 9 unseen placements, 8 groups at 200
# and 450 episodes on none (budget and groups changed together; README "Any layout").
ANY_LAYOUT_GROUPS = 4


def _any_layout_config(cfg: Config, layered: bool = False) -> Config:
    """``cfg`` with ``mappo.observation: neighbours`` and, where unset, ``mappo.layouts`` of the
    config's ``n`` and CAV count in :data:`ANY_LAYOUT_GROUPS` groups (fewer where fewer exist);
    ``layered``: also ``safety.k_rule: scale`` (any CAV count ahead of an HDV, SPEC 6)."""
    pc, mc = cfg.platoon, cfg.mappo
    upd: dict[str, object] = {"observation": "neighbours"}
    if mc.layouts is None:
        groups = min(ANY_LAYOUT_GROUPS, math.comb(pc.n, len(pc.cavs)))
        while mc.envs % groups:
            groups -= 1
        upd["layouts"] = {"n": pc.n, "cavs": len(pc.cavs), "groups": groups}
    over: dict[str, object] = {"mappo": upd}
    if layered:  # the layer the head runs (marl.safety_head.ANY_LAYOUT_K_RULE), recorded in the config
        over["safety"] = {"k_rule": "scale"}
    return build_config(cfg.model_dump(mode="json"), over)


# The classical CAV baseline (safeplatoon.config.linear): alone and behind each safety layer.
LINEAR_LABEL = "CTH-ACC (Milanés & Shladover 2014)"
LINEAR = Method("linear", "CTH-ACC", "none", "linear", display=LINEAR_LABEL)
LINEAR_VARIANTS = (
    LINEAR.variant("linear-noncoop", safety="noncoop", display=f"{LINEAR_LABEL} + non-cooperative CBF"),
    LINEAR.variant("linear-coop", safety="coop", display=f"{LINEAR_LABEL} + cooperative CBF"),
    LINEAR.variant("linear-cp", safety="coop-cp", display=f"{LINEAR_LABEL} + cooperative CBF + CP"),
)


def _index(*methods: Method) -> dict[str, Method]:
    out: dict[str, Method] = {}
    for m in methods:
        if m.id in out:
            raise ValueError(f"method id {m.id!r} registered twice")
        out[m.id] = m
    for m in out.values():
        if m.policy is not None and m.policy not in out:
            raise ValueError(f"method {m.id}: runs the policy of unknown method {m.policy!r}")
    return out


# [ours] M4 / M5 trained and run with the braking-aware CAV barrier (safety/barriers.py).
M4_BRAKING = M4.variant("m4-braking", name="safe-MARL w/o CP + braking barrier", policy="m4-braking",
                        cav_barrier="braking")
M5_BRAKING = M5.variant("m5-braking", name="safe-MARL with CP + braking barrier", policy="m5-braking",
                        cav_barrier="braking")
# [ours] M4 / M5's policies (trained with the paper barrier; no policy is trained with this one)
# run behind the layer with the informed CAV barrier (safety/barriers.py, section 4).
M4_INFORMED = M4.variant("m4-informed", name="M4 policy + informed barrier", cav_barrier="informed")
M5_INFORMED = M5.variant("m5-informed", name="M5 policy + informed barrier", cav_barrier="informed")
M4_JERK = M4.variant("m4-jerk", name="M4 policy + jerk-bounded barrier", cav_barrier="jerk")
M5_JERK = M5.variant("m5-jerk", name="M5 policy + jerk-bounded barrier", cav_barrier="jerk")

# Every method, in the order the CLI and the report list them. One entry per method or variant.
REGISTRY: dict[str, Method] = _index(
    M1, M2, M3, M4, M5, M5_NO_ECON, M4_BRAKING, M5_BRAKING, M4_INFORMED, M5_INFORMED, M4_JERK,
    M5_JERK, M2_ROBUST,
    M5_ROBUST, M2_ANY, M3_ANY, M4_ANY, M5_ANY, LINEAR, *LINEAR_VARIANTS
)

METHOD_IDS: tuple[str, ...] = tuple(REGISTRY)
BENCHMARK: tuple[str, ...] = tuple(k for k, m in REGISTRY.items() if m.benchmark)
LEARNED: tuple[str, ...] = tuple(k for k, m in REGISTRY.items() if m.learned)
TRAINABLE: tuple[str, ...] = tuple(k for k, m in REGISTRY.items() if m.trainable)
# the trainable methods whose policies ship (data/policies/<id>.pt) and reproduce --retrain trains:
# all but the any-layout ones (none is shipped yet)
SHIPPED: tuple[str, ...] = tuple(k for k in TRAINABLE if not REGISTRY[k].any_layout)


def _barrier_variants() -> dict[tuple[str, str], str]:
    """``(paper method id, barrier) -> id`` of the registered method that is that method with that
    CAV barrier (the paper's barrier: the method itself)."""
    out: dict[tuple[str, str], str] = {}
    for m in REGISTRY.values():
        if m.cav_barrier == "paper":
            out.setdefault((m.id, "paper"), m.id)
        elif m.base is not None:
            if (m.base, m.cav_barrier) in out:
                raise ValueError(f"method {m.id}: a second {m.cav_barrier} variant of {m.base}")
            out[(m.base, m.cav_barrier)] = m.id
    return out


BARRIER_VARIANTS: dict[tuple[str, str], str] = _barrier_variants()

# The named sets of methods every command, section and test reads (ids, in registry order):
# M2-M5, the learned rows of the paper's tables (Fig. 7, the per-seed policies)
PAPER_LEARNED: tuple[str, ...] = tuple(k for k in BENCHMARK if REGISTRY[k].learned)
# M1-M5 and the classical CTH-ACC baseline (the SUMO section's rows)
BENCHMARK_WITH_LINEAR: tuple[str, ...] = (*BENCHMARK, LINEAR.id)
# the variants with the braking-aware CAV barrier (m4-braking, m5-braking)
BRAKING: tuple[str, ...] = tuple(v for (_, b), v in BARRIER_VARIANTS.items() if b == "braking")
# the methods without a safety layer of their own (simulate's --safety puts one behind them)
UNLAYERED: tuple[str, ...] = tuple(k for k, m in REGISTRY.items() if m.layer is None)
# the policies trained on the robust training mix (m2-robust, m5-robust)
ROBUST: tuple[str, ...] = tuple(k for k, m in REGISTRY.items() if m.train_mix == "robust")


def _barrier_variant(m: Method, cav_barrier: str | None) -> Method:
    """:meth:`Method.with_barrier` (module level: it reads :data:`REGISTRY`)."""
    if cav_barrier is None or m.layer is None:
        return m
    if cav_barrier not in CAV_BARRIER_NAMES:
        raise ConfigError(
            f"field 'safety.cav_barrier': got {cav_barrier!r}; allowed: {', '.join(CAV_BARRIER_NAMES)}"
        )
    paper = m.base if m.cav_barrier != "paper" and m.base is not None else m.id
    found = BARRIER_VARIANTS.get((paper, cav_barrier))
    if found is None:
        have = sorted({k for (k, b) in BARRIER_VARIANTS if b == cav_barrier})
        raise ConfigError(
            f"field 'safety.cav_barrier': no {m.id} with the {cav_barrier} barrier is registered; "
            f"{cav_barrier} is available for: {', '.join(have) or 'none'}"
        )
    return REGISTRY[found]


def resolve_method(method_id: str, cav_barrier: str | None = None, field: str = "method") -> Method:
    """The one lookup of a user's method name, where it enters (a command's ``--controller`` /
    ``--method`` / ``--controllers``, the report's plan): the registered method ``method_id`` with
    the CAV barrier ``cav_barrier`` applied (:meth:`Method.with_barrier`). Everything below takes
    the :class:`Method` it returns, never the name. An unknown id, or a barrier the method has no
    variant for, is one :class:`ConfigError` line naming ``field`` (or ``safety.cav_barrier``) and
    the allowed values."""
    return get_method(method_id, field).with_barrier(cav_barrier)


def require_method(method: object, where: str) -> Method:
    """``method`` itself if it is a :class:`Method`; otherwise a :class:`TypeError` saying that
    ``where`` takes a resolved method (:func:`resolve_method`), not a name: the layers below the
    commands never look a name up again."""
    if not isinstance(method, Method):
        hint = (f" (resolve it once: safeplatoon.methods.resolve_method({method!r}))"
                if isinstance(method, str) else "")
        raise TypeError(
            f"{where} takes a safeplatoon.methods.Method, got {type(method).__name__} {method!r}{hint}")
    return method


def get_method(method_id: str, field: str = "method") -> Method:
    """The registered method ``method_id``; an unknown id is one :class:`ConfigError` line."""
    try:
        return REGISTRY[method_id]
    except KeyError:
        raise ConfigError(
            f"field '{field}': got {method_id!r}; allowed: {', '.join(METHOD_IDS)}"
        ) from None
