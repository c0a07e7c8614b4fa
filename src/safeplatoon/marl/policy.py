"""A trained MAPPO policy as a :class:`~safeplatoon.loop.controllers.Controller` (benchmarks M2-M5).

It acts with the deterministic mean through its own safety layer (SPEC.md section 7:
evaluation uses the deterministic mean), ``u = layer(actor(norm(obs)), view, pred).u`` (a residual
policy adds its prior to the actor's output first, :mod:`safeplatoon.marl.residual`), and
counts per environment the steps where the layer intervened (``|u_safe| > intervention_tol``
for some CAV) and where its QP had to be relaxed, in :meth:`PolicyController.stats`.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from ..config import Config, ConfigError, PlatoonConfig
from ..loop.view import CAVView, Layout
from ..methods import LEARNED, Method, get_method, require_method
from ..rl.env import observation
from ..rl.neighbours import flag_features
from .checkpoint import load_checkpoint, validate_checkpoint
from .config import MAPPOConfig
from .networks import Actor
from .normalizers import RunningMeanStd
from .residual import command, residual_action
from .safety_head import SafeAction, make_safety_head

# Platoon fields a policy depends on: a different value changes what the actor sees.
_LAYOUT_FIELDS = ("n", "cavs", "comm_ahead", "comm_behind", "s_star", "v_star", "dt")
# ... and those a layout-agnostic policy (observation "neighbours") depends on: its input exists for
# any n, CAV set and communication range (safeplatoon.rl.neighbours), but its deviations are
# measured from the CTH rule through (s*, v*) and it acts every dt
_ANY_LAYOUT_FIELDS = ("s_star", "v_star", "dt")


def _shipped(name: str) -> Path:
    return Path(str(resources.files("safeplatoon") / "data" / "policies" / name))


def shipped_policy_path(method: Method) -> Path:
    """Path of the shipped policy of the learned ``method`` (registry ``policy_file``)."""
    m = require_method(method, "shipped_policy_path")
    if m.policy_file is None:
        raise ConfigError(f"field 'method': {m.id} is not a learned method; allowed: {', '.join(LEARNED)}")
    return _shipped(m.policy_file)


def shipped_log_path(method: Method) -> Path:
    """Path of the shipped training log (``log.csv``) of the learned ``method``'s policy."""
    return shipped_policy_path(method).with_name(method.log_file or "")


def load_policy(method: Method, path: str | Path | None = None) -> dict[str, Any]:
    """Load ``path`` (default: the shipped policy of ``method``, registry ``policy_file``) and
    validate it."""
    require_method(method, "load_policy")
    if path is None:
        path = shipped_policy_path(method)
        if not path.is_file():
            raise ConfigError(
                f"field 'checkpoint': no shipped {method.id} policy ({path.name}); pass --checkpoint"
            )
    return load_checkpoint(path)


