"""MAPPO for mixed-autonomy platoons with the differentiable CBF safety layer in the loop.

One file, top to bottom, CleanRL style: :class:`MAPPOTrainer` collects a batch from the batched
:class:`~safeplatoon.rl.env.PlatoonVecEnv` (paper Sec. III-A, Dec-POMDP) and runs PPO epochs on it
(paper Eqs. (critic loss), (L^clip)); :func:`train` drives it, logs and checkpoints.

Actor, critic (CTDE, paper Sec. II-A): one actor shared by the CAVs on their local observations
(the one-hot agent id is in the observation), a centralised critic ``V_phi(x)`` on the full state.

Safe policy (SPEC.md section 7, paper Sec. III-D.3, Eqs. partial_RL / partial_CBF)::

    u_RL   = actor(obs)                                  # nominal mean
    mean   = layer(u_RL, view, pred).u                   # u_RL + u_safe(u_RL, theta_CBF)
    a      ~ N(mean, std),  log_prob = log N(a; mean, std)    # stored
    env.step(a)                                          # simulator clips a to [a_min, a_max]

The update recomputes ``mean`` through the same layer on the *stored* inputs (obs, view,
prediction), and evaluates ``log N(a; mean', std')`` for the *stored* ``a``: the ratio and the
stored log-probability belong to the same action under the same family of distributions, and
the gradient reaches the actor (through ``du/du_RL``) and the CBF gains (through
``du/dtheta_CBF``). The sampled ``a`` is never projected again. The log-probability and the
gradient use the unclipped ``a``; only the simulator clips it to the physical bounds
(``platoon.a_min/a_max``), so the clip is part of the environment. Evaluation
(:class:`~safeplatoon.marl.policy.PolicyController`) applies the deterministic mean.

Optimisers: Adam for the actor with two param groups, ``actor`` (network + log-std, ``actor_lr``)
and ``cbf`` (the layer's gains, ``cbf_lr``, default ``actor_lr``); Adam for the critic
(``critic_lr``). All learning rates decay linearly to 0 over the run [paper IV-A].

Bootstrapping: see :mod:`safeplatoon.marl.buffer` (truncation bootstraps ``V(final_state)``, a
collision terminates without bootstrap; verified against the env's auto-reset in the tests).

Reproducibility: the environment's generator (simulator and head disturbance) is seeded with
``seed``, network initialisation with ``seed + 1``, action sampling and minibatch shuffling
with ``seed + 2`` (:func:`safeplatoon.runtime.seeding.stream_seed`); torch runs with ``threads`` threads
and deterministic algorithms. A checkpoint holds every piece of state, so a resumed run ends
bitwise where an uninterrupted one ends; it holds no wall-clock value (the timing columns
:data:`TIMING_COLUMNS` are in ``log.csv`` only), so the same seed, settings and code give
byte-identical ``checkpoint.pt`` and ``policy.pt``.

Faults: a non-finite action, loss, gradient or parameter stops training with
:class:`TrainingDivergedError` before anything non-finite is stored or written (the checks only
read tensors: no random number is drawn and no state changes, so a healthy run is unchanged).

Run folder (:func:`train`, :func:`prepare_run_dir`): ``out/`` is live while training runs. Each
file in it is written atomically: ``log.csv`` after every update, ``checkpoint.pt`` after the
first update, every ``checkpoint_every`` updates and after the last, then ``policy.pt`` and,
last of all, the completion marker :data:`RUN_COMPLETE`. A folder without the marker holds an
interrupted run: resumable from ``checkpoint.pt`` if there is one, otherwise started again from
scratch. One writer at a time: :func:`train` holds the folder's lock
(:func:`safeplatoon.runtime.io.folder_lock`, released by the kernel when the writer ends, SIGKILL included).
"""

from __future__ import annotations

import csv
import hashlib
import math
import shutil
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import torch
from torch import Tensor

from ..config import Config, ConfigError
from ..config.train_mix import TrainMixConfig
from ..loop.prediction import Prediction
from ..loop.view import CAVView
from ..methods import Method, require_method
from ..platoon.simulator import PlatoonState
from ..rl.env import PlatoonVecEnv
from ..rl.layouts import LayoutMixEnv
from ..rl.neighbours import STATE_FEATURES, flag_features
from ..runtime.io import RUN_COMPLETE, check_output_folder, find_nonfinite, folder_lock, write_json
from ..runtime.progress import progress_bar
from ..runtime.seeding import torch_generator
from ..runtime.threads import limited
from .buffer import Minibatch, PPOBatch, Rollout, compute_gae
from .checkpoint import export_policy, load_checkpoint, save_checkpoint
from .config import MAPPOConfig
from .logs import write_log_csv
from .networks import Actor, Critic, PooledCritic, gaussian_entropy, gaussian_log_prob
from .normalizers import RunningMeanStd, ValueNorm
from .residual import command, residual_action
from .safety_head import make_safety_head

# Columns of log.csv, one row per update (see :meth:`MAPPOTrainer.iterate`).
LOG_COLUMNS: tuple[str, ...] = (
    "update", "env_steps", "episode", "episodes_done", "ep_return", "ep_return_global",
    "ep_return_local", "reward_mean", "reward_global_mean", "reward_local_mean", "interventions",
    "intervention_rate", "relaxed_steps", "collisions", "gamma_cav", "gamma_hdv", "pg_loss",
    "value_loss", "entropy", "approx_kl", "clipfrac", "explained_var", "std", "actor_lr",
    "env_steps_per_s", "wall_s",
)
# Wall-clock columns: in log.csv, never in a checkpoint (the checkpoint bytes stay deterministic).
TIMING_COLUMNS: tuple[str, ...] = ("env_steps_per_s", "wall_s")
# RUN_COMPLETE (safeplatoon.runtime.io): written last into a run folder by :func:`train`: the run finished.
RUN_FORMAT = "safeplatoon.run/1"
# What a run writes into its folder besides checkpoint.pt and the marker.
_RUN_LEFTOVERS = ("log.csv", "tb", "policy.pt")


