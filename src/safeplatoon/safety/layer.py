r"""Cooperative CBF safety layer (paper Sec. III-B, III-D; SPEC.md section 6), batched.

The maths -- ``h = s - tau v``, ``h_suf``, the Lie derivatives, the row right-hand sides, the
exact relaxation and ``E_con`` -- is written once, in :mod:`.cbf` (formulas and paper equations
there); this module selects the window slots, assembles the QPs and solves them.

QP of CAV ``j_k`` (paper Eq. control optimization), over
``w = (u_safe of every CAV in range, sigma_i of every HDV behind j_k in range[, delta_j])``::

    min  sum_j u_safe_j^2 + sum_i b sigma_i^2 [+ sum_j relax_weight delta_j^2]
    s.t. a_min <= u_hat_j + u_safe_j <= a_max                                       (every CAV j)
         L_f h_j + L_g h_j (u_hat_j + u_safe_j) + gamma_cav_j h_j + delta_j >= 0    (every CAV j)
         L_f h_suf,i + s tau sum_{j in S_i} k_i (u_hat_j + u_safe_j) + gamma_hdv_i h_suf,i
             + sigma_i >= E_con,i                                                   (every HDV i)

with ``u_hat`` = ``u_nom`` for the ego and ``pred.a_hat`` for the other CAVs; the ego applies
``u_nom + u_safe_ego``. The CAV rows ``(h_j, L_f h_j, L_g h_j)`` come from the layer's CAV barrier
(:class:`.cbf.CAVBarrier`, chosen by ``safety.cav_barrier`` from :data:`CAV_BARRIERS`; the paper's
``h_j = s_j - tau v_j``, ``L_f h_j = v_{j-1} - v_j``, ``L_g h_j = -tau`` by default, with the SPEC
correction ``gamma (s_j - tau v_j)``); the HDV rows keep the paper's ``h_suf``. A barrier with a
constant ``L_g h_j = -tau`` shares one ``G`` across QPs; any other ``L_g h_j < 0`` sets the CAV rows
of ``G`` per QP. ``delta_j`` relaxes a CAV constraint that the actuator bounds make infeasible (see
``SafetyConfig.relaxation``): with ``"exact"`` it is the closed form
``delta_j = max(0, -(L_f h_j + L_g h_j a_min + gamma_j h_j))`` (:func:`.cbf.full_braking`; a CAV
constraint involves only its own ``u_safe_j`` and box, and HDV constraints always have their slack,
so this is exactly the smallest relaxation that makes the QP feasible); with ``"penalty"`` it is a
QP variable.

The layer is a pure function of ``(u_nom, view tensors, prediction, e_con)`` and its gains, so a
learner can re-run it on stored batches. Of the ``B x m`` QPs, those with a negative right-hand
side go to one :func:`solve_qp` call; ``w = 0`` solves the others (``p = 0``), which is what the
solver would return for them. Two paths give the same numbers, to the last bit: tensor
operations (any dtype / device, differentiable in every input), and, for float64 CPU calls that
want gradients w.r.t. ``u_nom`` and the gains at most (rollouts, evaluation, PPO updates), numba
kernels (:mod:`.fused`) for the input checks and every state-only term, with the differentiable
terms (if gradients are wanted) built from those by the tensor path's own operations. Both
evaluate the functions of :mod:`.cbf` (numba compiles the same function objects), which is why
they agree.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from ..config import ConfigError, PlatoonConfig
from ..loop.prediction import Prediction
from ..loop.view import KIND_HDV, CAVView, Layout
from ..qp import STATUS_OPTIMAL, solve_qp
from . import cbf, fused
from .barriers import BrakingBarrier, InformedBarrier, JerkBarrier, v2v_aware_inputs
from .cbf import CAVBarrier, CAVRows, PaperBarrier, e_con
from .config import SafetyConfig
from .structure import QPStructure, build_structure, linear_form

__all__ = ["CAV_BARRIERS", "CBFLayer", "CBFTerms", "SafetyOutput", "cav_barrier", "e_con"]

BarrierFactory = Callable[[PlatoonConfig, SafetyConfig], CAVBarrier]

CAV_BARRIERS: dict[str, BarrierFactory] = {
    "paper": lambda platoon, safety: PaperBarrier(float(platoon.tau)),
    "braking": lambda platoon, safety: BrakingBarrier(
        float(platoon.tau), float(platoon.a_min), float(platoon.a_max),
        safety.lead_brake_for(platoon.a_min), float(platoon.dt),
    ),
    "jerk": lambda platoon, safety: JerkBarrier(
        float(platoon.tau), float(platoon.a_min), float(platoon.a_max),
        safety.lead_brake_for(platoon.a_min), float(safety.lead_jerk), float(platoon.dt),
        v2v_aware=bool(getattr(safety, "v2v_aware", False)),
        noise_z=float(getattr(safety, "v2v_noise_z", 3.0)),
        escape_tau=_escape_tau(platoon, safety),
    ),
    "informed": lambda platoon, safety: InformedBarrier(
        float(platoon.tau), float(platoon.a_min), float(platoon.a_max),
        safety.lead_brake_for(platoon.a_min), float(platoon.dt),
    ),
}
"""CAV barriers by ``safety.cav_barrier`` name: ``factory(platoon, safety) -> CAVBarrier``. A new
barrier is one entry: a callable ``(s_j, v_j, v_{j-1}) -> CAVRows(h_j, L_f h_j, L_g h_j)`` with
``L_g h_j < 0`` (a float or a tensor); the QP assembly, the exact relaxation and both paths take
its rows whatever they are (tests/test_safety_cbf.py). A barrier with a ``gamma_max``
attribute gets its CAV rows' gains capped there (:meth:`CBFLayer._gamma_cav_rows`).

