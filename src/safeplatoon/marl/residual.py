"""Residual action on a car-following prior (``mappo.action: residual``) [ours].

Residual reinforcement learning (Silver et al. 2018, "Residual Policy Learning"; Johannink et al.
2019, "Residual Reinforcement Learning for Robot Control"): the actor does not output the CAV's
nominal action itself but a correction to a hand-designed controller that already does the task
roughly. Here the prior is the CTH-ACC law of the linear baseline
(:meth:`~safeplatoon.loop.controllers.LinearController.feedback`, gains and spacing rule in
``mappo.nominal``)::

    u_nom = k_s (s - s_0 - T_h v) + k_v (v_prev - v)      # the CAV's own observed (s, v, v_prev)
    u_RL  = u_nom + actor(norm(obs))                      # what the safety layer gets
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
"""

from __future__ import annotations

from torch import Tensor

from ..config import MAPPOConfig, PlatoonConfig
from ..loop.controllers import LinearController
from ..loop.view import CAVView


def nominal_law(platoon: PlatoonConfig, mcfg: MAPPOConfig) -> LinearController | None:
    """The prior of ``mcfg.action == "residual"`` (``mcfg.nominal`` on ``platoon``'s ``(s*, v*)``);
    None under ``absolute``."""
    return LinearController(platoon, mcfg.nominal) if mcfg.action == "residual" else None


def command(u_res: Tensor, nominal: LinearController | None, view: CAVView) -> Tensor:
    """``u_RL (B, m)``: the actor's output ``u_res`` plus, under a ``nominal`` law, its unclipped
    feedback on ``view`` (in ``u_res``'s dtype); ``u_res`` unchanged without one."""
    if nominal is None:
        return u_res
    return u_res + nominal.feedback(view).to(u_res.dtype)