class PolicyController:
    """Deterministic safe MAPPO policy of a learned method (registry: m2..m5 and their variants).

    ``method``: the registered method it runs as (default: the checkpoint's); the checkpoint must
    hold that method's ``policy``, and the layer is the method's (a variant may run another
    method's weights behind another layer)."""

    def __init__(self, ck: dict[str, Any], cfg: Config, method: Method | None = None) -> None:
        ck = validate_checkpoint(ck, "the checkpoint")
        got = ck["method"]  # the id string the checkpoint stores: resolved here, once, on loading
        if got not in LEARNED:
            raise ConfigError(f"field 'checkpoint': unknown method {got!r} in the checkpoint")
        m = get_method(got, "checkpoint") if method is None else require_method(method, "PolicyController")
        if m.policy != got:
            raise ConfigError(f"field 'checkpoint': the checkpoint holds a {got} policy, not {m.id}")
        mcfg = MAPPOConfig.from_checkpoint(ck["mappo"])
        check_layout(PlatoonConfig.model_validate(ck["config"]["platoon"]), cfg.platoon,
                     any_layout=mcfg.observation == "neighbours")
        self.method = m
        self.name = m.id
        self.cfg = cfg
        # an any-layout method runs on its own observation (the method is defined by it)
        check_observation(mcfg, cfg.mappo.model_copy(update={"observation": "neighbours"})
                          if m.any_layout else cfg.mappo)
        self.obs_kind, self.headway = mcfg.observation, mcfg.relative_headway
        self.neighbours = mcfg.neighbours
        # the action form is the policy's (its checkpoint's mappo.action / nominal), not the config's
        self.residual = residual_action(cfg.platoon, mcfg)
        self.layout = Layout.from_config(cfg.platoon)
        dims = ck["dims"]
        self.actor = Actor(
            dims["obs_dim"], mcfg.hidden, mcfg.activation, mcfg.init_log_std, torch.Generator()
        )
        # the layer is built for the *current* config (scenario, safety settings) with the trained gains
        self.head = make_safety_head(m, cfg)  # an any-layout method's: on this config's layout
        try:
            self.actor.load_state_dict(ck["actor"])
            self.head.load_state_dict(ck["safety"])
            raw = flag_features(mcfg.neighbours) if mcfg.observation == "neighbours" else None
            self.obs_rms = RunningMeanStd(dims["obs_dim"], mcfg.obs_clip, enabled=mcfg.obs_norm, raw=raw)
            self.obs_rms.load_state_dict(ck["obs_rms"])
        except (RuntimeError, ValueError, KeyError) as exc:
            one = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise ConfigError(f"field 'checkpoint': weights do not fit this policy ({one})") from None
        self.actor.eval()
        self.tol = cfg.safety.intervention_tol
        self.trained_predictor = ck["predictor"]
        self._B = 0
        self._relaxed = torch.zeros(0, dtype=torch.long)
        self._interv = torch.zeros(0, dtype=torch.long)
        self.last: SafeAction | None = None  # the last step's layer output (per-CAV diagnostics)

    def reset(self, batch_size: int) -> None:
        self._B = batch_size
        self._relaxed = torch.zeros(batch_size, dtype=torch.long)
        self._interv = torch.zeros(batch_size, dtype=torch.long)

    @torch.no_grad()
    def act(self, view: CAVView) -> Tensor:
        pc = self.cfg.platoon
        obs = observation(
            self.layout, view, pc.s_star, pc.v_star, self.obs_kind, self.headway, self.neighbours)
        u_rl = command(self.actor(self.obs_rms.normalize(obs)), self.residual, view)
        out = self.head(u_rl.to(view.s.dtype), view, self.head.predict(view))
        if self._relaxed.shape[0] != u_rl.shape[0]:
            self.reset(u_rl.shape[0])
        self._relaxed += out.relaxed.any(dim=1).long()
        self._interv += (out.u_safe.abs() > self.tol).any(dim=1).long()
        self.last = out
        return out.u

    def stats(self) -> dict[str, Tensor]:
        return {"relaxed_steps": self._relaxed.clone(), "interventions": self._interv.clone()}


def check_layout(trained: PlatoonConfig, now: PlatoonConfig, any_layout: bool = False) -> None:
    """Refuse a policy trained on another platoon layout (its observations would not fit).
    ``any_layout`` (a ``neighbours`` policy): any ``n``, CAV set and communication range is
    accepted; only ``s_star``, ``v_star`` and ``dt`` must be the training's."""
    for f in _ANY_LAYOUT_FIELDS if any_layout else _LAYOUT_FIELDS:
        a, b = getattr(trained, f), getattr(now, f)
        if a != b:
            what = (" (a layout-agnostic policy runs on any n, CAV positions and communication range, "
                    f"at the training's {', '.join('platoon.' + x for x in _ANY_LAYOUT_FIELDS)})"
                    if any_layout else "")
            raise ConfigError(
                f"field 'checkpoint': policy was trained with platoon.{f}={a!r}, the config has {b!r}{what}"
            )


def check_observation(trained: MAPPOConfig, now: MAPPOConfig) -> None:
    """Refuse a policy trained on another observation (``mappo.observation``, and its
    ``relative_headway`` under ``relative``) than the config's: its inputs would mean something else.
    A checkpoint without the fields (written before them) was trained on the paper's."""
    if trained.observation != now.observation:
        raise ConfigError(
            f"field 'mappo.observation': the policy was trained with observation {trained.observation!r}, "
            f"the config has {now.observation!r}; set mappo.observation: {trained.observation}"
        )
    if trained.observation != "paper" and trained.relative_headway != now.relative_headway:
        raise ConfigError(
            f"field 'mappo.relative_headway': the policy was trained with {trained.relative_headway!r}, "
            f"the config has {now.relative_headway!r}"
        )