class TrainingDivergedError(ConfigError):
    """Training produced a non-finite action, loss, gradient or parameter. ``str(err)`` is one
    line. A subclass of :class:`~safeplatoon.config.ConfigError` so that a command that does not
    know it still reports one line; the CLI maps it to its own non-zero exit code."""


class PPOLoss(NamedTuple):
    """The loss terms of one minibatch (:meth:`MAPPOTrainer.minibatch_loss`)."""

    pg: Tensor  # clipped surrogate, to minimise (paper Eq. L^clip, negated)
    entropy: Tensor  # mean Gaussian entropy of the actor
    value: Tensor  # 0.5 x (clipped) squared value error (paper Eq. critic loss)
    ratio: Tensor  # (B, m) pi_new(a) / pi_old(a)
    log_ratio: Tensor  # (B, m)


class UpdateInfo(NamedTuple):
    """Means over the minibatches of one PPO update (the loss columns of ``log.csv``)."""

    pg_loss: float
    value_loss: float
    entropy: float
    approx_kl: float  # mean of (ratio - 1) - log ratio: a non-negative estimate of KL(old || new)
    clipfrac: float  # fraction of |ratio - 1| > clip
    explained_var: float  # of the value targets by the critic at collection


@contextmanager
def reproducible(threads: int) -> Iterator[None]:
    """Fixed thread counts (torch and the numba QP solver's pool) and deterministic torch
    algorithms; restored on exit.

    The QP solver splits large batches over ``numba.get_num_threads()`` threads; on a small shared
    machine those threads compete with the training loop (measured on 2 busy cores: an M4 update
    took 9 s with 2 solver threads, under 1 s with 1), so training gives the solver ``threads``.
    """
    old_det = torch.are_deterministic_algorithms_enabled()
    with limited(threads):
        torch.use_deterministic_algorithms(True)
        try:
            yield
        finally:
            torch.use_deterministic_algorithms(old_det)


def _nonfinite(named: list[tuple[str, Tensor]], grad: bool) -> str | None:
    """Name of the first parameter (``grad``: gradient) that holds a NaN or an infinity.

    One fused reduction first (:func:`torch.nn.utils.get_total_norm`: finite whenever every value
    is, bar an overflow of the squares past ~1e19 in float32); only when it is not finite are the
    tensors scanned one by one, which decides (an overflow alone gives ``None``)."""
    ts = [t for t in ((p.grad if grad else p) for _, p in named) if t is not None]
    if not ts or math.isfinite(float(torch.nn.utils.get_total_norm(ts))):
        return None
    for name, p in named:
        t = p.grad if grad else p
        if t is not None and not bool(torch.isfinite(t).all()):
            return name
    return None


# Adam runs its moment updates as multi-tensor (foreach) operations instead of a Python loop over
# the parameters [ours, measured]: the same operations in the same order, so bit for bit the same
# weights (tests/test_marl_mappo.py), with less overhead per gradient step (the candidate preset
# makes 320 per update). The flag is how Adam runs, not training state: a checkpoint stores torch's
# default (None) so that its bytes stay those of the runs before the change, and loading puts the
# flag back (:func:`_opt_state`, :func:`_load_opt`). ``mappo.adam_fused`` picks torch's fused kernel
# instead (faster, other rounding; the config records it).
_ADAM_FOREACH = True
_ADAM_FLAGS = ("foreach", "fused")


def _adam_flags(mcfg: MAPPOConfig) -> dict[str, bool | None]:
    """How the trainer's Adam runs: foreach (:data:`_ADAM_FOREACH`) or fused (``mappo.adam_fused``)."""
    return {"foreach": None, "fused": True} if mcfg.adam_fused else {"foreach": _ADAM_FOREACH, "fused": None}


def _opt_state(opt: torch.optim.Optimizer) -> dict[str, Any]:
    """``opt.state_dict()`` with the execution flags (``foreach``, ``fused``) stored as torch's
    default, None."""
    sd = opt.state_dict()
    sd["param_groups"] = [{**g, **{k: None for k in _ADAM_FLAGS if k in g}} for g in sd["param_groups"]]
    return sd


def _load_opt(opt: torch.optim.Optimizer, sd: dict[str, Any], flags: dict[str, bool | None]) -> None:
    """``opt.load_state_dict(sd)`` keeping the trainer's execution ``flags`` (:func:`_adam_flags`)."""
    opt.load_state_dict(sd)
    for g in opt.param_groups:
        g.update(flags)


def _grad_norm(params: list[Tensor]) -> Tensor:
    """Total 2-norm of the gradients of ``params``, as :func:`torch.nn.utils.clip_grad_norm_`
    computes it (0 without gradients)."""
    return torch.nn.utils.get_total_norm([p.grad for p in params if p.grad is not None])


def normalize_advantages(adv: Tensor, group: Tensor | None = None) -> Tensor:
    """``(A - mean) / (std + 1e-8)`` over the batch (MAPPO), or, with ``group (N,)`` given, within
    each group's rows (``mappo.adv_norm_groups = component``: each training-mix component's
    transitions on the same unit scale, so that the rare catastrophic components do not set the
    scale of the others; ``mappo.layouts.adv_norm = group``: each layout group's). A group of one
    row gets advantage 0 (its std is undefined)."""
    if group is None:
        return (adv - adv.mean()) / (adv.std() + 1e-8)
    out = torch.zeros_like(adv)
    for g in torch.unique(group).tolist():  # a few groups: the mix components or the layout groups
        sel = group == g
        if int(sel.sum()) > 1:
            a = adv[sel]
            out[sel] = (a - a.mean()) / (a.std() + 1e-8)
    return out