``"braking"``: :class:`~.barriers.BrakingBarrier` with ``lead_brake`` = ``safety.lead_brake``
(default ``|platoon.a_min|``), its chord row (valid for every gain in ``[0, 1 / dt]``, the gains
capped at ``1 / dt``); the fused path takes its rows as given rows (:func:`.fused.cav_terms_given`).
Chord rather than the exact row at the applied gain: the exact row depends on the gain (a second
gradient path through ``u_bar(gamma)``, and it is only valid for gains up to the one it was built
for, while PPO moves them), and on rollouts the difference is small (``experiments/braking_row.py
--sc2-grid``, the shipped M5-braking with each row: scenario 1 time headway 0.613 s chord vs 0.579 s
exact, AAVE 0.504 vs 0.502 m/s; sine AAVE 2.294 vs 2.303; training disturbance identical; no relaxed
step with either; scenario-2 region grid 342 vs 352 safe cells of 625, the paper-barrier M5 430, so
the exact row wins back 10 of the 88 cells the braking barrier costs there; the exact row's rollouts
took 0.85-3.1x the chord's wall time). With the chord the gains
enter the rows as ``gamma_j h_B,j`` only, exactly as for the paper's barrier
(tests/test_safety_barriers.py: gradient vs finite differences).

``"informed"``: :class:`~.barriers.InformedBarrier`, the braking barrier's chord row with the
deceleration of the vehicle ahead bounded per QP CAV and step by what the layer knows of it
(:meth:`CBFLayer._lead_accel`): an HDV ahead in the window brakes no harder than its predicted
acceleration minus the conformal bound (``a_hat - C``), anything else (the head, a CAV ahead, a
vehicle out of range) at ``lead_brake``.

With ``safety.escape_tau`` (default ``None``: off) the jerk rows are written at a
state-dependent headway in ``[escape_tau, tau]`` (barriers.py section 7; the threat per QP CAV
from :meth:`CBFLayer._escape_threat`).

``"jerk"``: :class:`~.barriers.JerkBarrier`, the same with the deceleration of an HDV ahead in
the window growing from its last observed value (``CAVView.a_last``) by at most
``safety.lead_jerk`` (m/s^3); forward invariant while the vehicle ahead keeps to that bound.
With ``safety.v2v_aware`` and a view that carries the V2V filter's readings, the QP's own CAV row
is written for the worst current state given their ages (:func:`~.barriers.v2v_aware_inputs`,
barriers.py section 6) and every other term reads the layer's estimate of the current state
(:meth:`CBFLayer._current_view`)."""


def _escape_tau(platoon: PlatoonConfig, safety: SafetyConfig) -> float | None:
    """``safety.escape_tau`` (``None``: off), refused unless ``0 < escape_tau <= platoon.tau``."""
    tau_e = getattr(safety, "escape_tau", None)
    if tau_e is None:
        return None
    if not (math.isfinite(float(tau_e)) and 0 < float(tau_e) <= float(platoon.tau)):
        raise ConfigError(f"field 'safety.escape_tau': got {tau_e!r}; allowed: null or 0 < escape_tau <= "
                          f"platoon.tau = {float(platoon.tau):g}")
    return float(tau_e)


def cav_barrier(platoon: PlatoonConfig, safety: SafetyConfig) -> CAVBarrier:
    """The CAV barrier that ``safety.cav_barrier`` names (``"paper"`` where the field is absent)."""
    name = getattr(safety, "cav_barrier", "paper")
    if name not in CAV_BARRIERS:
        raise ValueError(f"field 'safety.cav_barrier': {name!r}; allowed: {', '.join(CAV_BARRIERS)}")
    return CAV_BARRIERS[name](platoon, safety)


def _inv_softplus(x: float) -> float:
    return x + math.log(-math.expm1(-x))  # log(exp(x) - 1), stable


@dataclass
class CBFTerms:
    """Values entering the QP constraints, per CAV QP (padded entries are 0).

    ``h (B, m, NC)`` and ``dh (B, m, NC)`` = ``L_f h_j + L_g h_j u_hat_j`` of each QP CAV (its CAV
    barrier's); ``h_suf (B, m, NH)`` and ``dh_suf (B, m, NH)`` = ``L_f h_suf + L_g h_suf u_hat`` of
    each QP HDV; ``u_hat (B, m, NC)`` the acceleration assumed for each QP CAV (the ego's =
    ``u_nom``); ``lg`` = ``L_g h_j`` of the CAV rows (a float, or ``(B, m, NC)``).
    """

    h: Tensor
    dh: Tensor
    h_suf: Tensor
    dh_suf: Tensor
    u_hat: Tensor
    lg: Tensor | float


@dataclass
class SafetyOutput:
    """Result of :meth:`CBFLayer.forward`, every field ``(B, m)`` (column = CAV number).

    ``u = u_nom + u_safe`` (ego components, differentiable), ``relaxed``: a CAV constraint of the
    QP needed a relaxation above ``relax_tol``; ``delta``: the largest relaxation; ``slack``: the
    largest HDV slack ``sigma_i`` of the QP (0 if it has no HDV); ``qp_status``: solver status
    (``safeplatoon.qp.STATUS_*``). ``w (B, m, nz)`` is the full QP solution (for diagnostics).
    """

    u: Tensor
    u_safe: Tensor
    relaxed: Tensor
    delta: Tensor
    slack: Tensor
    qp_status: Tensor
    w: Tensor

    @property
    def qp_failures(self) -> Tensor:
        """``(B, m)`` bool: the QP was not solved to optimality."""
        return self.qp_status != STATUS_OPTIMAL


class CBFLayer(nn.Module):
    """Safety layer for any layout and communication range (``mode`` noncoop / coop / coop-cp).

    Trainable gains (paper ``theta_CBF``): ``gamma_cav`` per CAV (``m``) and ``gamma_hdv`` per HDV
    vehicle (``n - m``, order of :attr:`hdv_vehicles`), both ``softplus`` of raw parameters,
    initialised to ``gamma_cav_init`` / ``gamma_hdv_init``.
    """

    def __init__(
        self,
        platoon: PlatoonConfig,
        safety: SafetyConfig,
        layout: Layout | None = None,
        *,
        debug: bool = False,
        dtype: torch.dtype = torch.float64,
        barrier: CAVBarrier | None = None,
    ) -> None:
        super().__init__()
        if not safety.enabled:
            raise ValueError("CBFLayer: safety.mode is 'none'; no layer to build")
        self.layout = layout if layout is not None else Layout.from_config(platoon)
        self.cfg = safety
        self.mode = safety.mode
        self.tau = float(platoon.tau)
        self.a_min, self.a_max = float(platoon.a_min), float(platoon.a_max)
        self.debug = debug
        self.dtype = dtype
        # the CAV rows' barrier (default: the one safety.cav_barrier names); the paper's is
        # evaluated inside the fused kernels, any other one by its own tensor code
        self.barrier: CAVBarrier = barrier if barrier is not None else cav_barrier(platoon, safety)
        self._paper_rows = isinstance(self.barrier, PaperBarrier) and self.barrier.tau == self.tau
        st = build_structure(
            self.layout, safety.mode, tau=self.tau, k=safety.k, k_rule=safety.k_rule,
            k_cap=safety.k_cap, slack_weight=safety.slack_weight, relax_weight=safety.relax_weight,
            penalty=safety.relaxation == "penalty", printed_sign=safety.printed_sign,
        )
        self.structure: QPStructure = st
        self.hdv_vehicles = st.hdv_vehicles
        self.lg_gain = cbf.lg_suf_gain(self.tau, safety.printed_sign)  # L_g h_suf u = lg_gain sum k u
        c1, g = linear_form(st, self.tau)
        m, n_h, W = self.layout.m, len(self.hdv_vehicles), self.layout.W
        # Constants of every call, built once (the hot path only indexes them):
        # - _pick: flat positions, in the (B, m * (4W + 2)) input table of :meth:`_table`
        #   (row of CAV k: [h | lf | lf - tau a_hat | a_hat] per slot, then u_nom, sqrt(bound)), of
        #   [h, lf, a_hat at the QP's CAV slots | h, lf - tau a_hat at its HDV slots], k by k;
        # - _ego_flat: position of u_safe_ego in the (B, m * nz) solution;
        # - _row_ok: rows of real (not padded) constraints, (m, nc);
        # - _econ_coef: |c1|'1 + |c1|'|g|1 of :func:`.cbf.e_con` (its C-independent factor);
        # - Q and G are passed to the solver as one shared (nz, nz) / (nc, nz) matrix when every
        #   CAV's QP has the same (layout-only) Q / G, else gathered per QP solved.
        row = 4 * W + 2
        cs, hs = st.cav_slot, st.hdv_slot
        pick = torch.cat([cs, W + cs, 3 * W + cs, hs, 2 * W + hs], dim=1)
        econ_coef = cbf.e_con_coef(c1, g)  # (m, NH)
        self._shared_q = bool((st.Q == st.Q[:1]).all())
        self._shared_g = bool((st.G == st.G[:1]).all())
        for name, t in (
            ("_cav_slot", st.cav_slot), ("_cav_ok", st.cav_ok), ("_cav_id", st.cav_id),
            ("_cav_is_ego", st.cav_is_ego), ("_ego_pos", st.ego_pos), ("_hdv_slot", st.hdv_slot),
            ("_hdv_ok", st.hdv_ok), ("_hdv_id", st.hdv_id), ("_K", st.K.to(dtype)),
            ("_G", st.G.to(dtype)), ("_Q", st.Q.to(dtype)), ("_c1", c1.to(dtype)), ("_g", g.to(dtype)),
            ("_cav_okf", st.cav_ok.to(dtype)), ("_hdv_okf", st.hdv_ok.to(dtype)),
            ("_row_ok", torch.cat([st.cav_ok, st.cav_ok, st.cav_ok, st.hdv_ok], dim=1)),
            ("_pick", (torch.arange(m)[:, None] * row + pick).reshape(-1)),
            ("_ego_flat", torch.arange(m) * st.nz + st.ego_pos),
            ("_econ_coef", econ_coef.to(dtype)),
        ):
            self.register_buffer(name, t, persistent=False)
        # the same constants as numpy arrays, for the fused kernels of :mod:`.fused`
        self._np: dict[str, np.ndarray] = {
            "cav_slot": st.cav_slot.numpy().copy(), "cav_is_ego": st.cav_is_ego.numpy().copy(),
            "hdv_slot": st.hdv_slot.numpy().copy(), "ego_pos": st.ego_pos.numpy().copy(),
            "hdv_okf": st.hdv_ok.to(torch.float64).numpy().copy(),
            "cav_okf": st.cav_ok.to(torch.float64).numpy().copy(),
            "Q": st.Q.to(torch.float64).numpy().copy(), "G": st.G.to(torch.float64).numpy().copy(),
        }
        self.gamma_cav_raw = nn.Parameter(
            torch.full((m,), _inv_softplus(safety.gamma_cav_init), dtype=dtype)
        )
        self.gamma_hdv_raw = nn.Parameter(
            torch.full((n_h,), _inv_softplus(safety.gamma_hdv_init), dtype=dtype)
        )

    # ------------------------------------------------------------------ gains
    @property
    def gamma_cav(self) -> Tensor:
        """``(m,)`` positive CAV gains ``gamma_{j,CAV}``."""
        return nn.functional.softplus(self.gamma_cav_raw)

    @property
    def gamma_hdv(self) -> Tensor:
        """``(n - m,)`` positive HDV gains ``gamma_{i,HDV}`` (order of :attr:`hdv_vehicles`)."""
        return nn.functional.softplus(self.gamma_hdv_raw)

    def _gamma_cav_rows(self) -> Tensor:
        """``(m, NC)`` gain of each QP's CAV rows: ``gamma_cav`` of the CAV, capped at the barrier's
        ``gamma_max`` where it has one (the braking barrier: ``1 / dt``, :func:`.barriers.cap_gamma`;
        its invariance proof needs ``gamma dt <= 1``). The paper's barrier has none: its rows take
        ``gamma_cav`` unchanged (no operation added, so its numbers are bit for bit the same)."""
        g = self.gamma_cav[self._cav_id]
        g_max = getattr(self.barrier, "gamma_max", None)
        return g if g_max is None else g.clamp_max(float(g_max))

    def linear_form(self) -> tuple[Tensor, Tensor]:
        """``(c1 (m, NH, 2n), g (2n, m))`` of every HDV constraint, for the conformal margin."""
        return self._c1, self._g

    # ------------------------------------------------------------------ checks
    def _check_shapes(self, u_nom: Tensor, view: CAVView, pred: Prediction) -> None:
        lay, mine = view.layout, self.layout
        if lay is not mine and (lay.n, lay.cavs, lay.ahead, lay.behind) != (
            mine.n, mine.cavs, mine.ahead, mine.behind
        ):
            raise ValueError(
                f"CBFLayer: view layout (n={lay.n}, cavs={list(lay.cavs)}, range -{lay.ahead}.."
                f"+{lay.behind}) differs from the layer's (n={mine.n}, cavs={list(mine.cavs)}, "
                f"range -{mine.ahead}..+{mine.behind})"
            )
        shape = view.s.shape
        B, m, W = shape
        if view.v.shape != shape or view.v_prev.shape != shape:
            raise ValueError(
                f"CBFLayer: view.v {tuple(view.v.shape)} and view.v_prev {tuple(view.v_prev.shape)} "
                f"must have the shape of view.s ({B}, {m}, {W})"
            )
        if u_nom.shape != (B, m):
            raise ValueError(f"CBFLayer: u_nom has shape {tuple(u_nom.shape)}, expected ({B}, {m})")
        if pred.a_hat.shape != shape or pred.bound.shape != (B, m):
            raise ValueError(
                f"CBFLayer: prediction shapes a_hat {tuple(pred.a_hat.shape)}, bound "
                f"{tuple(pred.bound.shape)}; expected ({B}, {m}, {W}) and ({B}, {m})"
            )

    def _check_values(
        self, u_nom: Tensor, view: CAVView, pred: Prediction, e_con: Tensor | None
    ) -> None:
        """The precise value checks, in order; run only when the fused check of :meth:`forward`
        saw a non-finite sum (a NaN / inf / negative bound, or an overflow: then this passes)."""
        for name, t in (
            ("u_nom", u_nom), ("view.s", view.s), ("view.v", view.v), ("view.v_prev", view.v_prev),
            ("pred.a_hat", pred.a_hat), ("pred.bound", pred.bound),
        ):
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"CBFLayer: {name} contains NaN or inf")
        if bool((pred.bound < 0).any()):
            raise ValueError("CBFLayer: pred.bound must be >= 0")
        if e_con is not None and not bool(torch.isfinite(e_con).all()):
            B, m, _ = view.s.shape
            raise ValueError(f"CBFLayer: e_con must be finite with shape ({B}, {m}, {self.structure.NH})")

    # ------------------------------------------------------------------ terms
    def _table(self, u_nom: Tensor, view: CAVView, pred: Prediction) -> Tensor:
        """``(B, m, 4W + 2)``: per window slot ``h`` (:func:`.cbf.h`), ``lf`` (:func:`.cbf.lf_h`),
        the HDV ``L_f h`` (:func:`.cbf.lf_hdv`), ``a_hat``; then ``u_nom`` and ``sqrt(bound)``
        (detached).

        Every input element enters it through operations that keep NaN / inf (and a negative
        bound becomes NaN), so its sum is finite exactly when all inputs are valid (barring an
        overflow): the fused value check of :meth:`forward`. The terms are elementwise, so
        computing them before the slot selection gives the same numbers as after it.
        """
        dt = self.dtype
        tau = self.tau
        s, v, vp = view.s.to(dt), view.v.to(dt), view.v_prev.to(dt)
        a_hat = pred.a_hat.to(dt)
        lf = cbf.lf_h(vp, v)
        return torch.cat(
            [cbf.h(s, v, tau), lf, cbf.lf_hdv(lf, a_hat, tau), a_hat, u_nom.detach().to(dt)[..., None],
             pred.bound.detach().to(dt).sqrt()[..., None]],
            dim=2,
        )

    def _barrier_rows(
        self, u_nom: Tensor, view: CAVView, pred: Prediction, e_con: Tensor | None
    ) -> CAVRows | None:
        """The CAV rows ``(h_j, L_f h_j, L_g h_j)`` of a barrier other than the paper's, at the
        QPs' CAV slots ``(B, m, NC)`` (``h`` and ``L_f h`` 0 where padded); ``None`` for the
        paper's, whose rows are the paper's ``h_j`` and ``L_f h_j`` that the HDV rows need anyway.

        A non-finite row (for valid inputs) or an ``L_g h_j >= 0`` of a real CAV is refused: the
        QP would be meaningless and the exact relaxation assumes ``L_g h_j < 0``."""
        if self._paper_rows:
            return None
        dt = self.dtype
        B, m, _ = view.s.shape
        idx = self._cav_slot.expand(B, m, self.structure.NC)
        s, v, vp = (t.to(dt).gather(2, idx) for t in (view.s, view.v, view.v_prev))
        lead_input = getattr(self.barrier, "lead_input", None)
        if lead_input is not None:
            a_l = self._lead_accel(view, pred, lead_input)
            if getattr(self.barrier, "v2v_aware", False) and view.readings is not None:
                s, v, vp, a_l = self._aware_inputs(view, idx, s, v, vp, a_l)
            if getattr(self.barrier, "escape_tau", None) is not None:
                r = self.barrier(s, v, vp, a_l, self._escape_threat(view))  # type: ignore[call-arg]
            else:
                r = self.barrier(s, v, vp, a_l)  # type: ignore[call-arg]
        else:
            r = self.barrier(s, v, vp)
        ok = self._cav_okf
        lg = float(r.lg) if isinstance(r.lg, float | int) else r.lg.to(dt).expand(B, m, self.structure.NC)
        rows = CAVRows(r.h.to(dt) * ok, r.lf.to(dt) * ok, lg)
        lg_t = torch.as_tensor(lg, dtype=dt)
        total = rows.h.detach().sum() + rows.lf.detach().sum() + (lg_t.detach() * ok).sum()
        name = getattr(self.barrier, "name", type(self.barrier).__name__)
        if not math.isfinite(float(total)):
            self._check_values(u_nom, view, pred, e_con)  # a bad input is reported as such
            raise ValueError(f"CBFLayer: CAV barrier {name!r} gave NaN or inf rows")
        if bool(((lg_t.detach() >= 0) & self._cav_ok).any()):
            raise ValueError(f"CBFLayer: CAV barrier {name!r} gave L_g h_j >= 0; it must be < 0")
        return rows

    def _escape_threat(self, view: CAVView) -> Tensor:
        """``(B, m, NC)`` bool, ``safety.escape_tau`` (barriers.py section 7): a QP CAV is
        threatened where the vehicle directly behind it is an HDV in the window inside its own
        headway (``s_f - tau v_f < 0``), or where a CAV behind it in the same QP is (the CAVs ahead
        make room; the QP's CAVs are in window order, the front first)."""
        B, m, _ = view.s.shape
        NC = self.structure.NC
        lay = self.layout
        fol = (self._cav_slot + 1).clamp_max(lay.W - 1)  # (m, NC) window slot of the follower
        rows = torch.arange(m)[:, None].expand_as(fol)
        known = (self._cav_ok & (self._cav_slot + 1 < lay.W) & lay.mask[rows, fol]
                 & (lay.kind[rows, fol] == KIND_HDV))
        idx = fol.expand(B, m, NC)
        h_f = cbf.h(view.s.detach().gather(2, idx), view.v.detach().gather(2, idx), self.tau)
        own = known & (h_f < 0)
        behind = torch.cumsum(own.flip(-1).to(torch.long), dim=-1).flip(-1) > 0
        return behind & self._cav_ok

    def _current_view(self, view: CAVView) -> CAVView:
        """``safety.v2v_aware``: the layer's estimate of the current state, for every term but the
        CAV rows (the paper's ``h``, ``L_f h`` in the table: the HDV rows and their ``h_j``): each
        slot's values extrapolated over their age at the last acceleration known of them
        (``v + dt age a``, the spacing by the same extrapolation of both vehicles, velocities from
        the fused estimate ``v_hat``), the QP's own CAV from its own readings (its spacing, its
        speed, and the speed its follower closes on). An estimate, not a bound: the CAV rows keep
        the observed values (``observed``) and their worst case (barriers.py, section 6).
        Age 0 without noise: the observed values exactly."""
        r = view.readings
        assert r is not None
        dt, a = view.dt, view.a_last
        a_p = torch.cat([torch.zeros_like(a[..., :1]), a[..., :-1]], dim=-1)  # the predecessor's
        age, age_p = r.age, r.age_prev
        v = (r.v_hat + dt * age * a).clamp_min(0.0)
        vp = (r.v_hat_prev + dt * age_p * a_p).clamp_min(0.0)
        s = view.s + dt * age * (r.v_hat_prev - r.v_hat) + (dt * dt / 2) * (a_p - a) * age * (age - 1)
        e = self.layout.ego_slot
        s[..., e], v[..., e] = r.own_s[..., e], r.own_v[..., e]
        if e + 1 < vp.shape[-1]:
            vp[..., e + 1] = r.own_v[..., e]
        mk = self.layout.mask.to(s.dtype)
        return CAVView(view.layout, s * mk, v * mk, vp * mk, a, view.k, dt, r, view)

    def _aware_inputs(self, view: CAVView, idx: Tensor, s: Tensor, v: Tensor, vp: Tensor,
                      a_l: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The jerk row's inputs for the worst current state (``safety.v2v_aware``;
        :func:`~.barriers.v2v_aware_inputs`): the QP's own CAV from its own current readings, its
        vehicle ahead propagated over the age of its sample; other CAVs' rows on their stale values."""
        r = view.readings
        assert r is not None
        if view.observed is not None:  # the rows' worst case starts from the observed spacing
            s = view.observed.s.to(self.dtype).gather(2, idx)
        dt = self.dtype
        b = self.barrier
        age_l, own_s, own_v, v_hat, v_sd, vp_hat, vp_sd = (
            x.to(dt).gather(2, idx) for x in (r.age_prev, r.own_s, r.own_v, r.v_hat, r.v_sd, r.v_hat_prev,
                                              r.v_sd_prev))
        ego = self._cav_is_ego.expand_as(s)
        out = v2v_aware_inputs(s, v_hat, vp_hat, a_l, age_l, own_s, own_v, ego, sd_v=v_sd, sd_l=vp_sd,
                               std_s=r.std_s, z=b.noise_z, lead_brake=b.lead_brake,  # type: ignore[attr-defined]
                               lead_jerk=b.lead_jerk, dt=b.dt)  # type: ignore[attr-defined]
        return out.s, out.v, out.v_l, out.lead_accel

    def _lead_accel(self, view: CAVView, pred: Prediction, lead_input: str) -> Tensor:
        """``(B, m, NC)``: what is known of the acceleration of the vehicle ahead of each QP CAV,
        for a barrier with a ``lead_input`` attribute, where that vehicle is an HDV in the window:
        ``"prediction"`` (:class:`~.barriers.InformedBarrier`): a lower bound on it this step, its
        prediction minus the QP's conformal bound ``a_hat - C`` (``C = 0`` without a calibrated
        predictor); ``"observed"`` (:class:`~.barriers.JerkBarrier`): its last observed
        acceleration ``a_last`` (from the shared velocities). ``-inf`` (nothing known: the barrier
        assumes ``lead_brake``) for the head (vehicle 0, never in a window), a vehicle out of range
        and a CAV ahead (its command of this step is decided by its own QP, in parallel, which may
        brake to ``a_min`` at once). Detached: a state-only term like the rows' ``L_f``."""
        dt = self.dtype
        B, m, _ = view.s.shape
        NC = self.structure.NC
        lay = self.layout
        lead = (self._cav_slot - 1).clamp_min(0)  # (m, NC) window slot of the vehicle ahead
        rows = torch.arange(m)[:, None].expand_as(lead)
        known = (self._cav_slot >= 1) & lay.mask[rows, lead] & (lay.kind[rows, lead] == KIND_HDV)
        idx = lead.expand(B, m, NC)
        if lead_input == "prediction":
            a = pred.a_hat.detach().to(dt).gather(2, idx) - pred.bound.detach().to(dt)[..., None]
        elif lead_input == "observed":
            a = view.a_last.detach().to(dt).gather(2, idx)
        else:
            raise ValueError(f"CBFLayer: lead_input {lead_input!r}; allowed: prediction, observed")
        return torch.where(known, a, torch.full_like(a, -math.inf))

    def _lg_rows(self, lg: Tensor | float, n: int) -> Tensor | None:
        """``L_g h_j`` of the CAV rows as ``(n, NC)`` (``n = B m`` QPs) where the CAV rows of ``G``
        must be set per QP, ``None`` where the structure's ``G`` (built for the paper's constant
        ``L_g h_j = -tau``) holds."""
        if isinstance(lg, float):
            if lg == cbf.lg_cav(self.tau):
                return None
            return torch.full((n, self.structure.NC), lg, dtype=self.dtype)
        return lg.reshape(n, self.structure.NC)

    def _kdot(self, x: Tensor) -> Tensor:
        """``einsum("khc,bkc->bkh", K, x)`` of ``x (B, m, NC)``, as the very ``bmm`` einsum
        reduces it to (so with its rounding, which for large batches is BLAS's)."""
        return self._kdot_mbh(x).transpose(0, 1)

    def _kdot_mbh(self, x: Tensor) -> Tensor:
        """:meth:`_kdot` before its final transpose: ``(m, B, NH)``, contiguous."""
        return torch.bmm(x.transpose(0, 1), self._K.transpose(1, 2))

    def _terms(self, table: Tensor, u_nom: Tensor, rows: CAVRows | None) -> CBFTerms:
        B, m, R = table.shape
        NC, NH = self.structure.NC, self.structure.NH
        sel = table.reshape(B, m * R).index_select(1, self._pick).reshape(B, m, 3 * NC + 2 * NH)
        cav_ok, hdv_ok = self._cav_okf, self._hdv_okf
        # CAVs of each QP: the paper's h_j and L_f h_j (for h_suf)
        h_c = sel[..., :NC] * cav_ok
        lf_c = sel[..., NC : 2 * NC] * cav_ok
        # HDVs of each QP: h_i, L_f h_i
        h_i = sel[..., 3 * NC : 3 * NC + NH]
        lf_i = sel[..., 3 * NC + NH :]
        h_suf = cbf.h_suf(h_i, self._kdot(h_c)) * hdv_ok
        lf_suf = cbf.lf_suf(lf_i, self._kdot(lf_c))
        return self._u_terms(u_nom, sel[..., 2 * NC : 3 * NC], h_c, lf_c, h_suf, lf_suf, rows)

    def _u_terms(
        self, u_nom: Tensor, a_c: Tensor, h_c: Tensor, lf_c: Tensor, h_suf: Tensor, lf_suf: Tensor,
        rows: CAVRows | None,
    ) -> CBFTerms:
        """The terms that depend on ``u_nom`` (the differentiable ones), from ``a_hat`` at the
        QPs' CAV slots, the state-only terms and the CAV rows (``None``: the paper's, from
        ``h_c``, ``lf_c``): ``u_hat``, ``dh = L_f h + L_g h u_hat`` and ``dh_suf``."""
        cav_ok = self._cav_okf
        u_hat = torch.where(self._cav_is_ego, u_nom.to(self.dtype)[..., None], a_c) * cav_ok
        if rows is None:
            rows = CAVRows(h_c, lf_c, cbf.lg_cav(self.tau))
        dh_c = cbf.lie(rows.lf, rows.lg, u_hat)
        dh_suf = cbf.lie(lf_suf, self.lg_gain, self._kdot(u_hat)) * self._hdv_okf
        return CBFTerms(rows.h, dh_c, h_suf, dh_suf, u_hat, rows.lg)

    def cbf_terms(self, u_nom: Tensor, view: CAVView, pred: Prediction) -> CBFTerms:
        """``h``, ``h_suf`` and their Lie derivatives along ``u_hat`` for every QP (see module doc)."""
        return self._terms(self._table(u_nom, view, pred), u_nom, self._barrier_rows(u_nom, view, pred, None))

    # ------------------------------------------------------------------ right-hand sides
    def _margin(self, pred: Prediction, e_con: Tensor | None) -> Tensor | None:
        """``E_con (B, m, NH)`` of the HDV rows (``None``: 0)."""
        dt = self.dtype
        if e_con is not None:
            return e_con.to(dt)
        if self.mode == "coop-cp" and self.structure.NH:
            return cbf.scale_e_con(pred.bound.to(dt), self._econ_coef)  # = e_con(C, c1, g), cached factor
        return None

    def _rhs(self, T: CBFTerms, E: Tensor | None, want_delta: bool) -> tuple[Tensor, Tensor | None]:
        """``rhs (B m, nc)`` of every QP from its terms and margin (differentiable), and the exact
        relaxation ``delta (B, m)`` if ``want_delta``."""
        st = self.structure
        dt = self.dtype
        B, m, _ = T.h.shape
        NH = st.NH
        g_cav = self._gamma_cav_rows()  # (m, NC)
        g_hdv = self.gamma_hdv[self._hdv_id] if NH else torch.zeros(m, 0, dtype=dt)
        # actuator bounds
        up = self.a_max - T.u_hat
        lo = T.u_hat - self.a_min
        # CAV row: -L_g h_j u_safe_j [- delta_j] <= L_f h_j + L_g h_j u_hat_j + gamma_j h_j
        r_cav = cbf.cbf_rhs(T.dh, g_cav, T.h)
        brake = cbf.full_braking(T.lg, T.u_hat, self.a_min)  # -L_g h_j u_safe_j at full braking
        delta = None
        if want_delta:
            delta = ((brake.detach() - r_cav.detach()).clamp_min(0.0) * self._cav_okf).amax(dim=2)
        if not st.penalty:
            r_cav = torch.maximum(r_cav, brake)  # exact relaxation: r_cav + delta_min
        # HDV row: -s tau sum k u_safe - sigma <= L_f h_suf + L_g h_suf u_hat + gamma h_suf - E_con
        r_hdv = cbf.cbf_rhs(T.dh_suf, g_hdv, T.h_suf)
        if E is not None:  # (E_con = 0: "- 0" changes no value)
            r_hdv = r_hdv - E
        rhs = torch.where(self._row_ok, torch.cat([up, lo, r_cav, r_hdv], dim=2), 1.0)
        return rhs.reshape(B * m, st.nc), delta

    def _fusable(self, u_nom: Tensor, view: CAVView, pred: Prediction, e_con: Tensor | None) -> bool:
        """The fused path applies: a float64 CPU layer, CPU inputs, and no gradient asked with
        respect to the views, the predictions or ``e_con`` (``u_nom`` and the gains may have)."""
        if self.dtype != torch.float64 or self.gamma_cav_raw.dtype != torch.float64:
            return False
        ts = (view.s, view.v, view.v_prev, pred.a_hat, pred.bound)
        if not (u_nom.is_cpu and self.gamma_cav_raw.is_cpu and all(t.is_cpu for t in ts)):
            return False
        if torch.is_grad_enabled() and (
            any(t.requires_grad for t in ts) or (e_con is not None and e_con.requires_grad)
        ):
            return False
        return True

    def _matrices(self, idx: Tensor | np.ndarray, lg_rows: Tensor | None) -> tuple[Tensor, Tensor]:
        """``Q`` and ``G`` of the QPs numbered ``idx`` (one shared matrix where the layout allows),
        the CAV rows of ``G`` set to ``-L_g h_j`` from ``lg_rows (B m, NC)`` if given.

        Per-CAV matrices are gathered by numpy for a float64 CPU layer (``torch.index_select`` of
        these small matrices was measured some 10x slower at B = 512; the values are the same)."""
        st = self.structure
        if self._shared_q and self._shared_g and lg_rows is None:
            return self._Q[0], self._G[0]
        if isinstance(idx, np.ndarray) or (idx.is_cpu and self._G.is_cpu and self.dtype == torch.float64):
            kn = (idx if isinstance(idx, np.ndarray) else idx.numpy()) % st.m  # CAV of each QP: its Q, G
            Q = self._Q[0] if self._shared_q else torch.from_numpy(self._np["Q"][kn])
            G = self._G[0] if self._shared_g else torch.from_numpy(self._np["G"][kn])
            if lg_rows is None:
                return Q, G
            k = torch.from_numpy(kn)
            idx = torch.from_numpy(idx) if isinstance(idx, np.ndarray) else idx
        else:
            k = idx % st.m
            Q = self._Q[0] if self._shared_q else self._Q.index_select(0, k)
            G = self._G[0] if self._shared_g else self._G.index_select(0, k)
        if lg_rows is not None:
            NC, n = st.NC, idx.shape[0]
            G = G.expand(n, st.nc, st.nz).clone()
            c = torch.arange(NC)
            neg_lg = torch.where(self._cav_ok.index_select(0, k), -lg_rows.index_select(0, idx), 0.0)
            G[:, 2 * NC + c, c] = neg_lg.to(G.dtype)
        return Q, G

    def _solve(self, rhs: Tensor, hard: Tensor | None = None,
               lg_rows: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``w (B m, nz)`` and ``status (B m,)`` of the QPs with right-hand sides ``rhs``.

        Only the *hard* QPs (some right-hand side negative) go to :func:`solve_qp`: with
        ``p = 0`` the unconstrained minimum ``w = 0`` satisfies every row of the others, where
        the solver stops at once (``w = -0.0``, optimal, no active row, zero gradient). Those
        are most of the QPs of a rollout (a platoon is safe most of the time), yet each costs
        the solver almost as much as a hard one; they get the solver's answer here directly.
        ``hard``: the hard QPs' numbers, if known; ``lg_rows``: see :meth:`_matrices`."""
        st = self.structure
        n_all, nz = rhs.shape[0], st.nz
        idx = torch.nonzero((rhs.detach() < 0).any(dim=1)).flatten() if hard is None else hard
        n = idx.shape[0]
        if n == 0 and not rhs.requires_grad:
            w = torch.full((n_all, nz), -0.0, dtype=rhs.dtype, device=rhs.device)
            return w, torch.zeros(n_all, dtype=torch.long)
        Q, G = self._matrices(idx, lg_rows)
        p = torch.zeros(n, nz, dtype=rhs.dtype, device=rhs.device)
        if n == n_all:
            return _qp(Q, p, G, rhs)
        w_hard, status_hard = _qp(Q, p, G, rhs.index_select(0, idx))
        w = torch.full((n_all, nz), -0.0, dtype=rhs.dtype, device=rhs.device).index_copy(0, idx, w_hard)
        status = torch.zeros(n_all, dtype=status_hard.dtype).index_copy_(0, idx.cpu(), status_hard)
        return w, status

    def _forward_torch(
        self, u_nom: Tensor, view: CAVView, pred: Prediction, e_con: Tensor | None
    ) -> tuple[Tensor, ...]:
        """``(u_safe, w, delta, slack, status)`` with tensor operations only (any dtype and
        device, differentiable with respect to every input)."""
        table = self._table(u_nom, view, pred)
        # fused value check: one reduction and one host read instead of a scan per input
        total = table.detach().sum()
        if e_con is not None:
            total = total + e_con.detach().sum()
        if not math.isfinite(float(total)):
            self._check_values(u_nom, view, pred, e_con)
        T = self._terms(table, u_nom, self._barrier_rows(u_nom, view, pred, e_con))
        rhs, delta = self._rhs(T, self._margin(pred, e_con), True)
        assert delta is not None
        return self._finish(rhs, None, delta, self._lg_rows(T.lg, rhs.shape[0]))

    def _finish(self, rhs: Tensor, hard: Tensor | None, delta: Tensor,
                lg_rows: Tensor | None) -> tuple[Tensor, ...]:
        """``(u_safe, w, delta, slack, status)`` from the right-hand sides (and the hard QPs'
        numbers, if known) with tensor operations."""
        st = self.structure
        B, m = delta.shape
        NC, NH, nz = st.NC, st.NH, st.nz
        w, status = self._solve(rhs, hard, lg_rows)
        u_safe = w.reshape(B, m * nz).index_select(1, self._ego_flat)
        w = w.reshape(B, m, nz)
        wd = w.detach()
        if NH:
            slack = (wd[..., st.sig0 : st.sig0 + NH].clamp_min(0.0) * self._hdv_okf).amax(dim=2)
        else:
            slack = torch.zeros(B, m, dtype=self.dtype)
        if st.penalty:
            delta = (wd[..., st.del0 : st.del0 + NC].clamp_min(0.0) * self._cav_okf).amax(dim=2)
        return u_safe, w, delta, slack, status.reshape(B, m)

    def _forward_fused(
        self, u_nom: Tensor, view: CAVView, pred: Prediction, e_con: Tensor | None
    ) -> tuple[Tensor, ...] | None:
        """:meth:`_forward_torch` with the same arithmetic (bitwise the same numbers) but the
        tensor work done by numba kernels on numpy arrays: the CAV rows of every QP in one pass
        that also checks every input value (:func:`.fused.cav_terms`), the three ``K`` sums by the
        tensor path's own ``bmm`` calls, the HDV rows and the packing of the hard QPs (see
        :meth:`_solve`) in a second pass (:func:`.fused.hdv_rows`). A CAV barrier other than the
        paper's gives its rows by its own tensor code (:meth:`_barrier_rows`), handed to the kernel.

        Without gradients :func:`solve_qp` then runs on the packed hard QPs and their solutions are
        spread back (:func:`.fused.expand_solution`). With gradients (w.r.t. ``u_nom`` and the
        gains only, see :meth:`_fusable`) the differentiable terms and the assembly are the tensor
        path's own operations, in its order, on the kernels' state-only terms: the same autograd
        graph, hence the same gradients, without the tensor path's work on the rest.

        ``None`` if the kernel saw a bad value that the precise checks then pass (cannot happen:
        both test every element): the caller falls back on the tensor path."""
        st = self.structure
        B, m, _ = view.s.shape
        NC, NH, nz = st.NC, st.NH, st.nz
        c = self._np
        grad = torch.is_grad_enabled() and (
            u_nom.requires_grad or self.gamma_cav_raw.requires_grad or self.gamma_hdv_raw.requires_grad
        )
        E_t = self._margin(pred, e_con)
        use_e = E_t is not None
        E = _np64(E_t) if use_e else np.zeros((B, m, NH))
        with torch.no_grad():
            g_cav = _np64(self._gamma_cav_rows())  # (m, NC)
            g_hdv = _np64(self.gamma_hdv[self._hdv_id]) if NH else np.zeros((m, 0))
        rows_t = None if self._paper_rows else self._barrier_rows(u_nom, view, pred, e_con)
        if rows_t is None:
            given, lg_rows = _NO_ROWS, None
        else:
            lg_full = torch.as_tensor(rows_t.lg, dtype=torch.float64).expand(B, m, NC)
            given = _np64(torch.stack([rows_t.h.detach(), rows_t.lf.detach(), lg_full.detach()]))
            lg_rows = self._lg_rows(rows_t.lg, B * m)
        s, v, vp, a = _np64(view.s), _np64(view.v), _np64(view.v_prev), _np64(pred.a_hat)
        a_c, h_c, lf_c, u_hat = (np.empty((B, m, NC)) for _ in range(4))
        rows = np.empty((B * m, 3 * NC))
        delta = np.empty((B, m))
        code = (fused.cav_terms if rows_t is None else fused.cav_terms_given)(
            s, v, vp, a, _np64(u_nom), _np64(pred.bound), E, use_e, g_cav, c["cav_slot"], c["cav_okf"],
            c["cav_is_ego"], self.tau, given, self.a_min, self.a_max, st.penalty, a_c, h_c, lf_c, u_hat,
            rows, delta,
        )
        if code == fused.BAD_VALUE:
            self._check_values(u_nom, view, pred, e_con)
            return None
        kh, kl, ku = (self._kdot_mbh(torch.from_numpy(x)).numpy() for x in (h_c, lf_c, u_hat))
        h_suf, lf_suf = np.empty((B, m, NH)), np.empty((B, m, NH))
        rhs = np.empty((B * m, st.nc))
        hard = np.empty(B * m, dtype=np.int64)
        n = fused.hdv_rows(
            s, v, vp, a, E, use_e, g_hdv, c["hdv_slot"], c["hdv_okf"], kh, kl, ku, self.tau,
            self.lg_gain, rows, h_suf, lf_suf, rhs, hard,
        )
        hard = hard[:n]
        if grad:
            t = torch.from_numpy
            T = self._u_terms(u_nom, t(a_c), t(h_c), t(lf_c), t(h_suf), t(lf_suf), rows_t)
            rhs_t, _ = self._rhs(T, E_t, False)
            return self._finish(rhs_t, t(hard), t(delta), lg_rows)
        status = np.zeros(B * m, dtype=np.int64)
        if n:
            Q, G = self._matrices(hard, lg_rows)
            w_hard, status_hard = _qp(Q, torch.from_numpy(np.zeros((n, nz))), G, torch.from_numpy(rhs[:n]))
            w_hard_np = _np64(w_hard)
            status[hard] = status_hard.numpy()
        else:
            w_hard_np = np.zeros((0, nz))
        w, u_safe, slack = np.empty((B, m, nz)), np.empty((B, m)), np.empty((B, m))
        fused.expand_solution(w_hard_np, hard, c["ego_pos"], st.sig0, c["hdv_okf"], st.del0, c["cav_okf"],
                              st.penalty, w, u_safe, slack, delta)
        return (torch.from_numpy(u_safe), torch.from_numpy(w), torch.from_numpy(delta),
                torch.from_numpy(slack), torch.from_numpy(status.reshape(B, m)))

    # ------------------------------------------------------------------ forward
    def forward(
        self, u_nom: Tensor, view: CAVView, pred: Prediction, e_con: Tensor | None = None
    ) -> SafetyOutput:
        """Safe accelerations of every CAV (paper Eq. control optimization), see module doc.

        ``e_con (B, m, NH)`` overrides the HDV margins; default 0 (noncoop, coop) or, for
        coop-cp, :func:`e_con` of ``pred.bound`` and :meth:`linear_form`.
        """
        self._check_shapes(u_nom, view, pred)
        B, m, _ = view.s.shape
        NH = self.structure.NH
        if e_con is not None and e_con.shape != (B, m, NH):
            self._check_values(u_nom, view, pred, None)  # a bad input is reported first
            raise ValueError(f"CBFLayer: e_con must be finite with shape ({B}, {m}, {NH})")
        if getattr(self.barrier, "v2v_aware", False) and view.readings is not None and view.observed is None:
            view = self._current_view(view)
        res = None
        if self._fusable(u_nom, view, pred, e_con):
            res = self._forward_fused(u_nom, view, pred, e_con)
        if res is None:
            res = self._forward_torch(u_nom, view, pred, e_con)
        u_safe, w, delta, slack, status = res
        u = u_nom + u_safe.to(u_nom.dtype)
        out = SafetyOutput(u, u_safe, delta > self.cfg.relax_tol, delta, slack, status, w)
        n_bad = int(np.count_nonzero(status.numpy() != STATUS_OPTIMAL)) if B else 0
        if n_bad:
            msg = (
                f"CBFLayer: {n_bad} of {B * m} safety QPs were not solved to optimality "
                f"(status {sorted(set(status[status != STATUS_OPTIMAL].tolist()))}); their u is the "
                "solver's finite last iterate. Counted in SafetyOutput.qp_status / stats()['qp_failures']."
            )
            if self.debug:
                raise RuntimeError(msg)
            warnings.warn(msg, RuntimeWarning, stacklevel=2)
        if self.debug:
            for name, t in (("u", u), ("w", w)):
                if not bool(torch.isfinite(t).all()):
                    raise RuntimeError(f"CBFLayer: non-finite {name} in the output")
        return out


def _qp(Q: Tensor, p: Tensor, G: Tensor, h: Tensor) -> tuple[Tensor, Tensor]:
    w, info = solve_qp(Q, p, G, h, return_info=True)
    return w, info.status


_NO_ROWS = np.zeros((3, 0, 0, 0))  # given_rows of :func:`.fused.cav_terms` for the paper's barrier


def _np64(t: Tensor) -> np.ndarray:
    """float64, C-contiguous, CPU numpy view of ``t`` (a copy only when needed)."""
    return np.ascontiguousarray(t.detach().numpy(), dtype=np.float64)
