r"""CAV barrier functions for the safety layer: the paper's ``h = s - tau v``, a braking-aware
barrier that keeps the CAV constraint feasible for the discrete-time dynamics as simulated, and
two variants of it that bound the vehicle ahead's braking by what is known of it (sections 4, 5).

Both return one CAV constraint row in the layer's form (paper Eq. cbf_CAV, SPEC.md section 6)

.. math::  L_f + L_g u + \gamma h \ge 0 , \qquad u \in [a_{min}, a_{max}] ,

as ``(h, Lf, Lg)``: :func:`paper_cav_row` and :func:`braking_cav_row` share one signature,
:data:`CAV_ROWS` maps the name (``"paper"``, ``"braking"``) to the function.

Dynamics (:mod:`safeplatoon.platoon.simulator`, forward Euler with clip and velocity floor), for the ego
CAV (spacing ``s``, velocity ``v``, command ``u``) behind the vehicle ahead (velocity ``v_l``,
acceleration ``a_l``)::

    s'   = s + dt (v_l - v)                       # the OLD velocities: s' does not depend on u
    v'   = max(0, v + dt clip(u, a_min, a_max))
    v_l' = max(0, v_l + dt a_l)

1. The paper's barrier
----------------------
``h = s - tau v``, ``L_f h = v_l - v``, ``L_g h = -tau``. Under Euler without the floor,
``h(x') = h + dt (L_f + L_g u)`` exactly, so its row is the discrete-time condition
``h(x') >= (1 - gamma dt) h(x)``. It ignores the actuator limit: at ``u = a_min`` the row reads
``(v_l - v) + tau b_e + gamma h >= 0`` (``b_e = |a_min|``), which fails at every state with
``h < ((v - v_l) - tau b_e) / gamma``: e.g. ``h = 0`` and a closing speed above
``tau b_e = 1.5 m/s``. Then no admissible ``u`` satisfies it and the layer relaxes it.

2. The braking barrier
----------------------
*Worst-case continuation.* From ``x = (s, v, v_l)`` let the vehicle ahead brake at
``b_l = lead_brake`` and the ego at ``b_e = |a_min|`` from this step on, under the simulator's
update::

    w_m = max(0, v_l - m b_l dt),   e_m = max(0, v - m b_e dt),
    s_m = s + dt sum_{i<m} (w_i - e_i),                        m = 0, 1, 2, ...

(``max(0, max(0, a) - c) = max(0, a - c)`` for ``c >= 0``, so the floored Euler recursion is this
closed form). Define

.. math::  h_B(x) = \min_{m \ge 0} \big(s_m - \tau e_m\big) = s - S_B(v, v_l) .

The minimum is over a finite set: once both velocities are 0 (``m >= K = max(ceil(v / (b_e dt)),
ceil(v_l / (b_l dt)))``) every term equals the last, so ``m = 0..K`` suffice; the code takes a
horizon of ``K + 1`` steps from the data (no velocity cap is assumed) and one ``cumsum``. ``s``
enters every term with coefficient 1, so ``S_B(v, v_l) = -min_m (s_m - s - tau e_m)`` is the
spacing the barrier needs (:func:`braking_spacing`), and ``L_f``, ``L_g`` below do not depend on
``s``, like the paper's.

Properties (each proven here, each tested in ``tests/test_safety_barriers.py``):

(P1) ``h_B <= h``: the ``m = 0`` term is ``s - tau v = h``. So ``h_B >= 0`` implies the paper's
     ``h >= 0``, hence ``s >= tau v >= 0``.
(P2) *Monotonicity.* ``w_m`` is non-decreasing in ``v_l`` and ``e_m`` non-decreasing in ``v``, so
     every term is non-decreasing in ``v_l`` and non-increasing in ``v``; so is ``h_B``.
(P3) *Suffix.* Along the worst-case trajectory, the state one step on is
     ``x_1 = (s_1, e_1, w_1)`` (``e_1 = max(0, v + dt a_min)``: the ego applies ``u = a_min``,
     an admissible input because ``b_e = |a_min|``), and its own continuation is the suffix
     ``m >= 1`` of ``x``'s. Hence ``h_B(x_1) = min_{m >= 1} (...) >= h_B(x)``.
(P4) *Concavity in u.* Fix ``x`` and the worst-case ``v_l' = w_1``; let
     ``phi(u) = h_B(s', max(0, v + dt u), w_1)``. Each term of ``phi`` is
     ``const - dt sum_{i<m} max(0, v + dt u - i b_e dt) - tau max(0, v + dt u - m b_e dt)``:
     a constant minus non-negative combinations of convex functions of ``u``, so concave; the
     minimum of concave functions is concave. By (P2) ``phi`` is non-increasing, and
     ``phi(a_max) < phi(u_0)`` (``u_0`` below; ``tau > 0`` and ``v'(a_max) > v'(u_0) >= 0``, so the
     minimising term at ``u_0`` strictly decreases), so the slopes below are ``< 0``.

*One-step (discrete-time) CBF condition*, the role the Lie derivatives play in continuous time:

.. math::  h_B(x_{k+1}) \ge (1 - \gamma\,dt)\, h_B(x_k), \qquad 0 \le \gamma\,dt \le 1 .

By (P2) the worst case over ``a_l >= -b_l`` is ``v_l' = w_1``, i.e. ``h_B(x_{k+1}) >= phi(u)``.
Let ``u_0 = max(a_min, -v / dt)``: on ``[a_min, u_0]`` the floor stops the ego within the step
(``v' = 0``), so ``phi(u) = phi(a_min)`` there (``u_0 = a_min`` when ``v >= |a_min| dt``). By (P4)
the chord of ``phi`` through ``u_0`` and ``a_max``,
``c(u) = phi(u_0) + slope (u - u_0)``, ``slope = (phi(a_max) - phi(u_0)) / (a_max - u_0) < 0``,
is below ``phi`` on ``[u_0, a_max]`` and exact at both ends (the tightest line through
``(u_0, phi(u_0))`` that stays below ``phi`` there). (The chord through ``a_min`` instead is also
valid but needlessly conservative at low speed: at ``v = 0`` it forbids ``u = 0`` when ``h_B`` is
small, though standing still is safe.) The linear row
``c(u) >= (1 - gamma dt) h_B(x)`` is, divided by ``dt``, the layer's form with

.. math::  h = h_B(x), \quad L_g = \mathrm{slope} / dt < 0, \quad
           L_f = (c(0) - h_B(x)) / dt = (\phi(u_0) - u_0\,\mathrm{slope} - h_B(x)) / dt .

*Feasibility with ``u >= a_min`` at every state inside the set.* ``phi(u_0) = phi(a_min) = h_B(x_1)
>= h_B(x)`` by (P3), and ``c`` decreases, so at ``u = a_min`` the row's value is
``(c(a_min) - h_B(x)) / dt + gamma h_B(x) >= gamma h_B(x) >= 0`` whenever ``h_B(x) >= 0`` and
``gamma >= 0`` (no ``gamma dt <= 1`` needed for this). Since ``L_g < 0`` the row only bounds ``u``
from above, so the layer's exact relaxation ``delta = max(0, -(L_f + L_g a_min + gamma h))`` is 0
at every state of the set.

*The exact row at a given gain* (``braking_cav_row(..., gamma=g)``): the chord is conservative
where ``phi`` bends, i.e. where the minimising term switches from ``m = 0`` (slope ``-tau dt``) to
the stop (slope about ``-dt v' / b_e``): near equilibrium at high speed with a small margin. Given
the gain ``g`` the layer applies, ``{u : phi(u) >= (1 - g dt) h_B}`` is an interval
``[a_min, u_bar]`` (``phi`` non-increasing); ``u_bar`` is computed exactly (each term is linear in
``v'`` between the kinks ``v' = i b_e dt``), and the row becomes the line through
``(u_0, phi(u_0))`` and ``(u_bar, (1 - g dt) h_B)``. It lies below the secant of ``phi`` over
``[u_0, u_bar]``, hence below ``phi`` there, so the proofs below hold for every gain ``<= g``; it
admits exactly ``[a_min, u_bar]`` at ``g``. Measured on 20000 random states of the set (v in
[10, 20] m/s, |closing| < 3 m/s, margin < 3 m, g = 1) the chord's bound fell short of ``u_bar`` by
more than 0.5 m/s^2 in 16 % of them (up to 5.6); cost: about 13 times the chord's.

*Forward invariance.* Let ``h_B(x_k) >= 0``, ``a_l >= -b_l``, and ``u`` in ``[a_min, a_max]``
satisfy the row (a command above ``a_max`` is clipped to ``a_max``, where the row, non-increasing
in ``u``, also holds). If ``u >= u_0``: ``h_B(x_{k+1}) >= phi(u) >= c(u) >= (1 - gamma dt)
h_B(x_k)``. If ``u < u_0``: ``h_B(x_{k+1}) >= phi(u) = phi(a_min) >= h_B(x_k) >= (1 - gamma dt)
h_B(x_k)``. Either way ``h_B(x_{k+1}) >= 0`` and ``h(x_{k+1}) >= h_B(x_{k+1}) >= 0`` by (P1).
(Outside the set the row certifies nothing on ``[a_min, u_0)``, where ``c`` lies above ``phi``;
there the layer relaxes anyway.) Needs ``gamma dt <= 1``: for ``gamma dt > 1`` the row
admits ``h_B(x_{k+1}) < 0``; the layer must use ``min(gamma, 1 / dt)`` (:func:`cap_gamma`).

Assumptions of the proof (nothing else): ``0 <= gamma dt <= 1``; ``v, v_l >= 0`` (the
simulator's floor); the vehicle ahead brakes no harder than ``lead_brake``, i.e.
``v_l(k+1) >= max(0, v_l(k) - lead_brake dt)`` (automatic for an acceleration-driven vehicle
when ``lead_brake >= |a_min|``; a velocity-driven head, e.g. the training disturbance
``v* + w_t``, may violate it); the ego applies the row's ``u`` with the state measured exactly;
exact arithmetic (floating point leaves residuals of a few ulps, below the layer's
``relax_tol``).

*Cases.* ``v_l >= v`` with ``b_l = b_e``: the increments ``s_{m+1} - tau e_{m+1} - (s_m - tau e_m)
= dt (w_m - e_m) - tau (e_{m+1} - e_m)`` are ``>= 0``, so ``h_B = h`` (no extra gap, in particular
at the equilibrium ``v = v_l``). ``b_l > b_e`` (``lead_brake > |a_min|``): ``h_B < h`` even at
``v = v_l``: ``S_B`` is about ``max(tau v, v^2 / 2 (1/b_e - 1/b_l))`` (8.58 m at 15 m/s with
``b_l = 8``, ``b_e = 5``, against ``tau v = 4.5``). ``b_l < b_e``: ``h_B = h`` for mild
closing speeds as well. Vehicle ahead standing (``v_l = 0``, ``tau >= dt``): with
``m* = max(0, ceil((v - tau b_e) / (b_e dt)))``, ``h_B = s - dt (m* v - b_e dt m* (m* - 1) / 2)
- tau (v - m* b_e dt)`` (the discrete analogue of ``s - v^2 / (2 b_e) - tau^2 b_e / 2``).

3. How the HDV constraints combine
----------------------------------
The HDV candidates keep the paper's form ``h_suf,i = h_i - k sum_{j in S_i} h_j`` with the PAPER
``h_j`` of the CAVs ahead: (a) it keeps ``h_suf`` a linear form of the state, which the conformal
margin ``E_con = C |c_1|' 1 + C |c_1|' |g| 1`` and the tested Lie derivatives
(``L_g h_suf u = + tau k sum u_j``) rely on; (b) the reduced-order argument only needs ``h_j >= 0``
for the CAVs ahead (``h_suf,i >= 0`` and ``h_j >= 0`` give ``h_i >= k sum h_j >= 0``), and
``h_j >= h_B,j >= 0`` now holds at every step without relaxation; (c) at equilibrium with
``b_l = b_e`` the two barriers coincide, so nothing changes there. The HDV rows keep their slack;
only the CAV rows are hard, and the braking row is the one that is never infeasible inside the set.

4. The informed barrier (``"informed"``)
----------------------------------------
The braking barrier's continuation with the vehicle ahead braking at a per-element, per-step
``b_l = clip(-a_lo, 0, lead_brake)`` instead of ``lead_brake``, ``a_lo`` a lower bound on its
acceleration this step: ``a_hat - C`` (its prediction minus the conformal bound) for an HDV ahead
in the window, ``-inf`` (``b_l = lead_brake``) for the head, a CAV ahead or a vehicle out of
range (:meth:`safeplatoon.safety.layer.CBFLayer._lead_accel`)::

    h_I(x; b_l) = min_m (s_m - tau e_m),   w_m = max(0, v_l - m b_l dt)

(:func:`informed_h`, :func:`informed_cav_row`: the chord row of section 2 with this ``b_l``).
Horizon: once the ego has stopped (``m >= K_e = ceil(v / (b_e dt))``) every term is non-decreasing
(``s_{m+1} - s_m = dt w_m >= 0``), so ``m = 0..K_e`` suffice whatever ``b_l`` (0 included).

*Guaranteed* (the proofs of section 2 with ``b_l`` fixed): (I1) ``h_B <= h_I <= h`` (``w_m`` is
non-increasing in ``b_l``; the ``m = 0`` term); (I2) if ``h_I(x_k; b_l) >= 0`` the row holds at
``u = a_min`` (no relaxation); (I3) if the vehicle ahead accelerates by at least ``-b_l`` this
step, the row with ``0 <= gamma dt <= 1`` gives ``h_I(x_{k+1}; b_l) >= (1 - gamma dt) h_I(x_k;
b_l)``; (I4) with ``b_l = lead_brake`` the row is the braking row, bit for bit.
*Not guaranteed*: invariance across steps. ``b_l`` is re-read every step and ``h_I`` decreases
when it grows, so ``h_I(x_{k+1}; b_{l,k+1})`` may be negative even where (I3) holds; nor does the
conformal bound cover emergencies: the shipped predictor's HDV net sees ``(s, v, v_prev)`` only
and, behind a head braking at 5 m/s^2, predicts about -0.5 m/s^2 for HDV 1 while it brakes at
-4.9 (``a_hat - C`` about -0.5). Measured (stress brake, 1000 episodes, M5's policy): no safer
than the paper's barrier (README, "Lead-bounded CAV barriers").

5. The jerk-bounded barrier (``"jerk"``)
----------------------------------------
What is known of the vehicle ahead without a model: its last observed acceleration ``a_obs``
(``CAVView.a_last``, from the shared velocities: the step ``k-1 -> k``), and a bound ``j =
lead_jerk`` (m/s^3) on how fast its deceleration can grow. The continuation: the vehicle ahead
decelerates during step ``k + i`` at ``c_i = min(lead_brake, b_0 + j dt (i + 1))``, ``b_0 =
clip(-a_obs, 0, lead_brake)``, the ego at ``b_e`` as before::

    w_m = max(0, v_l - dt sum_{i<m} c_i),   h_J(x; b_0) = min_m (s_m - tau e_m)

(:func:`jerk_h`, :func:`jerk_cav_row`; ``a_obs = -inf`` for the head, a CAV ahead or a vehicle out
of range: ``b_0 = lead_brake``, the braking barrier's ``h_B``).

*Guaranteed.* (J1) ``h_B <= h_J <= h``. (J2) *Suffix*: one step on, with the vehicle ahead at
the continuation's worst case (``v_l' = w_1``, observed deceleration ``b_0' = c_0``), the
continuation of ``x_1`` is the suffix ``m >= 1`` of ``x``'s (its decelerations
``min(lead_brake, c_0 + j dt (i + 1)) = c_{i+1}``), so ``h_J(x_1) >= h_J(x)``. (J3)
*Monotonicity*: ``h_J`` is non-decreasing in ``v_l`` and non-increasing in ``b_0`` (``w_m`` is).
So if the vehicle ahead keeps to the bound this step (``a_l >= -c_0``: then ``v_l' >= w_1`` and
its next observed deceleration is ``<= c_0``), ``h_J(x_{k+1}; b_0') >= phi(u)``, ``phi`` built
with ``(w_1, c_0)``, and the chord argument of section 2 carries over verbatim (the ego's part of
every term is unchanged, so ``phi`` is concave and non-increasing in ``u``): the row holds at
``u = a_min`` inside the set (no relaxation) and, with ``0 <= gamma dt <= 1``, ``h_J(x_{k+1})
>= (1 - gamma dt) h_J(x_k)`` *across steps*, each step's ``h_J`` from that step's observation.
Unlike section 4, this is forward invariance, under the stated bound on the vehicle ahead.
*Not guaranteed*: a vehicle ahead whose deceleration grows faster than ``j`` (a step change: the
head, the scenario's braking HDV 1; and, for ``j`` below 4.5 m/s^3, the paper drivers' own
response to a head braking at 5 m/s^2); a noisy or delayed ``a_obs``; a CAV ahead (its command is
decided in parallel, so ``lead_brake`` is assumed for it). Measured behaviour there (no relaxed
step, no collision in 1000 brake episodes at the default ``j = 2``) is empirical, not a proof.

6. The jerk barrier on stale and noisy readings (``safety.v2v_aware``)
---------------------------------------------------------------------
Under V2V imperfections (:mod:`safeplatoon.loop.observation`) the layer's values are not the
state: the vehicle ahead's ``(v_l, a_obs)`` arrive ``a_l`` steps old (the delay, plus the steps
since its last received packet), and every reading carries sensor noise. Read as the truth (the
plain ``"jerk"`` barrier) the row is written for a state ``a_l`` steps in the past, and the ego's
own stale ``(s, v)`` close a delayed feedback loop. With ``v2v_aware`` (:func:`v2v_aware_inputs`)
the row is written for the worst current state consistent with what is known:

- the ego's own spacing and velocity from its own sensors, current (``Readings.own_s/own_v``: no
  V2V delay, never lost), ``s - z std_s`` and ``v`` (its own speed is exact);
- the vehicle ahead propagated from its stale sample with the continuation of section 5 over its
  age: ``v_l <- w_{a_l}`` (from ``v_hat_l - z v_sd_l``, the receiver's estimate of its velocity at
  the sample time and that estimate's std, :class:`~safeplatoon.loop.observation.Readings`),
  ``b_0 <- min(lead_brake, b_0 + j dt a_l)`` (its deceleration during the step ``k-1 -> k``
  along that continuation);
- the row of another CAV in the QP (its command is its own QP's; nothing of it is known fresher
  than its packet) on its stale values as in section 5, the velocities as estimated
  (``v_hat``), without margins: that CAV's own QP enforces its row from its exact readings, so
  here the row certifies nothing and a margin would only push the estimate out of the set
  (measured, 1000 mixed episodes, all three imperfections: relaxed steps 33 with the margins,
  2 without, the collision rate 0.127 both).

*Guaranteed* (no noise, ``z`` irrelevant; the vehicle ahead keeps to the jerk bound from its
sample on; the ego row): (V1) the true current state dominates the estimate (``s`` exact,
``v`` exact, ``v_l >= w_{a_l}``, its true deceleration ``<= c_{a_l - 1}``), so by (J3)
``h_J(true) >= h_J(estimate)``; (V2) *age zero* is section 5 bit for bit (``w_0 = v_l``,
``b_0 + 0 = b_0``); (V3) one step on, the same sample one step older gives exactly the
continuation's suffix (``w_{a+1}``, ``c_a``), and a newer sample of a vehicle that kept to the
bound gives no less (the continuation is monotone in its start), while the ego's new readings are
exact; so the chord argument of section 2 holds for the estimates: no relaxation inside the set
and ``h_J(est_{k+1}) >= (1 - gamma dt) h_J(est_k) >= 0``, hence ``h >= 0`` at the truth, *whatever
the delay and the losses*. *Not guaranteed*: sensor noise (a margin of ``z`` stds keeps each
estimate on the safe side of the truth with probability ``Phi(z)``, but two steps' estimates are
not ordered, so near the boundary a noisy estimate can leave the set and the row then relaxes;
the velocity estimate's fusion shrinks its std, and with it the step-to-step jitter, between
losses); the rows of other CAVs when their packets and their vehicle ahead's
are of different ages; a vehicle ahead above the jerk bound (as in section 5).

7. The jerk barrier with an escape headway (``safety.escape_tau``)
------------------------------------------------------------------
In scenario 2 an HDV accelerates into the CAV ahead of it; the CAV can only escape forwards, into
its own spacing, and the CAVs ahead of it make room the same way. Both stop at their barrier's
headway ``tau v`` (4.5 m at 15 m/s) while the reference uses the spacings down to a few metres.
With ``escape_tau = tau_e`` in ``(0, tau]`` the jerk row of a QP CAV is written at a
state-dependent headway ``tau_x`` in ``[tau_e, tau]``:

- ``tau_x = tau_e`` where the CAV is *threatened*: the vehicle directly behind it is an HDV in the
  window inside its own headway (``h_f = s_f - tau v_f < 0``, the paper's candidate of the
  follower), or a CAV behind it in the same QP is threatened (the CAVs ahead make room);
- elsewhere ``tau_x = tau`` inside the jerk set (the plain jerk row) and outside it
  ``tau_x = clip(tau_max(x), tau_e, tau)``, ``tau_max(x) = min_{m: e_m > 0}
  (s + D_m) / e_m`` the largest headway with ``h_J(x; tau) >= 0`` (``h_J(x; tau) = s + min_m
  (D_m - tau e_m)`` with ``D_m = s_m - s`` the continuation's spacing change, so ``h_J >= 0``
  iff ``s + D_m >= tau e_m`` for every ``m``): the headway returns to ``tau`` as fast as the state
  allows, never faster.

*Guaranteed* (the vehicle ahead within the jerk bound, as in section 5). (E1) ``h_J(x; tau)`` is
non-increasing in ``tau`` (``e_m >= 0``), so ``h_J(x; tau_e) >= 0`` implies ``h_J(x; tau_x) >= 0``
(threatened: ``tau_x = tau_e``; otherwise ``h_J(x; tau) >= 0`` when ``tau_max >= tau``, and
``h_J(x; tau_max) = 0`` by continuity when ``tau_e <= tau_max < tau``). (E2) The row at ``tau_x`` is
section 5's row for the fixed headway ``tau_x`` (any ``tau > 0``): it holds at ``u = a_min`` where
``h_J(x; tau_x) >= 0`` (no relaxation) and gives ``h_J(x_{k+1}; tau_x) >= (1 - gamma dt)
h_J(x_k; tau_x) >= 0``; by (E1) again ``h_J(x_{k+1}; tau_e) >= h_J(x_{k+1}; tau_x) >= 0``. So the set
``{h_J(.; tau_e) >= 0}`` is forward invariant, whatever the threat does from step to step, and
inside it the spacing stays >= ``tau_e v >= 0`` (J1). *Not guaranteed*: the headway ``tau`` itself
(the CAV trades it for the spacing behind it), and everything section 5 does not guarantee. At
``tau_e = tau`` the rows are section 5's (``tau_x = tau`` everywhere).

References: A. D. Ames, X. Xu, J. W. Grizzle, P. Tabuada, "Control Barrier Function Based Quadratic
Programs for Safety Critical Systems", IEEE TAC 62(8), 2017 (the adaptive-cruise-control barrier
with the braking distance, compatible with the input bound); A. Alan, T. G. Molnar, A. D. Ames,
G. Orosz, "On the Safety of Connected Cruise Control: Analysis and Synthesis with Control Barrier
Functions", 2023 (safety charts of car-following safety measures). Neither treats forward Euler
with the velocity floor or the cooperative mixed-platoon layer; the construction above does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import torch
from torch import Tensor

from .cbf import CAVRows as _CAVRows

BARRIERS = ("paper", "braking")
MAX_HORIZON = 100_000  # steps of the worst-case continuation; more means absurd velocities


class CAVRow(NamedTuple):
    """One CAV constraint row ``Lf + Lg u + gamma h >= 0`` (tensors of the inputs' shape)."""

    h: Tensor
    Lf: Tensor
    Lg: Tensor


class CAVRowFn(Protocol):
    def __call__(
        self, s: Tensor, v: Tensor, v_l: Tensor, *, tau: float, a_min: float, a_max: float,
        lead_brake: float, dt: float,
    ) -> CAVRow: ...


def _check(tau: float, a_min: float, a_max: float | None, lead_brake: float, dt: float) -> None:
    for name, val, ok, allowed in (
        ("tau", tau, tau > 0, "> 0"),
        ("a_min", a_min, a_min < 0, "< 0"),
        ("lead_brake", lead_brake, lead_brake > 0, "> 0"),
        ("dt", dt, dt > 0, "> 0"),
    ):
        if not (math.isfinite(val) and ok):
            raise ValueError(f"field '{name}': got {val!r}; allowed: finite {allowed}")
    if a_max is not None and not (math.isfinite(a_max) and a_max > 0):
        raise ValueError(f"field 'a_max': got {a_max!r}; allowed: finite > 0")


def _horizon(v_e: Tensor, v_l: Tensor, b_e: float, b_l: float, dt: float) -> int:
    """``K + 1`` with ``K`` the step by which both continuations have stopped (every term of the
    minimum is constant from ``K`` on); refuses negative or non-finite velocities."""
    if v_e.numel() == 0:
        return 1
    hi_e, hi_l, lo = torch.stack(
        [v_e.amax(), v_l.amax(), torch.minimum(v_e.amin(), v_l.amin())]
    ).tolist()
    if not (math.isfinite(hi_e) and math.isfinite(hi_l) and lo >= 0):
        raise ValueError("field 'v': velocities must be finite and >= 0 (the simulator's floor)")
    K = max(math.ceil(hi_e / (b_e * dt)), math.ceil(hi_l / (b_l * dt)), 0)
    if K + 1 > MAX_HORIZON:
        raise ValueError(f"field 'v': braking horizon {K + 1} steps exceeds {MAX_HORIZON}")
    return K + 1


def _offsets(v: Tensor, v_l: Tensor, *, tau: float, b_e: float, b_l: float, dt: float, M: int) -> Tensor:
    """``f_m = s_m - s - tau e_m`` for ``m = 0..M`` along the worst-case continuation, ``(..., M+1)``."""
    m = torch.arange(M + 1, dtype=v.dtype, device=v.device)
    w = (v_l[..., None] - m * (b_l * dt)).clamp_min(0.0)
    return _offsets_w(v, w, tau=tau, b_e=b_e, dt=dt)


def braking_spacing(
    v: Tensor, v_l: Tensor, *, tau: float, a_min: float, lead_brake: float, dt: float
) -> Tensor:
    """``S_B(v, v_l)``: the spacing the braking barrier needs, ``h_B = s - S_B`` (``S_B >= tau v``)."""
    _check(tau, a_min, None, lead_brake, dt)
    v, v_l = torch.broadcast_tensors(v, v_l)
    b_e = -a_min
    M = _horizon(v, v_l, b_e, lead_brake, dt)
    return -_offsets(v, v_l, tau=tau, b_e=b_e, b_l=lead_brake, dt=dt, M=M).amin(-1)


def braking_h(
    s: Tensor, v: Tensor, v_l: Tensor, *, tau: float, a_min: float, lead_brake: float, dt: float
) -> Tensor:
    """Braking barrier ``h_B = min_m (s_m - tau e_m)`` of the module docstring (section 2), for
    spacing ``s``, ego velocity ``v`` and velocity ``v_l`` of the vehicle ahead (any common
    leading shape; float64 or float32)."""
    s, v, v_l = torch.broadcast_tensors(s, v, v_l)
    return s - braking_spacing(v, v_l, tau=tau, a_min=a_min, lead_brake=lead_brake, dt=dt)


def braking_cav_row(
    s: Tensor, v: Tensor, v_l: Tensor, *, tau: float, a_min: float, a_max: float,
    lead_brake: float, dt: float, gamma: Tensor | None = None,
) -> CAVRow:
    """Row ``(h_B, Lf, Lg)`` of the braking barrier (module docstring, section 2), so that inside
    the set ``Lf + Lg u + gamma h >= 0`` implies ``h_B(x_{k+1}) >= (1 - gamma dt) h_B(x_k)``.
    ``Lg < 0``; ``Lf`` and ``Lg`` do not depend on ``s``.

    ``gamma=None``: the chord of ``phi(u) = h_B(x_{k+1})`` (the vehicle ahead braking at
    ``lead_brake``) through ``u_0 = max(a_min, -v / dt)`` and ``a_max``; valid for every gain in
    ``[0, 1/dt]``. ``gamma`` given (broadcastable to ``s``: the gain the layer will apply): the
    line through ``(u_0, phi(u_0))`` and ``(u_bar, (1 - gamma dt) h_B)``, ``u_bar`` the largest
    ``u`` with ``phi(u) >= (1 - gamma dt) h_B`` (exact: every term of ``phi`` is linear in ``v'``
    between the kinks ``v' = i |a_min| dt``), so the row admits exactly ``[a_min, u_bar]``; valid
    for every gain ``<= gamma`` (the line lies below the secant of ``phi`` over ``[u_0, u_bar]``).
    Where that line is undefined (``u_bar <= u_0``, ``phi(a_max)`` above the target, or a state
    outside the set) the chord is returned."""
    _check(tau, a_min, a_max, lead_brake, dt)
    s, v, v_l = torch.broadcast_tensors(s, v, v_l)
    b_e, b_l = -a_min, lead_brake
    v_hi = (v + dt * a_max).clamp_min(0.0)  # ego at a_max (s' uses the old velocities)
    w_1 = (v_l - b_l * dt).clamp_min(0.0)  # vehicle ahead at -lead_brake
    M = _horizon(v_hi, v_l, b_e, b_l, dt)  # v_hi >= v: covers x_k's continuation too
    f0 = _offsets(v, v_l, tau=tau, b_e=b_e, b_l=b_l, dt=dt, M=M)
    min_all = f0.amin(-1)
    h = s + min_all  # = braking_h(s, v, v_l), bit for bit
    # phi(a_min) - s = min over the suffix m >= 1 (P3) = phi(u_0) - s: on [a_min, u_0] the floor
    # stops the ego within the step; phi(u) - s from x' = (s', max(0, v + dt u), w_1)
    u_0 = (-v / dt).clamp_min(a_min)
    ds = dt * (v_l - v)

    def phi(u: Tensor) -> Tensor:  # phi(u) - s
        vu = (v + dt * u).clamp_min(0.0)
        return ds + _offsets(vu, w_1, tau=tau, b_e=b_e, b_l=b_l, dt=dt, M=M).amin(-1)

    phi_lo = f0[..., 1:].amin(-1)
    phi_hi = phi(torch.full_like(v, a_max))
    slope = (phi_hi - phi_lo) / (a_max - u_0)
    Lf = (phi_lo - u_0 * slope - min_all) / dt
    if gamma is None:
        return CAVRow(h, Lf, slope / dt)
    # exact bound at this gain: largest y = v' in [y_0, y_1] with f_m(y) >= T for every m, where
    # f_m(y) = phi - s - ds is piecewise linear in y with kinks at y = i b_e dt only; evaluated at
    # the ends and every kink between, it is interpolated exactly on the crossing segment.
    gamma = torch.as_tensor(gamma, dtype=v.dtype, device=v.device).expand_as(v)
    T = (1 - gamma * dt) * h - s - ds
    beta = b_e * dt
    y_0, y_1 = (v + dt * u_0).clamp_min(0.0), v_hi
    n_kinks = math.ceil((a_max - a_min) / b_e) + 1
    k = torch.arange(1, n_kinks + 1, dtype=v.dtype, device=v.device)
    kinks = (torch.floor(y_0 / beta)[..., None] + k) * beta
    y = torch.cat([y_0[..., None], torch.minimum(kinks, y_1[..., None]), y_1[..., None]], -1)  # (..., P)
    F = _offsets(y, w_1[..., None].expand_as(y), tau=tau, b_e=b_e, b_l=b_l, dt=dt, M=M)  # (..., P, M+1)
    F = F.transpose(-1, -2)  # (..., M+1, P), non-increasing along P
    good = F >= T[..., None, None]
    q = good.sum(-1, keepdim=True) - 1  # last good point per m (-1: none)
    P = y.shape[-1]
    q0 = q.clamp(0, P - 2)
    F_a, F_b = F.gather(-1, q0).squeeze(-1), F.gather(-1, q0 + 1).squeeze(-1)
    ye = y[..., None, :].expand_as(F)
    y_a, y_b = ye.gather(-1, q0).squeeze(-1), ye.gather(-1, q0 + 1).squeeze(-1)
    frac = ((F_a - T[..., None]) / (F_a - F_b).clamp_min(torch.finfo(v.dtype).tiny)).clamp(0.0, 1.0)
    y_m = torch.where(q.squeeze(-1) >= P - 1, y_1[..., None], y_a + frac * (y_b - y_a))
    y_m = torch.where(q.squeeze(-1) < 0, y_0[..., None], y_m)
    u_bar = (y_m.amin(-1) - v) / dt
    tgt = T + ds  # (1 - gamma dt) h - s
    use = (u_bar > u_0) & (phi_hi < tgt) & (h >= 0) & (tgt < phi_lo) & (good[..., 0].all(-1))
    sl_x = (tgt - phi_lo) / torch.where(use, u_bar - u_0, torch.ones_like(u_bar))
    slope_x = torch.where(use, sl_x, slope)
    Lf_x = torch.where(use, (phi_lo - u_0 * slope_x - min_all) / dt, Lf)
    return CAVRow(h, Lf_x, slope_x / dt)


def paper_cav_row(
    s: Tensor, v: Tensor, v_l: Tensor, *, tau: float, a_min: float, a_max: float,
    lead_brake: float, dt: float,
) -> CAVRow:
    """Row of the paper's barrier (Eq. cbf_CAV with the SPEC correction): ``h = s - tau v``,
    ``Lf = v_l - v``, ``Lg = -tau``. ``a_min``, ``a_max``, ``lead_brake`` and ``dt`` are accepted
    for the common interface and do not enter."""
    _check(tau, a_min, a_max, lead_brake, dt)
    s, v, v_l = torch.broadcast_tensors(s, v, v_l)
    return CAVRow(s - tau * v, v_l - v, torch.full_like(s, -tau))


@dataclass(frozen=True)
class BrakingBarrier:
    """The braking barrier as the layer's CAV barrier (:class:`~safeplatoon.safety.cbf.CAVBarrier`):
    ``(s_j, v_j, v_{j-1}) -> CAVRows(h_B, L_f, L_g)`` of :func:`braking_cav_row`'s chord row
    (``gamma=None``), valid for every gain in ``[0, 1 / dt]``. The row does not depend on the gain,
    so the layer's gradient with respect to ``gamma_cav`` is that of ``gamma_cav h_B``, as for the
    paper's barrier. ``gamma_max = 1 / dt``: the layer applies ``min(gamma_cav, gamma_max)``
    (:func:`cap_gamma`; the proof's assumption ``gamma dt <= 1``)."""

    tau: float
    a_min: float
    a_max: float
    lead_brake: float
    dt: float
    name: str = "braking"

    def __post_init__(self) -> None:
        _check(self.tau, self.a_min, self.a_max, self.lead_brake, self.dt)

    @property
    def gamma_max(self) -> float:
        return 1.0 / self.dt

    def __call__(self, s: Tensor, v: Tensor, v_prev: Tensor) -> _CAVRows:
        r = braking_cav_row(s, v, v_prev, tau=self.tau, a_min=self.a_min, a_max=self.a_max,
                            lead_brake=self.lead_brake, dt=self.dt)
        return _CAVRows(r.h, r.Lf, r.Lg)


def _lead_bound(lead_accel_lo: Tensor, lead_brake: float) -> Tensor:
    """``b_l = clip(-lead_accel_lo, 0, lead_brake)``: the deceleration of the vehicle ahead that
    the informed barrier's continuation assumes (module docstring, section 4); ``-inf`` (nothing
    known) gives ``lead_brake``. NaN is refused."""
    if bool(torch.isnan(lead_accel_lo).any()):
        raise ValueError("field 'lead_accel_lo': NaN; allowed: a number or -inf (nothing known)")
    return (-lead_accel_lo).clamp(0.0, lead_brake)


def _offsets_b(v: Tensor, v_l: Tensor, b_l: Tensor, *, tau: float, b_e: float, dt: float, M: int) -> Tensor:
    """:func:`_offsets` with a per-element deceleration ``b_l`` of the vehicle ahead (same shape
    as ``v``): the same operations, so with ``b_l = lead_brake`` everywhere the same numbers."""
    m = torch.arange(M + 1, dtype=v.dtype, device=v.device)
    w = (v_l[..., None] - m * (b_l[..., None] * dt)).clamp_min(0.0)
    return _offsets_w(v, w, tau=tau, b_e=b_e, dt=dt)


def _ego_horizon(v_e: Tensor, b_e: float, dt: float) -> int:
    """``K_e + 1``, ``K_e`` the step by which the ego's continuation has stopped: from there on
    every term of the minimum is non-decreasing (``s_{m+1} - s_m = dt w_m >= 0``, ``e_m = 0``),
    whatever the vehicle ahead does, so ``m = 0..K_e`` suffice (section 4)."""
    if v_e.numel() == 0:
        return 1
    hi, lo = torch.stack([v_e.amax(), v_e.amin()]).tolist()
    if not (math.isfinite(hi) and lo >= 0):
        raise ValueError("field 'v': velocities must be finite and >= 0 (the simulator's floor)")
    K = max(math.ceil(hi / (b_e * dt)), 0)
    if K + 1 > MAX_HORIZON:
        raise ValueError(f"field 'v': braking horizon {K + 1} steps exceeds {MAX_HORIZON}")
    return K + 1


def informed_h(
    s: Tensor, v: Tensor, v_l: Tensor, lead_accel_lo: Tensor, *, tau: float, a_min: float,
    lead_brake: float, dt: float,
) -> Tensor:
    """Informed barrier ``h_I = min_m (s_m - tau e_m)`` (module docstring, section 4): the braking
    barrier's continuation with the vehicle ahead braking at ``b_l = clip(-lead_accel_lo, 0,
    lead_brake)`` per element (``lead_accel_lo``: a lower bound on its acceleration this step,
    ``-inf`` where nothing is known). ``h_B <= h_I <= s - tau v``."""
    _check(tau, a_min, None, lead_brake, dt)
    s, v, v_l, lo = torch.broadcast_tensors(s, v, v_l, lead_accel_lo)
    _horizon(v, v_l, 1.0, 1.0, dt)  # the velocity checks
    b_l = _lead_bound(lo.to(v.dtype), lead_brake)
    M = _ego_horizon(v, -a_min, dt)
    return s + _offsets_b(v, v_l, b_l, tau=tau, b_e=-a_min, dt=dt, M=M).amin(-1)


def informed_cav_row(
    s: Tensor, v: Tensor, v_l: Tensor, lead_accel_lo: Tensor, *, tau: float, a_min: float,
    a_max: float, lead_brake: float, dt: float,
) -> CAVRow:
    """Row ``(h_I, Lf, Lg)`` of the informed barrier (module docstring, section 4): the chord row
    of :func:`braking_cav_row` (``gamma=None``) with the vehicle ahead's deceleration ``b_l`` of
    :func:`informed_h` per element. If the vehicle ahead accelerates by at least ``-b_l`` this
    step, ``Lf + Lg u + gamma h_I >= 0`` with ``u`` in ``[a_min, a_max]`` and ``0 <= gamma dt <= 1``
    implies ``h_I(x_{k+1}; b_l) >= (1 - gamma dt) h_I(x_k; b_l)``, and at every state with
    ``h_I >= 0`` the row holds at ``u = a_min``. Where ``b_l = lead_brake`` it is
    :func:`braking_cav_row`'s chord row."""
    _check(tau, a_min, a_max, lead_brake, dt)
    s, v, v_l, lo = torch.broadcast_tensors(s, v, v_l, lead_accel_lo)
    b_e = -a_min
    _horizon(v, v_l, 1.0, 1.0, dt)  # the velocity checks
    b_l = _lead_bound(lo.to(v.dtype), lead_brake)
    v_hi = (v + dt * a_max).clamp_min(0.0)
    w_1 = (v_l - b_l * dt).clamp_min(0.0)
    M = _ego_horizon(v_hi, b_e, dt)  # v_hi >= v: covers x_k's continuation too
    f0 = _offsets_b(v, v_l, b_l, tau=tau, b_e=b_e, dt=dt, M=M)
    min_all = f0.amin(-1)
    h = s + min_all
    u_0 = (-v / dt).clamp_min(a_min)
    ds = dt * (v_l - v)
    vu = (v + dt * a_max).clamp_min(0.0)
    phi_hi = ds + _offsets_b(vu, w_1, b_l, tau=tau, b_e=b_e, dt=dt, M=M).amin(-1)
    phi_lo = f0[..., 1:].amin(-1)
    slope = (phi_hi - phi_lo) / (a_max - u_0)
    Lf = (phi_lo - u_0 * slope - min_all) / dt
    return CAVRow(h, Lf, slope / dt)


@dataclass(frozen=True)
class InformedBarrier:
    """The informed barrier as the layer's CAV barrier: ``(s_j, v_j, v_{j-1}, lead_accel_lo) ->
    CAVRows`` of :func:`informed_cav_row`. ``lead_input = "prediction"``: the layer passes, per QP CAV, a
    lower bound on the acceleration of the vehicle ahead this step (:meth:`CBFLayer._lead_accel
    <safeplatoon.safety.layer.CBFLayer._lead_accel>`: ``a_hat - C`` of an HDV ahead in the
    window, ``-inf`` for the head, a CAV ahead or a vehicle out of range). ``gamma_max = 1 / dt``
    as for :class:`BrakingBarrier`."""

    tau: float
    a_min: float
    a_max: float
    lead_brake: float
    dt: float
    name: str = "informed"
    lead_input: str = "prediction"

    def __post_init__(self) -> None:
        _check(self.tau, self.a_min, self.a_max, self.lead_brake, self.dt)

    @property
    def gamma_max(self) -> float:
        return 1.0 / self.dt

    def __call__(self, s: Tensor, v: Tensor, v_prev: Tensor, lead_accel_lo: Tensor | None = None) -> _CAVRows:
        lo = torch.full_like(s, -math.inf) if lead_accel_lo is None else lead_accel_lo
        r = informed_cav_row(s, v, v_prev, lo, tau=self.tau, a_min=self.a_min, a_max=self.a_max,
                             lead_brake=self.lead_brake, dt=self.dt)
        return _CAVRows(r.h, r.Lf, r.Lg)


def _jerk_lead(v_l: Tensor, b_0: Tensor, *, lead_brake: float, lead_jerk: float, dt: float, M: int) -> Tensor:
    """``w_0..w_{M+1}`` ``(..., M+2)``: the vehicle ahead's velocities along the jerk-bounded
    continuation (section 5), its deceleration during step ``i`` (from ``k + i`` to ``k + i + 1``)
    ``c_i = min(lead_brake, b_0 + lead_jerk dt (i + 1))``, ``w_m = max(0, v_l - dt sum_{i<m} c_i)``
    (the floored recursion in closed form, every decrement being >= 0)."""
    i = torch.arange(1, M + 2, dtype=v_l.dtype, device=v_l.device)
    c = (b_0[..., None] + (lead_jerk * dt) * i).clamp_max(lead_brake) * dt
    drop = torch.cat([c.new_zeros((*c.shape[:-1], 1)), torch.cumsum(c, dim=-1)], dim=-1)
    return (v_l[..., None] - drop[..., : M + 2]).clamp_min(0.0)


def _gaps_w(v: Tensor, w: Tensor, *, b_e: float, dt: float) -> tuple[Tensor, Tensor]:
    """``(D_m, e_m)`` for ``m = 0..M``: the spacing change ``D_m = s_m - s`` along the
    continuation with the vehicle ahead's velocities ``w`` ``(..., M+1)`` given and the ego braking
    at ``b_e``, and the ego's velocities ``e_m``."""
    M = w.shape[-1] - 1
    m = torch.arange(M + 1, dtype=v.dtype, device=v.device)
    e = (v[..., None] - m * (b_e * dt)).clamp_min(0.0)
    gap = torch.cumsum(dt * (w[..., :-1] - e[..., :-1]), dim=-1)
    D = torch.cat([torch.zeros_like(gap[..., :1]), gap], dim=-1)
    return D, e


def _offsets_w(v: Tensor, w: Tensor, *, tau: float | Tensor, b_e: float, dt: float) -> Tensor:
    """``f_m = s_m - s - tau e_m`` for ``m = 0..M`` (:func:`_gaps_w`); ``tau`` a float or a tensor
    of ``v``'s shape (a headway per element, section 7)."""
    D, e = _gaps_w(v, w, b_e=b_e, dt=dt)
    return D - (tau[..., None] if isinstance(tau, Tensor) else tau) * e


def _check_jerk(lead_jerk: float) -> None:
    if not (math.isfinite(lead_jerk) and lead_jerk >= 0):
        raise ValueError(f"field 'lead_jerk': got {lead_jerk!r}; allowed: finite >= 0")


def jerk_h(
    s: Tensor, v: Tensor, v_l: Tensor, lead_accel: Tensor, *, tau: float, a_min: float,
    lead_brake: float, lead_jerk: float, dt: float,
) -> Tensor:
    """Jerk-bounded barrier ``h_J = min_m (s_m - tau e_m)`` (module docstring, section 5): the
    braking barrier's continuation with the vehicle ahead's deceleration growing from
    ``b_0 = clip(-lead_accel, 0, lead_brake)`` (``lead_accel``: its last observed acceleration,
    ``-inf`` where unknown) by at most ``lead_jerk`` (m/s^3) up to ``lead_brake``.
    ``h_B <= h_J <= s - tau v``."""
    _check(tau, a_min, None, lead_brake, dt)
    _check_jerk(lead_jerk)
    s, v, v_l, a = torch.broadcast_tensors(s, v, v_l, lead_accel)
    _horizon(v, v_l, 1.0, 1.0, dt)  # the velocity checks
    b_0 = _lead_bound(a.to(v.dtype), lead_brake)
    M = _ego_horizon(v, -a_min, dt)
    w = _jerk_lead(v_l, b_0, lead_brake=lead_brake, lead_jerk=lead_jerk, dt=dt, M=M)
    return s + _offsets_w(v, w[..., : M + 1], tau=tau, b_e=-a_min, dt=dt).amin(-1)


def jerk_cav_row(
    s: Tensor, v: Tensor, v_l: Tensor, lead_accel: Tensor, *, tau: float, a_min: float,
    a_max: float, lead_brake: float, lead_jerk: float, dt: float,
) -> CAVRow:
    """Row ``(h_J, Lf, Lg)`` of the jerk-bounded barrier (module docstring, section 5): the chord
    of ``phi(u) = h_J(x_{k+1})`` through ``u_0 = max(a_min, -v / dt)`` and ``a_max``, the vehicle
    ahead at its continuation's worst case (``v_l' = w_1``, observed deceleration
    ``min(lead_brake, b_0 + lead_jerk dt)`` at ``k + 1``). If the vehicle ahead keeps to that
    bound this step, ``Lf + Lg u + gamma h_J >= 0`` with ``u`` in ``[a_min, a_max]`` and
    ``0 <= gamma dt <= 1`` implies ``h_J(x_{k+1}) >= (1 - gamma dt) h_J(x_k)`` (the next step's
    ``h_J`` from the next observation), and at every state with ``h_J >= 0`` the row holds at
    ``u = a_min``."""
    _check(tau, a_min, a_max, lead_brake, dt)
    _check_jerk(lead_jerk)
    s, v, v_l, a = torch.broadcast_tensors(s, v, v_l, lead_accel)
    _horizon(v, v_l, 1.0, 1.0, dt)  # the velocity checks
    b_0 = _lead_bound(a.to(v.dtype), lead_brake)
    return _jerk_row(s, v, v_l, b_0, tau, a_min=a_min, a_max=a_max, lead_brake=lead_brake,
                     lead_jerk=lead_jerk, dt=dt)


def _jerk_row(s: Tensor, v: Tensor, v_l: Tensor, b_0: Tensor, tau: float | Tensor, *, a_min: float,
              a_max: float, lead_brake: float, lead_jerk: float, dt: float) -> CAVRow:
    """:func:`jerk_cav_row` from checked, broadcast inputs and ``b_0``; ``tau`` a float or a
    headway per element (section 7)."""
    b_e = -a_min
    v_hi = (v + dt * a_max).clamp_min(0.0)
    M = _ego_horizon(v_hi, b_e, dt)  # v_hi >= v: covers x_k's continuation too
    w = _jerk_lead(v_l, b_0, lead_brake=lead_brake, lead_jerk=lead_jerk, dt=dt, M=M)
    f0 = _offsets_w(v, w[..., : M + 1], tau=tau, b_e=b_e, dt=dt)
    min_all = f0.amin(-1)
    h = s + min_all
    u_0 = (-v / dt).clamp_min(a_min)
    ds = dt * (v_l - v)
    phi_hi = ds + _offsets_w(v_hi, w[..., 1:], tau=tau, b_e=b_e, dt=dt).amin(-1)  # the suffix lead
    phi_lo = f0[..., 1:].amin(-1)
    slope = (phi_hi - phi_lo) / (a_max - u_0)
    Lf = (phi_lo - u_0 * slope - min_all) / dt
    return CAVRow(h, Lf, slope / dt)


def _check_escape(escape_tau: float, tau: float) -> None:
    if not (math.isfinite(escape_tau) and 0 < escape_tau <= tau):
        raise ValueError(f"field 'safety.escape_tau': got {escape_tau!r}; allowed: 0 < escape_tau <= "
                         f"platoon.tau = {tau:g}")


def escape_headway(
    s: Tensor, v: Tensor, v_l: Tensor, lead_accel: Tensor, threat: Tensor, *, tau: float, tau_e: float,
    a_min: float, lead_brake: float, lead_jerk: float, dt: float,
) -> Tensor:
    """The headway ``tau_x`` of the escape row (module docstring, section 7): ``tau_e`` where
    ``threat``; elsewhere ``tau`` where ``h_J(x; tau) >= 0`` (so the row is the plain jerk row bit
    for bit), else ``clip(tau_max(x), tau_e, tau)`` with ``tau_max(x) = min_{m: e_m > 0}
    (s + D_m) / e_m`` the largest headway with ``h_J(x; tau_max) >= 0`` (``inf`` for a standing
    ego)."""
    _check(tau, a_min, None, lead_brake, dt)
    _check_jerk(lead_jerk)
    _check_escape(tau_e, tau)
    s, v, v_l, a, threat = torch.broadcast_tensors(s, v, v_l, lead_accel, threat)
    _horizon(v, v_l, 1.0, 1.0, dt)  # the velocity checks
    b_0 = _lead_bound(a.to(v.dtype), lead_brake)
    M = _ego_horizon(v, -a_min, dt)
    w = _jerk_lead(v_l, b_0, lead_brake=lead_brake, lead_jerk=lead_jerk, dt=dt, M=M)
    D, e = _gaps_w(v, w[..., : M + 1], b_e=-a_min, dt=dt)
    pos = e > 0
    ratio = torch.where(pos, (s[..., None] + D) / torch.where(pos, e, torch.ones_like(e)),
                        torch.full_like(e, math.inf))
    inside = s + (D - tau * e).amin(-1) >= 0  # h_J(x; tau) >= 0: tau itself, not its rounded ratio
    tau_x = torch.where(inside, torch.full_like(s, tau), ratio.amin(-1).clamp(tau_e, tau))
    return torch.where(threat, torch.full_like(tau_x, tau_e), tau_x)


def escape_cav_row(
    s: Tensor, v: Tensor, v_l: Tensor, lead_accel: Tensor, threat: Tensor, *, tau: float, tau_e: float,
    a_min: float, a_max: float, lead_brake: float, lead_jerk: float, dt: float,
) -> CAVRow:
    """Row ``(h_J, Lf, Lg)`` of the jerk barrier at the escape headway ``tau_x``
    (:func:`escape_headway`; module docstring, section 7): :func:`jerk_cav_row` with ``tau_x``
    per element. Where the vehicle ahead keeps to the jerk bound, ``h_J(.; tau_e) >= 0`` is forward
    invariant and the row holds at ``u = a_min`` inside it, whatever ``threat`` is at each step."""
    tau_x = escape_headway(s, v, v_l, lead_accel, threat, tau=tau, tau_e=tau_e, a_min=a_min,
                           lead_brake=lead_brake, lead_jerk=lead_jerk, dt=dt)
    _check(tau, a_min, a_max, lead_brake, dt)
    s, v, v_l, a = torch.broadcast_tensors(s, v, v_l, lead_accel)
    b_0 = _lead_bound(a.to(v.dtype), lead_brake)
    return _jerk_row(s, v, v_l, b_0, tau_x, a_min=a_min, a_max=a_max, lead_brake=lead_brake,
                     lead_jerk=lead_jerk, dt=dt)


@dataclass(frozen=True)
class JerkBarrier:
    """The jerk-bounded barrier as the layer's CAV barrier: ``(s_j, v_j, v_{j-1}, lead_accel) ->
    CAVRows`` of :func:`jerk_cav_row`. ``lead_input = "observed"``: the layer passes, per QP CAV,
    the last observed acceleration of the vehicle ahead where it is an HDV in the window, ``-inf``
    (``lead_brake`` from the start) for the head, a CAV ahead or a vehicle out of range
    (:meth:`CBFLayer._lead_accel <safeplatoon.safety.layer.CBFLayer._lead_accel>`).
    ``gamma_max = 1 / dt`` as for :class:`BrakingBarrier`."""

    tau: float
    a_min: float
    a_max: float
    lead_brake: float
    lead_jerk: float
    dt: float
    name: str = "jerk"
    lead_input: str = "observed"
    # section 6: the layer writes the row for the worst current state given the readings' ages and
    # noise (safety.v2v_aware) with a noise margin of noise_z stds (safety.v2v_noise_z)
    v2v_aware: bool = False
    noise_z: float = 3.0
    # section 7: None = the plain jerk rows; tau_e in (0, tau]: the escape headway (safety.escape_tau),
    # the layer passing each QP CAV's threat (CBFLayer._escape_threat)
    escape_tau: float | None = None

    def __post_init__(self) -> None:
        _check(self.tau, self.a_min, self.a_max, self.lead_brake, self.dt)
        _check_jerk(self.lead_jerk)
        if not (math.isfinite(self.noise_z) and self.noise_z >= 0):
            raise ValueError(f"field 'safety.v2v_noise_z': got {self.noise_z!r}; allowed: finite >= 0")
        if self.escape_tau is not None:
            _check_escape(self.escape_tau, self.tau)

    @property
    def gamma_max(self) -> float:
        return 1.0 / self.dt

    def __call__(self, s: Tensor, v: Tensor, v_prev: Tensor, lead_accel: Tensor | None = None,
                 threat: Tensor | None = None) -> _CAVRows:
        a = torch.full_like(s, -math.inf) if lead_accel is None else lead_accel
        if self.escape_tau is None:
            r = jerk_cav_row(s, v, v_prev, a, tau=self.tau, a_min=self.a_min, a_max=self.a_max,
                             lead_brake=self.lead_brake, lead_jerk=self.lead_jerk, dt=self.dt)
        else:
            th = torch.zeros_like(s, dtype=torch.bool) if threat is None else threat
            r = escape_cav_row(s, v, v_prev, a, th, tau=self.tau, tau_e=self.escape_tau, a_min=self.a_min,
                               a_max=self.a_max, lead_brake=self.lead_brake, lead_jerk=self.lead_jerk,
                               dt=self.dt)
        return _CAVRows(r.h, r.Lf, r.Lg)


def jerk_propagate(v_l: Tensor, b_0: Tensor, age: Tensor, *, lead_brake: float, lead_jerk: float,
                   dt: float) -> tuple[Tensor, Tensor]:
    """The vehicle ahead ``age`` steps along the jerk-bounded continuation (section 5) from its
    sample ``(v_l, b_0)``: ``(w_age, min(lead_brake, b_0 + lead_jerk dt age))``, its lowest
    velocity now and its highest deceleration during the last step (section 6). ``age`` (integer
    steps, ``>= 0``, the shape of ``v_l``); at ``age = 0`` ``(v_l, b_0)`` exactly."""
    _check_jerk(lead_jerk)
    if age.numel() and int(age.min()) < 0:
        raise ValueError("field 'age': must be >= 0 steps")
    A = int(age.max()) if age.numel() else 0
    # w_0..w_A of the continuation (its M = A - 1), each element at its own age
    w = _jerk_lead(v_l, b_0, lead_brake=lead_brake, lead_jerk=lead_jerk, dt=dt, M=A - 1)
    w = w.gather(-1, age.long()[..., None]).squeeze(-1)
    b = (b_0 + (lead_jerk * dt) * age.to(v_l.dtype)).clamp_max(lead_brake)
    return w, b


class AwareInputs(NamedTuple):
    """The jerk row's inputs for the worst current state (section 6)."""

    s: Tensor
    v: Tensor
    v_l: Tensor
    lead_accel: Tensor


def v2v_aware_inputs(
    s: Tensor, v: Tensor, v_l: Tensor, lead_accel: Tensor, age_l: Tensor, own_s: Tensor, own_v: Tensor,
    ego: Tensor, *, sd_v: Tensor | float, sd_l: Tensor | float, std_s: float, z: float, lead_brake: float,
    lead_jerk: float, dt: float,
) -> AwareInputs:
    """Section 6: ``(s, v, v_l, lead_accel)`` of :func:`jerk_cav_row` written for the worst current
    state consistent with the readings. ``s, v, v_l, lead_accel``: the observed values (stale;
    the velocities as estimated, :class:`~safeplatoon.loop.observation.Readings` ``v_hat``);
    ``age_l``: the age in steps of the vehicle ahead's ``(v_l, lead_accel)``; ``own_s, own_v``: the
    CAV's own current readings, used where ``ego`` (bool, broadcastable) is true (its velocity
    exact: no margin); ``sd_v, sd_l``: the stds of ``v`` and ``v_l``, ``std_s`` the spacing's
    sensor noise std, ``z`` the margin in stds, applied to the ego's row only (``sd_v`` is kept
    for the interface: another CAV's row takes the estimates as they are, section 6). Where
    ``ego`` the vehicle ahead is propagated
    over ``age_l`` (:func:`jerk_propagate`) and its acceleration comes back as ``-b`` (the bound
    the row reads); elsewhere its stale values are kept. With no noise, age 0 and own readings
    equal to the observed ones, the row is :func:`jerk_cav_row`'s bit for bit."""
    if not (math.isfinite(z) and z >= 0):
        raise ValueError(f"field 'safety.v2v_noise_z': got {z!r}; allowed: finite >= 0")
    s, v, v_l, lead_accel, age_l, own_s, own_v, ego = torch.broadcast_tensors(
        s, v, v_l, lead_accel, age_l, own_s, own_v, ego)
    b_0 = _lead_bound(lead_accel.to(v.dtype), lead_brake)
    s_e = torch.where(ego, own_s, s)
    if std_s > 0:
        s_e = torch.where(ego, s_e - z * std_s, s_e)
    v_e = torch.where(ego, own_v, v)
    v_l = torch.where(ego, (v_l - z * torch.as_tensor(sd_l, dtype=v.dtype)).clamp_min(0.0), v_l)
    age = torch.where(ego, age_l, torch.zeros_like(age_l)).round().long()
    w, b = jerk_propagate(v_l, b_0, age, lead_brake=lead_brake, lead_jerk=lead_jerk, dt=dt)
    # b_0 is in [0, lead_brake]: -b reads back as b through _lead_bound, bit for bit
    return AwareInputs(s_e, v_e, w, torch.where(ego, -b, lead_accel.to(v.dtype)))


CAV_ROWS: dict[str, CAVRowFn] = {"paper": paper_cav_row, "braking": braking_cav_row}


def cav_row_fn(barrier: str) -> CAVRowFn:
    """The row function of ``safety.cav_barrier`` (``"paper"`` or ``"braking"``)."""
    if barrier not in CAV_ROWS:
        raise ValueError(f"field 'safety.cav_barrier': got {barrier!r}; allowed: {', '.join(BARRIERS)}")
    return CAV_ROWS[barrier]


def cap_gamma(gamma: Tensor, dt: float) -> Tensor:
    """``min(gamma, 1 / dt)``: the one-step condition ``h(x') >= (1 - gamma dt) h(x)`` keeps the set
    invariant only for ``gamma dt <= 1`` (module docstring, section 2)."""
    return gamma.clamp_max(1.0 / dt)