def _where(update: int, epoch: int, mb: int) -> str:
    """Where in the run a PPO step is, for a divergence message (built only when one is raised)."""
    return f"update {update + 1}, epoch {epoch + 1}, minibatch {mb + 1}"


_INF_KEY = "__inf_packed__"


def _pack_inf(obj: Any) -> Any:
    """``obj`` with every float tensor holding +-inf replaced by ``{_INF_KEY: sign (int8), "finite":
    values with the infinities at 0}``: the drivers' neutral bounds (``a_lo = -inf``) are
    legitimate infinities, and a checkpoint holds only finite numbers (io.find_nonfinite)."""
    if isinstance(obj, dict):
        return {k: _pack_inf(v) for k, v in obj.items()}
    if isinstance(obj, Tensor) and obj.is_floating_point() and bool(torch.isinf(obj).any()):
        inf = torch.isinf(obj)
        return {_INF_KEY: (torch.sign(obj) * inf).to(torch.int8), "finite": torch.where(inf, 0.0, obj)}
    return obj


def _unpack_inf(obj: Any) -> Any:
    """Inverse of :func:`_pack_inf` (bit for bit)."""
    if isinstance(obj, dict):
        if _INF_KEY in obj:
            sign = obj[_INF_KEY]
            return torch.where(sign != 0, sign.to(obj["finite"].dtype) * math.inf, obj["finite"])
        return {k: _unpack_inf(v) for k, v in obj.items()}
    return obj


# Fields of the mappo section newer than the shipped policies, with their paper values: a
# checkpoint holds each only where it differs from that value, so that a paper run's checkpoint
# keeps its bytes; a checkpoint without them reads as the paper's (MAPPOConfig defaults).
_MAPPO_DEFAULTS = MAPPOConfig().model_dump(mode="json")  # the paper preset, as a checkpoint dumps it
_NEWER_MAPPO_FIELDS: dict[str, object] = {
    k: _MAPPO_DEFAULTS[k]
    for k in ("preset", "observation", "relative_headway", "adam_fused", "neighbours", "layouts",
              "policy_files", "adv_norm_groups", "action", "nominal", "residual_bound")
}


def _mappo_dump(mcfg: MAPPOConfig) -> dict[str, Any]:
    """``mcfg`` as a checkpoint stores it (see :data:`_NEWER_MAPPO_FIELDS`; a residual policy keeps
    its prior's settings even at their defaults, so that it acts the same if those change)."""
    d = mcfg.model_dump(mode="json")
    keep = {"nominal"} if mcfg.action == "residual" else set()
    return {k: v for k, v in d.items()
            if k in keep or not (k in _NEWER_MAPPO_FIELDS and v == _NEWER_MAPPO_FIELDS[k])}


# The same for the train_mix section: its off-equilibrium start fields, newer than the shipped
# policies, are stored only where they differ from their defaults (start_prob 0: no start drawn).
_NEWER_TRAIN_MIX_FIELDS: dict[str, object] = {
    k: TrainMixConfig.model_fields[k].default for k in ("start_prob", "start_spacing", "start_velocity")
}


def _config_dump(cfg: Config) -> dict[str, Any]:
    d = cfg.model_dump(mode="json")
    d["mappo"] = _mappo_dump(cfg.mappo)
    d["train_mix"] = {k: v for k, v in d["train_mix"].items()
                      if not (k in _NEWER_TRAIN_MIX_FIELDS and v == _NEWER_TRAIN_MIX_FIELDS[k])}
    if d["conformal"].get("layouts") is None:  # newer than the shipped policies: only where set
        d["conformal"].pop("layouts", None)
    return d


