"""Coverage of a deployed conformal bound: does ``R <= C`` hold on the run's own truth?

The score is paper Sec. III-C.2's: ``R`` of the true accelerations of a CAV's neighbours against
the prediction ``a_hat`` (:func:`~.threshold.nonconformity_scores`), covered when ``R <= C``.
:class:`CoverageProbe` scores it during a run (a controller wrapper that sees the predictor's
``a_hat`` and ``C`` of every step and then the true next state); :func:`trajectory_coverage` (and
:meth:`CoverageProbe.score_recorded`) score the same from a recorded trajectory, for a backend
without a per-step observer (SUMO). Steps from an episode's first collision on are not scored
(vehicles overlap; the calibration data drops them too).
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..loop.controllers import Controller
from ..loop.rollout import Trajectory
from ..loop.view import CAVView, Layout, make_view
from ..platoon.simulator import PlatoonState
from .predictor import ConformalPredictor
from .threshold import nonconformity_scores, window_gather


def conformal_predictor_of(ctrl: Controller) -> ConformalPredictor | None:
    """The calibrated predictor whose bound ``C`` the controller's layer applies (coop-cp), or
    ``None`` (no layer, or a layer without the conformal margin)."""
    head = getattr(ctrl, "head", None)  # PolicyController (learned methods)
    if head is not None:
        pred, mode = getattr(head, "predictor", None), getattr(head, "mode", None)
    else:  # SafeController (a car-following controller behind a layer)
        layer = getattr(ctrl, "layer", None)
        pred, mode = getattr(ctrl, "predictor", None), getattr(layer, "mode", None)
    return pred if mode == "coop-cp" and isinstance(pred, ConformalPredictor) else None


class CoverageProbe:
    """A controller that also scores ``predictor``'s bound: at every step the predictor's ``a_hat``
    of the accelerations applied from this step to the next and its bound ``C``, then
    (:meth:`observe`, with the true next state) whether ``R <= C`` for every CAV (module
    docstring). Counts per environment: ``covered`` and ``scored`` (CAV, step) pairs, ``bound_sum``.

    ``predictor`` is asked through ``predict_static`` (the calibrated ``C``; stateless, so it may
    be the controller's own predictor) unless ``adaptive``: then through ``predict``, whose ACI
    state advances once per step, so it must be a predictor object of its own."""

    def __init__(
        self, inner: Controller, predictor: ConformalPredictor, layout: Layout, *, adaptive: bool = False
    ) -> None:
        self.inner, self.pred, self.layout, self.adaptive = inner, predictor, layout, adaptive
        self.name = inner.name
        self.reset(1)

    def reset(self, batch_size: int) -> None:
        self.inner.reset(batch_size)
        if self.adaptive:
            self.pred.reset(batch_size)
        self._clear(batch_size)

    def _clear(self, batch_size: int) -> None:
        self.covered = torch.zeros(batch_size, dtype=torch.long)
        self.scored = torch.zeros(batch_size, dtype=torch.long)
        self.bound_sum = torch.zeros(batch_size, dtype=torch.float64)
        self._alive = torch.ones(batch_size, dtype=torch.bool)
        self._a_hat: Tensor | None = None
        self._C: Tensor | None = None

    def act(self, view: CAVView) -> Tensor:
        p = self.pred.predict(view) if self.adaptive else self.pred.predict_static(view)
        self._a_hat, self._C = p.a_hat, p.bound
        return self.inner.act(view)

    def observe(self, new: PlatoonState) -> None:
        if self._a_hat is None or self._C is None:
            return
        self.score(self._a_hat, self._C, new, self._alive)
        self._alive &= (new.s > 0).all(dim=1)
        self._a_hat = self._C = None

    def score(self, a_hat: Tensor, C: Tensor, new: PlatoonState, live: Tensor) -> None:
        """Add one step: ``R <= C`` per CAV (``R`` of the true ``new.a`` against ``a_hat``),
        counted where ``live (B,)``."""
        truth = window_gather(self.layout, new.a)
        R = nonconformity_scores(truth, a_hat, self.layout)  # (B, m)
        ok = (R <= C).sum(dim=1)
        m = R.shape[1]
        zero = torch.zeros_like(ok)
        self.covered += torch.where(live, ok, zero)
        self.scored += torch.where(live, torch.full_like(ok, m), zero)
        self.bound_sum += torch.where(live, C.sum(dim=1).to(torch.float64), 0.0)

    def score_recorded(self, traj: Trajectory, steps_run: Tensor | None = None) -> None:
        """The counts of a run computed after it, from its recorded trajectory (replacing any
        counts so far). Step ``k``: ``predict_static`` on the view the CAVs had (the observed
        state ``obs_*`` where the V2V filter acted, else the true state ``(s[k], v[k], a[k-1])``,
        ``a = 0`` at ``k = 0`` as at a reset) against the true accelerations ``a[k]`` applied from
        ``k`` to ``k + 1``; the same scoring and stop at the first collision (``s <= 0`` in the
        state after a step) as :meth:`observe`. ``steps_run (B,)``: the steps each environment
        simulated (the SUMO metric ``episode_steps``; later steps of a recording are padding and
        not scored)."""
        T, B = traj.s.shape[0], traj.s.shape[1]
        self._clear(B)
        s_next = torch.cat([traj.s[1:], traj.final_s[None]])
        v_next = torch.cat([traj.v[1:], traj.final_v[None]])
        alive = torch.ones(B, dtype=torch.bool)
        with torch.no_grad():
            for k in range(T):
                if traj.obs_s is not None and traj.obs_v is not None and traj.obs_a is not None:
                    seen = PlatoonState(traj.obs_s[k], traj.obs_v[k], traj.obs_a[k], k)
                else:
                    a_k = traj.a[k - 1] if k > 0 else torch.zeros_like(traj.v[0])
                    seen = PlatoonState(traj.s[k], traj.v[k], a_k, k)
                p = self.pred.predict_static(make_view(self.layout, seen, traj.dt))
                live = alive if steps_run is None else alive & (k < steps_run)
                new = PlatoonState(s_next[k], v_next[k], traj.a[k], k + 1)
                self.score(p.a_hat, p.bound, new, live)
                alive &= (new.s > 0).all(dim=1)

    def stats(self) -> dict[str, Tensor]:
        return self.inner.stats()


def coverage_probe(ctrl: Controller, layout: Layout) -> CoverageProbe | None:
    """The :class:`CoverageProbe` of the bound ``ctrl``'s layer applies (coop-cp), else ``None``
    (a probe factory of :func:`safeplatoon.evaluation.experiment.run_experiment`)."""
    pred = conformal_predictor_of(ctrl)
    return None if pred is None else CoverageProbe(ctrl, pred, layout)


class _Idle:
    """The inner controller of a probe that only scores a recorded run (never asked to act)."""

    name = "recorded"

    def reset(self, batch_size: int) -> None:
        pass

    def act(self, view: CAVView) -> Tensor:  # pragma: no cover - never called
        raise RuntimeError("a recorded run is scored, not driven")

    def stats(self) -> dict[str, Tensor]:
        return {}


def trajectory_coverage(
    traj: Trajectory, predictor: ConformalPredictor, layout: Layout, *, steps_run: Tensor | None = None
) -> CoverageProbe:
    """A probe of ``predictor`` holding the counts of a recorded run
    (:meth:`CoverageProbe.score_recorded`)."""
    probe = CoverageProbe(_Idle(), predictor, layout)
    probe.score_recorded(traj, steps_run)
    return probe
