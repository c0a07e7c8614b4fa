"""Residual action on a car-following prior (``mappo.action: residual``) [ours].

Residual reinforcement learning (Silver et al. 2018, "Residual Policy Learning"; Johannink et al.
2019, "Residual Reinforcement Learning for Robot Control"): the actor does not output the CAV's
nominal action itself but a correction to a hand-designed controller that already does the task
roughly. Here the prior is the CTH-ACC law of the linear baseline
(:meth:`~safeplatoon.loop.controllers.LinearController.feedback`, gains and spacing rule in
``mappo.nominal``)::

    u_nom = k_s (s - s_0 - T_h v) + k_v (v_prev - v)      # the CAV's own observed (s, v, v_prev)
    u_res = actor(norm(obs)), or b tanh(actor(norm(obs)) / b) with mappo.residual_bound b
    u_RL  = u_nom + u_res                                 # what the safety layer gets
    mean  = layer(u_RL, view, pred).u                     # M2: u_RL
    a     ~ N(mean, std)                                  # the simulator clips a to [a_min, a_max]

Why: out of the training distribution (a cruise-speed change when training saw only the paper's
zero-mean disturbance) the tanh MLP extrapolates to a bounded, about constant output, while the
prior's feedback keeps growing with the spacing and speed errors, so a CAV that closes in on a
slower predecessor still brakes.

Details:

- ``u_nom`` is computed from the same :class:`~safeplatoon.loop.view.CAVView` the actor's observation
  is built from (the observed state under ``v2v`` imperfections), so the policy stays deployable:
  the CAV reads only its own spacing and velocity and its predecessor's velocity.
- ``u_nom`` does not depend on the parameters; the update recomputes it from the stored view, so
  the recomputed mean is the collected one. The sampled action is ``a = u_nom + (mean - u_nom) +
  std * noise``: under M2 ``a - u_nom`` is the sampled residual and ``log N(a; mean, std) =
  log N(a - u_nom; actor(obs), std)``, its log-probability (a Gaussian is translation invariant).
  No clip enters before the sample: the prior is not clipped (the simulator clips the sum, which is
  part of the environment, as for the absolute action).
- The safety layer (M3-M5) sees the full command ``u_nom + u_res``, not the residual alone.
- ``mappo.residual_bound`` bounds the residual's *mean* smoothly (the exploration noise is not
  bounded; the log-probability stays that of the sampled residual under ``N(u_res, std)``). Without
  it the actor may cancel the prior's spacing feedback inside its training range and extrapolate
  that cancellation outside: measured, a CAV then settled where ``u_res = -u_nom``, 8.4 m short of
  the prior's spacing rule. With it, behind a predecessor at constant speed the closed loop can
  settle at most ``b / k_s`` from the rule.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..config import MAPPOConfig, PlatoonConfig
from ..loop.controllers import LinearController
from ..loop.view import CAVView


@dataclass(frozen=True)
class ResidualAction:
    """The prior ``law`` (``mappo.nominal`` on the platoon's ``(s*, v*)``) and the residual's
    ``bound`` (``mappo.residual_bound``; None: unbounded)."""

    law: LinearController
    bound: float | None

    def residual(self, out: Tensor) -> Tensor:
        """``u_res``: the actor's output ``out``, or ``b tanh(out / b)`` under a bound ``b``."""
        return out if self.bound is None else self.bound * torch.tanh(out / self.bound)

    def __call__(self, out: Tensor, view: CAVView) -> Tensor:
        """``u_RL = u_nom(view) + u_res(out)`` ``(B, m)``, in ``out``'s dtype (the prior unclipped)."""
        return self.residual(out) + self.law.feedback(view).to(out.dtype)


def residual_action(platoon: PlatoonConfig, mcfg: MAPPOConfig) -> ResidualAction | None:
    """The residual action of ``mcfg.action == "residual"``; None under ``absolute``."""
    if mcfg.action != "residual":
        return None
    return ResidualAction(LinearController(platoon, mcfg.nominal), mcfg.residual_bound)


def command(out: Tensor, residual: ResidualAction | None, view: CAVView) -> Tensor:
    """``u_RL (B, m)`` from the actor's output ``out``: ``out`` itself under the absolute action,
    ``residual(out, view)`` under a residual one."""
    return out if residual is None else residual(out, view)