class MAPPOTrainer:
    """State of one training run; :meth:`iterate` = one rollout + one PPO update."""

    def __init__(self, cfg: Config, mcfg: MAPPOConfig, method: Method, seed: int) -> None:
        self.cfg, self.mcfg, self.seed = cfg, mcfg, int(seed)
        self.method = require_method(method, "MAPPOTrainer")
        pc = cfg.platoon
        if mcfg.layouts is not None and mcfg.observation != "neighbours":
            raise ConfigError(
                f"field 'mappo.layouts': training over layouts needs observation 'neighbours' (the one "
                f"input that exists for every layout), got {mcfg.observation!r}; allowed: "
                "mappo.observation: neighbours, or the method m2-any")
        if mcfg.layouts is not None and mcfg.action == "residual":
            raise ConfigError(
                "field 'mappo.action': a residual action is not implemented for training over layouts "
                "(mappo.layouts); allowed: action: absolute, or no mappo.layouts")
        if mcfg.layouts is not None and self.method.layer is not None and not self.method.any_layout:
            raise ConfigError(
                f"field 'mappo.layouts': training over layouts runs a layer per layout group only for the "
                f"any-layout methods (their gains and predictor are not keyed by vehicle index); "
                f"{self.method.id} has the {self.method.layer} layer; allowed: m2, m2-any, m3-any, "
                "m4-any, m5-any, or no mappo.layouts")
        self.env: PlatoonVecEnv | LayoutMixEnv = (
            PlatoonVecEnv(cfg, mcfg.envs, seed=self.seed, observation=mcfg.observation,
                          headway=mcfg.relative_headway) if mcfg.layouts is None else
            LayoutMixEnv(cfg, mcfg.envs, seed=self.seed, layouts=mcfg.layouts, observation=mcfg.observation,
                         headway=mcfg.relative_headway))
        self.layout = self.env.layout
        self.m, self.W = self.env.m, self.layout.W
        # (E,) layout group of each environment, where advantages are normalised per group
        # (mappo.layouts.adv_norm: group); None: not split by layout
        self.env_group: Tensor | None = (
            torch.repeat_interleave(torch.arange(len(self.env.envs)),
                                    torch.tensor([e.E for e in self.env.envs]))
            if isinstance(self.env, LayoutMixEnv) and mcfg.layouts is not None
            and mcfg.layouts.adv_norm == "group" else None)
        # (E,) layout group of each environment, for the layer of each group (None: one layout)
        self.layer_group: Tensor | None = (
            torch.repeat_interleave(torch.arange(len(self.env.envs)),
                                    torch.tensor([e.E for e in self.env.envs]))
            if isinstance(self.env, LayoutMixEnv) else None)
        # (E, m) bool where layout groups of several CAV counts pad the agents; None: every agent real
        am = getattr(self.env, "agent_mask", None)
        self.agent_mask: Tensor | None = None if am is None or bool(am.all()) else am
        self.obs_dim, self.state_dim = self.env.obs_dim, self.env.state_dim
        self.pooled = mcfg.observation == "neighbours"  # the critic for any layout (PooledCritic)
        self.T = mcfg.rollout_steps
        self.num_updates = mcfg.num_updates(pc.steps)
        init_gen = torch_generator(self.seed, 1)
        self.sample_gen = torch_generator(self.seed, 2)
        self.actor = Actor(self.obs_dim, mcfg.hidden, mcfg.activation, mcfg.init_log_std, init_gen)
        self.critic: Critic | PooledCritic = (
            PooledCritic(STATE_FEATURES, mcfg.hidden, mcfg.activation, init_gen) if self.pooled
            else Critic(self.state_dim, mcfg.hidden, mcfg.activation, init_gen))
        self.head = make_safety_head(method, cfg, [e.pc for e in self.env.envs]
                                     if isinstance(self.env, LayoutMixEnv) else None)
        self.residual = residual_action(pc, mcfg)  # a residual action's prior and bound (None: absolute)
        groups: list[dict[str, Any]] = [{"params": list(self.actor.parameters()), "lr": mcfg.actor_lr,
                                         "name": "actor", "lr0": mcfg.actor_lr}]
        cbf = list(self.head.parameters())
        if cbf:
            lr = mcfg.cbf_lr or mcfg.actor_lr
            groups.append({"params": cbf, "lr": lr, "name": "cbf", "lr0": lr})
        self.adam_flags = _adam_flags(mcfg)
        self.actor_opt = torch.optim.Adam(groups, eps=mcfg.adam_eps, **self.adam_flags)
        self.critic_opt = torch.optim.Adam(
            [{"params": list(self.critic.parameters()), "lr": mcfg.critic_lr, "name": "critic",
              "lr0": mcfg.critic_lr}], eps=mcfg.adam_eps, **self.adam_flags)
        self.obs_rms = RunningMeanStd(self.obs_dim, mcfg.obs_clip, enabled=mcfg.obs_norm,
                                      raw=flag_features(mcfg.neighbours) if self.pooled else None)
        # the pooled critic reads its rows as they are [ours]: a per-column normaliser would give each
        # vehicle index its own statistics and move the padding rows (and the mask) away from 0
        self.state_rms = RunningMeanStd(self.state_dim, mcfg.obs_clip,
                                        enabled=mcfg.obs_norm and not self.pooled)
        self.value_norm = ValueNorm(mcfg.value_norm_beta, enabled=mcfg.value_norm)
        self.named_params: list[tuple[str, Tensor]] = [
            *((f"actor.{k}", p) for k, p in self.actor.named_parameters()),
            *((f"safety.{k}", p) for k, p in self.head.named_parameters()),
            *((f"critic.{k}", p) for k, p in self.critic.named_parameters()),
        ]
        # progress and episode bookkeeping
        self.update = 0
        self.env_steps = 0
        self.episodes_done = 0
        E = mcfg.envs
        self.ep_ret = torch.zeros(E, dtype=torch.float64)
        self.ep_ret_g = torch.zeros(E, dtype=torch.float64)
        self.ep_ret_l = torch.zeros(E, dtype=torch.float64)
        self.log: list[dict[str, float]] = []
        obs, state, view = self.env.reset()
        self._observe(obs, state, view)

    # ------------------------------------------------------------------ policy
    def safe_mean(self, obs_n: Tensor, view: CAVView, pred: Prediction,
                  group: Tensor | None = None) -> tuple[Tensor, Any]:
        """``mean = layer(actor(obs), view, pred).u`` (SPEC.md section 7); under a residual action
        ``layer(u_nom(view) + actor(obs), view, pred).u`` (:mod:`safeplatoon.marl.residual`).
        ``group (B,)``: each row's layout group (an any-layout method's layer per group), None: one
        layout."""
        return self._safe(command(self.actor(obs_n), self.residual, view), view, pred, group)

    def _safe(self, u_rl: Tensor, view: CAVView, pred: Prediction,
              group: Tensor | None = None) -> tuple[Tensor, Any]:
        out = self.head(u_rl, view, pred) if group is None else self.head(u_rl, view, pred, group)
        return out.u, out

    def _observe(self, obs: Tensor, state: Tensor, view: CAVView) -> None:
        """Fold the observations the policy acts on next into the normalisers; normalise them."""
        self.obs_rms.update(obs if self.agent_mask is None else obs[self.agent_mask])
        self.state_rms.update(state)
        self.obs_n = self.obs_rms.normalize(obs)
        self.state_n = self.state_rms.normalize(state)
        self.view = view

    # ------------------------------------------------------------------ rollout
    @torch.no_grad()
    def collect(self) -> tuple[Rollout, dict[str, Any]]:
        """``T`` steps of every environment with the current (stochastic) safe policy."""
        T, E, m = self.T, self.mcfg.envs, self.m
        buf = Rollout.allocate(T, E, m, self.obs_dim, self.state_dim, self.W, self.env.sim.dtype)
        finished: list[Tensor] = []
        n_int = n_rel = n_col = 0
        r_g = r_l = 0.0
        tol = self.cfg.safety.intervention_tol
        log_std = self.actor.log_std
        for t in range(T):
            view = self.view
            lg = self.layer_group
            pred = self.head.predict(view) if lg is None else self.head.predict(view, lg)
            mean, out = self.safe_mean(self.obs_n, view, pred, lg)
            noise = torch.randn((E, m), generator=self.sample_gen)
            a = mean + log_std.exp() * noise
            if not bool(torch.isfinite(a).all()):
                raise TrainingDivergedError(
                    f"training diverged in update {self.update + 1}: non-finite action at rollout step {t} "
                    f"(policy mean finite: {bool(torch.isfinite(mean).all())}, "
                    f"std finite: {bool(torch.isfinite(log_std).all())})"
                )
            buf.obs[t], buf.state[t], buf.action[t] = self.obs_n, self.state_n, a
            buf.log_prob[t] = gaussian_log_prob(a, mean, log_std)
            buf.view_s[t], buf.view_v[t] = view.s, view.v
            buf.view_v_prev[t], buf.view_a_last[t] = view.v_prev, view.a_last
            buf.pred_a_hat[t], buf.pred_bound[t] = pred.a_hat, pred.bound
            n_int += int((out.u_safe.abs() > tol).sum())  # (padded agents: u_safe 0)
            n_rel += int(out.relaxed.sum())
            buf.group[t] = self.env.component()

            es = self.env.step(a)
            buf.reward[t] = es.reward
            buf.terminated[t], buf.truncated[t] = es.terminated, es.truncated
            self._observe(es.obs, es.state, es.view)
            buf.final_state[t] = self.state_rms.normalize(es.final_state)
            # episode bookkeeping
            r_g += float(es.reward_global.double().sum())
            r_l += float(es.reward_local.double().sum())
            self.ep_ret += es.reward.double()
            self.ep_ret_g += es.reward_global.double()
            self.ep_ret_l += es.reward_local.double()
            done = es.terminated | es.truncated
            n_col += int(es.terminated.sum())
            if bool(done.any()):
                finished.append(torch.stack([self.ep_ret[done], self.ep_ret_g[done], self.ep_ret_l[done]], 1))
                self.ep_ret[done] = 0.0
                self.ep_ret_g[done] = 0.0
                self.ep_ret_l[done] = 0.0
        self.env_steps += T * E
        fin = torch.cat(finished) if finished else torch.zeros(0, 3, dtype=torch.float64)
        self.episodes_done += fin.shape[0]
        n = T * E
        stats = {
            "ep_return": float(fin[:, 0].mean()) if len(fin) else math.nan,
            "ep_return_global": float(fin[:, 1].mean()) if len(fin) else math.nan,
            "ep_return_local": float(fin[:, 2].mean()) if len(fin) else math.nan,
            "reward_mean": float(buf.reward.double().mean()),
            "reward_global_mean": r_g / n,
            "reward_local_mean": r_l / n,
            "interventions": n_int,
            "intervention_rate": n_int / (n * m),
            "relaxed_steps": n_rel,
            "collisions": n_col,
        }
        return buf, stats

    # ------------------------------------------------------------------ PPO update
    def _set_lr(self) -> float:
        frac = 1.0 - self.update / self.num_updates if self.mcfg.lr_decay == "linear" else 1.0
        for opt in (self.actor_opt, self.critic_opt):
            for g in opt.param_groups:
                g["lr"] = g["lr0"] * frac
        return float(self.actor_opt.param_groups[0]["lr"])

    def minibatch_loss(self, mb: Minibatch, agents: Tensor | None = None,
                       group: Tensor | None = None) -> PPOLoss:
        """Clipped surrogate (paper Eq. L^clip), entropy and clipped value loss of one minibatch.

        The mean is recomputed through the safety layer on the stored inputs and the stored action
        is scored under it, so ``ratio`` compares the same action under the new and the old policy.
        Works in the dtype of the actor's weights (tests run it in float64). ``agents (B, m)`` bool:
        the real agents of each row (padded ones are left out of the surrogate); None: all.
        ``group (B,)``: each row's layout group (the layer of an any-layout method); None: one layout.
        """
        mc = self.mcfg
        wdt = self.actor.log_std.dtype
        view = CAVView(self.layout, mb.view_s, mb.view_v, mb.view_v_prev, mb.view_a_last, 0,
                       self.cfg.platoon.dt)
        pred = Prediction(mb.pred_a_hat, mb.pred_bound)
        mean, _ = self.safe_mean(mb.obs.to(wdt), view, pred, group)
        log_std = self.actor.log_std
        logp = gaussian_log_prob(mb.action.to(wdt), mean, log_std)
        log_ratio = logp - mb.log_prob.to(wdt)
        ratio = log_ratio.exp()
        a_mb = mb.adv[:, None].to(wdt)  # team advantage, shared by the agents of an env step
        surr = torch.min(ratio * a_mb, ratio.clamp(1 - mc.clip, 1 + mc.clip) * a_mb)
        if agents is None:
            pg = -surr.mean()
        else:
            w = agents.to(wdt)
            pg = -(surr * w).sum() / w.sum()
        ent = gaussian_entropy(log_std).mean()
        v = self.critic(mb.state.to(next(self.critic.parameters()).dtype)).to(wdt)
        ret = mb.ret_n.to(wdt)
        err = (v - ret) ** 2
        if mc.value_clip is not None:
            old = mb.old_v_n.to(wdt)
            v_c = old + (v - old).clamp(-mc.value_clip, mc.value_clip)
            err = torch.max(err, (v_c - ret) ** 2)
        return PPOLoss(pg, ent, 0.5 * err.mean(), ratio, log_ratio)

    def prepare(self, buf: Rollout) -> PPOBatch:
        """GAE on the batch, ValueNorm update (MAPPO), advantage normalisation.

        Returns the flat batch, advantages ``(N,)``, normalised value targets and old values
        ``(N,)`` (in the updated ValueNorm's units) and the explained variance.
        """
        mc = self.mcfg
        with torch.no_grad():
            values = self.value_norm.denormalize(self.critic(buf.state))
            next_values = self.value_norm.denormalize(self.critic(buf.final_state))
            adv, returns = compute_gae(buf.reward, values, next_values, buf.terminated,
                                       buf.terminated | buf.truncated, mc.gamma, mc.gae_lambda)
            self.value_norm.update(returns)
            ret_n = self.value_norm.normalize(returns).reshape(-1)
            old_v_n = self.value_norm.normalize(values).reshape(-1)
            adv = adv.reshape(-1)
            if mc.adv_norm:  # rows t * E + e: per layout group, per mix component, or the whole batch
                group = (self.env_group.expand(self.T, -1).reshape(-1) if self.env_group is not None
                         else buf.group.reshape(-1) if mc.adv_norm_groups == "component" else None)
                adv = normalize_advantages(adv, group)
            ev = 1.0 - float((returns - values).var() / returns.var().clamp_min(1e-12))
        return PPOBatch(buf.flat(), adv, ret_n, old_v_n, ev)

    def ppo_update(self, buf: Rollout) -> UpdateInfo:
        """Paper Eqs. (critic loss) and (L^clip) on the batch, ``epochs`` x ``minibatches``."""
        mc = self.mcfg
        batch = self.prepare(buf)
        N = batch.adv.shape[0]
        actor_params = [p for g in self.actor_opt.param_groups for p in g["params"]]
        critic_params = list(self.critic.parameters())
        sums = {"pg_loss": 0.0, "value_loss": 0.0, "entropy": 0.0, "approx_kl": 0.0, "clipfrac": 0.0}
        count = 0
        for epoch in range(mc.epochs):
            perm = torch.randperm(N, generator=self.sample_gen)
            # one gather per minibatch into fresh tensors: a minibatch cut as a view out of a batch
            # permuted once was measured to change the critic's rounding where its rows do not start
            # on a 64-byte boundary (the linear layers' vector kernels depend on the alignment)
            for mb, idx in enumerate(perm.chunk(mc.minibatches)):
                # flat rows are t * E + e: environment idx % E (its agents' mask)
                agents = None if self.agent_mask is None else self.agent_mask[idx % self.mcfg.envs]
                group = None if self.layer_group is None else self.layer_group[idx % self.mcfg.envs]
                L = self.minibatch_loss(batch.minibatch(idx), agents, group)
                self.actor_opt.zero_grad(set_to_none=True)
                self.critic_opt.zero_grad(set_to_none=True)
                loss = L.pg - mc.entropy_coef * L.entropy + mc.value_coef * L.value
                if not bool(torch.isfinite(loss)):
                    bad = [k for k, v in (("policy", L.pg), ("entropy", L.entropy), ("value", L.value))
                           if not bool(torch.isfinite(v))]
                    raise TrainingDivergedError(
                        f"training diverged ({_where(self.update, epoch, mb)}): non-finite loss "
                        f"({', '.join(bad)} term)")
                loss.backward()
                # each optimiser's gradient norm, once: the non-finite check reads it and the clip
                # scales by it (what clip_grad_norm_ computes itself; the same numbers)
                norms = [_grad_norm(ps) for ps in (actor_params, critic_params)]
                if not all(math.isfinite(float(n)) for n in norms):
                    name = _nonfinite(self.named_params, grad=True)
                    if name is not None:
                        raise TrainingDivergedError(
                            f"training diverged ({_where(self.update, epoch, mb)}): non-finite gradient "
                            f"of {name}")
                if mc.max_grad_norm is not None:
                    for ps, n in zip((actor_params, critic_params), norms, strict=True):
                        torch.nn.utils.clip_grads_with_norm_(ps, mc.max_grad_norm, n)
                self.actor_opt.step()
                self.critic_opt.step()
                name = _nonfinite(self.named_params, grad=False)
                if name is not None:
                    raise TrainingDivergedError(
                        f"training diverged ({_where(self.update, epoch, mb)}): non-finite parameter "
                        f"{name} after the optimiser step")
                with torch.no_grad():
                    sums["pg_loss"] += float(L.pg)
                    sums["value_loss"] += float(L.value)
                    sums["entropy"] += float(L.entropy)
                    ratio, log_ratio = (L.ratio, L.log_ratio) if agents is None else (
                        L.ratio[agents], L.log_ratio[agents])
                    sums["approx_kl"] += float(((ratio - 1) - log_ratio).mean())
                    sums["clipfrac"] += float(((ratio - 1).abs() > mc.clip).float().mean())
                count += 1
        return UpdateInfo(**{k: v / count for k, v in sums.items()}, explained_var=batch.explained_var)

    def iterate(self) -> dict[str, float]:
        """One rollout and one PPO update; returns the log row of this update."""
        t0 = time.perf_counter()
        lr = self._set_lr()
        buf, stats = self.collect()
        losses = self.ppo_update(buf)._asdict()
        self.update += 1
        dt = time.perf_counter() - t0
        g = self.head.gains()
        row: dict[str, float] = {
            "update": self.update, "env_steps": self.env_steps,
            "episode": self.env_steps / self.cfg.platoon.steps, "episodes_done": self.episodes_done,
            **stats, "gamma_cav": g.get("gamma_cav", math.nan), "gamma_hdv": g.get("gamma_hdv", math.nan),
            **losses, "std": float(self.actor.log_std.detach().exp().mean()), "actor_lr": lr,
            "env_steps_per_s": self.T * self.mcfg.envs / dt, "wall_s": dt,
        }
        self.log.append(row)
        return row

    # ------------------------------------------------------------------ checkpoint state
    def state_dict(self) -> dict[str, Any]:
        """Everything a resume needs (plain tensors / containers: ``weights_only`` loadable)."""
        st = self.env.sim.state
        sd: dict[str, Any] = {
            "method": self.method.id,  # files store the id string
            "seed": self.seed,
            "config": _config_dump(self.cfg),
            "mappo": _mappo_dump(self.mcfg),
            "predictor": dict(self.head.predictor_info),
            "dims": {"obs_dim": self.obs_dim, "state_dim": self.state_dim, "m": self.m, "W": self.W},
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "safety": self.head.state_dict(),
            "obs_rms": self.obs_rms.state_dict(),
            "state_rms": self.state_rms.state_dict(),
            "value_norm": self.value_norm.state_dict(),
            "actor_opt": _opt_state(self.actor_opt),
            "critic_opt": _opt_state(self.critic_opt),
            "progress": {"update": self.update, "num_updates": self.num_updates,
                         "env_steps": self.env_steps, "episodes_done": self.episodes_done},
            "env": {"s": st.s.clone(), "v": st.v.clone(), "a": st.a.clone(), "k": st.k,
                    "t": self.env.t.clone(), "generator": self.env.sim.generator.get_state(),
                    "ep_ret": self.ep_ret.clone(), "ep_ret_g": self.ep_ret_g.clone(),
                    "ep_ret_l": self.ep_ret_l.clone()},
            "sample_generator": self.sample_gen.get_state(),
            "log": [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in self.log],
            "torch_version": str(torch.__version__),
        }
        # the drawn drivers, V2V filter and training-mix state (PlatoonVecEnv.extra_state); only when
        # there is any, so that a default run's checkpoint keeps its bytes
        if isinstance(self.env, LayoutMixEnv):  # the placements trained on (only then: paper bytes stay)
            sd["layouts"] = [{"n": n, "cavs": list(c)} for n, c in self.env.layouts]
        extra = self.env.extra_state()
        if extra.get("drivers") or extra.get("v2v") is not None or "train_mix" in extra:
            sd["env"]["extra"] = _pack_inf(extra)
        return sd

    def load_state_dict(self, ck: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict` (the trainer must be built with the same settings)."""
        self.actor.load_state_dict(ck["actor"])
        self.critic.load_state_dict(ck["critic"])
        self.head.load_state_dict(ck["safety"])
        self.obs_rms.load_state_dict(ck["obs_rms"])
        self.state_rms.load_state_dict(ck["state_rms"])
        self.value_norm.load_state_dict(ck["value_norm"])
        _load_opt(self.actor_opt, ck["actor_opt"], self.adam_flags)
        _load_opt(self.critic_opt, ck["critic_opt"], self.adam_flags)
        p = ck["progress"]
        self.update, self.env_steps, self.episodes_done = p["update"], p["env_steps"], p["episodes_done"]
        e = ck["env"]
        self.env.sim.state = PlatoonState(e["s"].clone(), e["v"].clone(), e["a"].clone(), int(e["k"]))
        self.env.t = e["t"].clone()
        self.env.sim.generator.set_state(e["generator"])
        if "extra" in e:
            self.env.load_extra_state(_unpack_inf(e["extra"]))
        self.ep_ret, self.ep_ret_g = e["ep_ret"].clone(), e["ep_ret_g"].clone()
        self.ep_ret_l = e["ep_ret_l"].clone()
        self.sample_gen.set_state(ck["sample_generator"])
        self.log = [dict(r) for r in ck["log"]]
        obs, state, view = self.env._obs(self.env.sim.state)
        # the normalisers already hold these observations (saved after _observe): only normalise
        self.obs_n = self.obs_rms.normalize(obs)
        self.state_n = self.state_rms.normalize(state)
        self.view = view


@dataclass(frozen=True)
class RunPlan:
    """What :func:`prepare_run_dir` decided for a run folder.

    ``resume``: load ``out/checkpoint.pt`` and continue; otherwise start from scratch (pass
    ``resume=False`` to :func:`train`, which first removes the leftovers of the earlier attempt).
    ``note``: one line for the user when the decision differs from what was asked (``--resume`` on
    a folder without a checkpoint) or leftovers are replaced; ``None`` otherwise.
    """

    out: Path
    resume: bool
    note: str | None = None


def prepare_run_dir(out: str | Path, resume: bool) -> RunPlan:
    """Decide, before any work, how ``train`` may use the run folder ``out``; creates nothing.

    ========================================  ====================  =================================
    folder holds                              ``resume=False``      ``resume=True``
    ========================================  ====================  =================================
    nothing (or does not exist)               fresh start           fresh start, with a note
    leftovers of a run killed before its      fresh start (the      fresh start, with a note
    first checkpoint (log.csv, tb/, no        leftovers are
    checkpoint.pt, no marker)                 replaced), a note
    ``checkpoint.pt`` (finished or not)       refused               resume
    the marker but no ``checkpoint.pt``       refused               refused
    ========================================  ====================  =================================

    Refusals are one :class:`~safeplatoon.config.ConfigError` line naming ``out`` (also an empty
    path, a file, an unwritable place: :func:`safeplatoon.runtime.io.check_output_folder`). The caller still
    checks that a resumed run's settings match its checkpoint.
    """
    p = check_output_folder(out)
    ck, done = p / "checkpoint.pt", p / RUN_COMPLETE
    if ck.is_file():
        if resume:
            return RunPlan(p, True)
        state = "a finished" if done.is_file() else "an unfinished"
        raise ConfigError(
            f"field 'out': {str(p)!r} already holds {state} training run (checkpoint.pt); "
            "use --resume or another --out"
        )
    if done.is_file():
        raise ConfigError(
            f"field 'out': {str(p)!r} holds a finished training run ({RUN_COMPLETE}) without its "
            "checkpoint.pt; use another --out"
        )
    left = [n for n in _RUN_LEFTOVERS if (p / n).exists()]
    if resume:
        why = "the run stopped before its first checkpoint" if left else "nothing to resume"
        return RunPlan(p, False, f"no checkpoint.pt in {str(p)!r} ({why}): starting from scratch")
    if left:
        return RunPlan(p, False, f"{str(p)!r} holds {', '.join(left)} of a run that stopped before its "
                                 "first checkpoint: starting from scratch")
    return RunPlan(p, False)


def _clear_run(out: Path) -> None:
    """Remove an earlier attempt's run files (the marker first), leaving anything else alone."""
    for name in (RUN_COMPLETE, "checkpoint.pt", *_RUN_LEFTOVERS):
        f = out / name
        if f.is_dir():
            shutil.rmtree(f)
        elif f.exists():
            f.unlink()


def _restore_timings(trainer: MAPPOTrainer, log_path: Path) -> None:
    """Put the timing columns of the updates a resumed checkpoint holds back from ``log.csv``."""
    if not log_path.is_file():
        return
    try:
        with log_path.open(newline="", encoding="utf-8") as fh:
            old = {r.get("update"): r for r in csv.DictReader(fh)}
    except (OSError, csv.Error, UnicodeDecodeError):
        return
    for row in trainer.log:
        r = old.get(str(row["update"]))
        for c in TIMING_COLUMNS:
            if c not in row:
                try:
                    row[c] = float(r[c]) if r and r.get(c) else math.nan
                except ValueError:
                    row[c] = math.nan


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def train(
    cfg: Config, mcfg: MAPPOConfig, method: Method, seed: int, out: str | Path, *,
    resume: bool = False, progress: bool = True,
) -> Path:
    """Train ``method`` and write ``out/{log.csv, checkpoint.pt, policy.pt, complete.json, tb/}``.

    ``log.csv`` is rewritten after every update; ``checkpoint.pt`` (everything a resume needs) after
    the first update, every ``checkpoint_every`` updates and after the last; then ``policy.pt``
    (weights, normalisers, gains and metadata only) and last the marker :data:`RUN_COMPLETE`
    (method, seed, updates and the sha256 of both files). Each file is written atomically. The
    run folder's lock (:func:`safeplatoon.runtime.io.folder_lock`) is held from before the first write to
    the end: a second writer on the same folder is refused with one line, not let in.
    ``resume=False`` first removes an earlier attempt's run files (:func:`prepare_run_dir` decides
    whether that is allowed). A non-finite action, loss, gradient or parameter raises
    :class:`TrainingDivergedError` naming what diverged and the last good checkpoint kept; nothing
    non-finite is ever written. Returns the path of ``policy.pt``. ``progress``: a bar over the
    updates where :func:`~safeplatoon.runtime.progress.progress_enabled` allows one (``False``: never).
    """

    require_method(method, "train")
    out = Path(out)
    ck_path = out / "checkpoint.pt"
    with reproducible(mcfg.threads), ExitStack() as held:
        trainer = MAPPOTrainer(cfg, mcfg, method, seed)
        held.enter_context(folder_lock(out))  # one writer per run folder (refused, not queued)
        if resume:
            trainer.load_state_dict(load_checkpoint(ck_path, kind="train"))
            _restore_timings(trainer, out / "log.csv")
        if not resume:
            _clear_run(out)
        else:
            (out / RUN_COMPLETE).unlink(missing_ok=True)
        saved = trainer.update if resume else None  # update of the checkpoint on disk

        def kept() -> str:
            if saved is None:
                return (f"no checkpoint was written (it diverged before the first); {str(out)!r} "
                        "can be started again")
            return f"kept the last good checkpoint {str(ck_path)!r} (update {saved})"

        def save_train_checkpoint() -> None:
            nonlocal saved
            state = trainer.state_dict()
            bad = find_nonfinite(state)
            if bad is not None:
                raise TrainingDivergedError(
                    f"training diverged (update {trainer.update}): non-finite {bad}; {kept()}")
            save_checkpoint(ck_path, state, kind="train")
            saved = trainer.update

        writer = None
        if mcfg.tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            writer = SummaryWriter(str(out / "tb"), purge_step=trainer.update + 1 if resume else None)
        bar = progress_bar(trainer.num_updates, f"train {method.id}", unit="upd", initial=trainer.update,
                           force=None if progress else False)
        try:
            while trainer.update < trainer.num_updates:
                try:
                    row = trainer.iterate()
                except TrainingDivergedError as exc:
                    raise TrainingDivergedError(f"{exc}; {kept()}") from None
                write_log_csv(out / "log.csv", trainer.log, LOG_COLUMNS)
                if writer is not None:
                    for k, v in row.items():
                        if k != "update" and isinstance(v, int | float) and math.isfinite(v):
                            writer.add_scalar(f"{method.id}/{k}", v, trainer.update)
                last = next((r["ep_return"] for r in reversed(trainer.log) if math.isfinite(r["ep_return"])),
                            math.nan)
                bar.set_postfix(episode=f"{row['episode']:.1f}/{mcfg.episodes}", ret=f"{last:.1f}",
                                interv=row["interventions"], refresh=False)
                bar.update(1)
                u = trainer.update
                if u == 1 or u % mcfg.checkpoint_every == 0 or u == trainer.num_updates:
                    save_train_checkpoint()
        finally:
            bar.close()
            if writer is not None:
                writer.close()
        policy_path = out / "policy.pt"
        save_checkpoint(policy_path, export_policy(trainer.state_dict()), kind="policy")
        write_json(out / RUN_COMPLETE, {
            "format": RUN_FORMAT, "method": method.id, "seed": trainer.seed, "updates": trainer.update,
            "episodes": mcfg.episodes, "policy_sha256": _sha256(policy_path),
            "checkpoint_sha256": _sha256(ck_path),
        })
    return policy_path
