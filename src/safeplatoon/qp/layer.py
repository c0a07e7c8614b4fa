"""Public torch API: :func:`solve_qp`, a batched, exact, differentiable QP layer.

The forward pass runs the Goldfarb-Idnani dual active-set kernel
(:func:`safeplatoon.qp.kernels.qp_forward`), the backward pass the KKT adjoint kernel
(:func:`safeplatoon.qp.kernels.qp_backward`); both are numba-compiled ``nogil`` kernels over
chunks of instances, run in parallel by a small thread pool (numba's thread count), and
work in float64 whatever the input dtype.
"""

from __future__ import annotations

import enum
import itertools
import math
import os
import threading
import warnings
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Literal, NamedTuple

import numba
import numpy as np
import torch

from . import kernels

__all__ = [
    "STATUS_INACCURATE",
    "STATUS_INFEASIBLE",
    "STATUS_MAX_ITER",
    "STATUS_NOT_CONVEX",
    "STATUS_OPTIMAL",
    "QPInfo",
    "QPSolveError",
    "QPStatus",
    "solve_qp",
]


class QPStatus(enum.IntEnum):
    """Per-instance outcome codes found in :attr:`QPInfo.status`."""

    OPTIMAL = kernels.OPTIMAL
    """Solved: ``w`` is the exact minimiser (KKT conditions hold to rounding)."""
    INFEASIBLE = kernels.INFEASIBLE
    """No ``w`` satisfies ``G w <= h`` (proved by the dual method)."""
    MAX_ITER = kernels.MAX_ITER
    """The iteration cap was hit (only seen on pathological, near-degenerate data)."""
    NOT_CONVEX = kernels.NOT_CONVEX
    """The symmetric part of ``Q`` is not (numerically) positive definite."""
    INACCURATE = kernels.INACCURATE
    """The method ended, but its KKT residuals are not small relative to the data
    (:attr:`QPInfo.scaled_residual` >= ``kkt_tol``): badly scaled data, where rounding at the
    size of the iterates (e.g. an unconstrained minimum ``|Q^{-1}p|`` of 1e16) swamps the size
    of ``h`` and of the solution.  ``w`` is the method's last iterate, not to be trusted."""


STATUS_OPTIMAL = int(QPStatus.OPTIMAL)
STATUS_INFEASIBLE = int(QPStatus.INFEASIBLE)
STATUS_MAX_ITER = int(QPStatus.MAX_ITER)
STATUS_NOT_CONVEX = int(QPStatus.NOT_CONVEX)
STATUS_INACCURATE = int(QPStatus.INACCURATE)


class QPInfo(NamedTuple):
    """Per-instance diagnostics returned by ``solve_qp(..., return_info=True)``.

    All fields are tensors with leading batch dimension ``B`` (float64 residuals, int64 codes).
    """

    status: torch.Tensor
    """``(B,)`` int64, values of :class:`QPStatus`."""
    primal_residual: torch.Tensor
    """``(B,)`` ``max(0, max_j g_j'w - h_j)``: the largest constraint violation."""
    dual_residual: torch.Tensor
    """``(B,)`` ``|Q w + p + G' lam|_inf``: stationarity of the Lagrangian."""
    complementarity: torch.Tensor
    """``(B,)`` ``max_j lam_j |h_j - g_j'w|``."""
    scaled_residual: torch.Tensor
    """``(B,)`` the largest of the three residuals above relative to the data's own scale:
    ``max(primal / c, complementarity / (|lam|_inf c), dual / s)`` with
    ``c = max_j |h_j| + max_j sum_k |G_jk w_k|`` (rows with finite ``h_j``; when all those ``h_j``
    are 0, ``max_j |g_j|_1`` times the largest ``|w|_inf`` of the iterates) and
    ``s = max_k (|p_k| + sum_m |Q_km w_m| + sum_j |G_jk| lam_j)``.  OPTIMAL requires it below
    ``kkt_tol``."""
    iterations: torch.Tensor
    """``(B,)`` int64, active-set changes (adds plus drops) performed."""
    lam: torch.Tensor
    """``(B, nc)`` multipliers (``>= 0``, zero off the active set), in the input dtype, detached."""


class QPSolveError(RuntimeError):
    """Raised by :func:`solve_qp` when instances are infeasible or could not be solved.

    Attributes ``num_infeasible``, ``num_max_iter``, ``num_not_convex``, ``num_inaccurate`` count
    the instances per failure kind, ``indices`` lists the failing ones, and ``info`` is the full
    :class:`QPInfo`.
    """

    def __init__(self, message: str, info: QPInfo, counts: dict[str, int], indices: list[int]):
        super().__init__(message)
        self.info = info
        self.num_infeasible = counts.get("infeasible", 0)
        self.num_max_iter = counts.get("max_iter", 0)
        self.num_not_convex = counts.get("not_convex", 0)
        self.num_inaccurate = counts.get("inaccurate", 0)
        self.indices = indices


CHUNK = 256
"""Smallest number of instances handed to a thread at a time."""

_POOL: ThreadPoolExecutor | None = None
_POOL_SIZE = 0
_POOL_LOCK = threading.Lock()


def _forget_pool_after_fork() -> None:
    """A forked child inherits the executor object but not its threads: start afresh."""
    global _POOL, _POOL_SIZE, _POOL_LOCK
    _POOL, _POOL_SIZE, _POOL_LOCK = None, 0, threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool_after_fork)


def _ranges(batch: int) -> list[tuple[int, int]]:
    """Split ``range(batch)`` into contiguous chunks for the worker threads.

    One chunk when the batch is small (or numba is set to one thread), else about
    ``8 * numba.get_num_threads()`` chunks of at least :data:`CHUNK` instances: small enough
    that a thread which starts late (a busy machine) is not waited for, large enough that the
    per-chunk dispatch (~20 us) is noise.
    """
    threads = max(1, numba.get_num_threads())
    n = 1 if threads == 1 else max(1, min(8 * threads, batch // CHUNK))
    return [((batch * i) // n, (batch * (i + 1)) // n) for i in range(n)]


def _run(job: Callable[[int, int, int], None], ranges: list[tuple[int, int]]) -> None:
    """Run ``job(i, lo, hi)`` for every ``(lo, hi) = ranges[i]``, in parallel threads.

    ``job`` calls a ``nogil`` numba kernel, so the threads really run concurrently.  The
    calling thread works too, and chunks are claimed dynamically: the call returns as soon as
    every chunk is done, without waiting for helper threads that have not started yet (they
    then find nothing left to do).  Thread count: ``numba.get_num_threads()``.
    """
    global _POOL, _POOL_SIZE
    n = len(ranges)
    if n == 1:
        job(0, *ranges[0])
        return
    helpers = min(n, max(1, numba.get_num_threads())) - 1
    with _POOL_LOCK:
        if _POOL is None or _POOL_SIZE < helpers:
            if _POOL is not None:
                _POOL.shutdown(wait=False)
            _POOL = ThreadPoolExecutor(helpers, thread_name_prefix="safeplatoon-qp")
            _POOL_SIZE = helpers
        pool = _POOL
    claim = itertools.count()  # next() on it is atomic under the GIL
    done = threading.Semaphore(0)
    errors: list[BaseException] = []

    def work() -> None:
        while (i := next(claim)) < n:
            try:
                job(i, *ranges[i])
            except BaseException as exc:  # re-raised in the calling thread
                errors.append(exc)
            finally:
                done.release()

    for _ in range(helpers):
        pool.submit(work)
    work()
    for _ in range(n):
        done.acquire()
    if errors:
        raise errors[0]


def _as_np(t: torch.Tensor) -> np.ndarray:
    """float64, C-contiguous, CPU numpy view (copy only when needed)."""
    return t.detach().to(device="cpu", dtype=torch.float64).contiguous().numpy()


class _QPFunction(torch.autograd.Function):
    """``w = argmin 1/2 w'Qw + p'w s.t. Gw <= h``; backward by KKT implicit differentiation."""

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any,
        Q: torch.Tensor,
        p: torch.Tensor,
        G: torch.Tensor,
        h: torch.Tensor,
        opts: dict[str, Any],
    ) -> tuple[torch.Tensor, ...]:
        Qn = _as_np(Q if Q.dim() == 3 else Q.unsqueeze(0))
        Gn = _as_np(G if G.dim() == 3 else G.unsqueeze(0))
        pn = _as_np(p)
        hn = _as_np(h)
        B, nz = pn.shape
        nc = hn.shape[1]
        x = np.empty((B, nz))
        lam = np.empty((B, nc))
        status = np.empty(B, dtype=np.int64)
        iters = np.empty(B, dtype=np.int64)
        resid = np.empty((4, B))
        settings = (opts["tol"], opts["dep_tol"], opts["max_iter"], opts["kkt_tol"])

        def job(_: int, lo: int, hi: int) -> None:
            kernels.qp_forward(lo, hi, Qn, pn, Gn, hn, settings, (x, lam, status, iters, resid))

        if B > 0:
            _run(job, _ranges(B))
        dtype, device = p.dtype, p.device
        out = (
            torch.from_numpy(x).to(dtype=dtype, device=device),
            torch.from_numpy(lam).to(dtype=dtype, device=device),
            torch.from_numpy(status),
            torch.from_numpy(iters),
            torch.from_numpy(resid),
        )
        ctx.mark_non_differentiable(*out[1:])
        ctx.opts = opts
        # Inputs and outputs are saved for autograd's in-place-modification check only: the
        # backward kernel reads the float64 arrays, which share memory with them (float64
        # inputs, and the returned w and lam).
        ctx.save_for_backward(Q, p, G, out[0], out[1])
        ctx.np_saved = (Qn, Gn, pn, x, lam, status)
        ctx.q_shared = Q.dim() == 2
        ctx.g_shared = G.dim() == 2
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(  # type: ignore[override]
        ctx: Any, gx: torch.Tensor | None, *unused: Any
    ) -> tuple[torch.Tensor | None, ...]:
        ctx.saved_tensors  # noqa: B018  (raises if an input was modified in place)
        Qn, Gn, pn, x, lam, status = ctx.np_saved
        need_q, need_p, need_g, need_h = ctx.needs_input_grad[:4]
        B, nz = x.shape
        nc = lam.shape[1]
        dtype = ctx.opts["dtype"]
        device = ctx.opts["device"]
        if gx is None or B == 0:
            v = np.zeros((B, nz))
        else:
            v = _as_np(gx)
        ranges = _ranges(B)
        nch = len(ranges)
        gp = np.empty((B, nz))
        gh = np.empty((B, nc))
        gG = np.zeros(((nch if ctx.g_shared else B) if need_g else 1, nc, nz))
        gQ = np.zeros(((nch if ctx.q_shared else B) if need_q else 1, nz, nz))
        active_tol = ctx.opts["active_tol"]

        def job(i: int, lo: int, hi: int) -> None:
            # row i of gG / gQ takes this range's partial sum when G / Q is shared
            kernels.qp_backward(
                lo, hi, i, Qn, pn, Gn, (x, lam, status), v,
                (active_tol, bool(need_g), bool(need_q)), (gp, gh, gG, gQ),
            )

        if B > 0:
            _run(job, ranges)

        def out(a: np.ndarray, shared: bool) -> torch.Tensor:
            t = torch.from_numpy(a.sum(axis=0) if shared else a)
            return t.to(dtype=dtype, device=device)

        return (
            out(gQ, ctx.q_shared) if need_q else None,
            out(gp, False) if need_p else None,
            out(gG, ctx.g_shared) if need_g else None,
            out(gh, False) if need_h else None,
            None,
        )


def _check_tensor(name: str, t: Any) -> torch.Tensor:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"solve_qp: {name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"solve_qp: {name} must be float32 or float64, got {t.dtype}")
    return t


def _validate(
    Q: torch.Tensor, p: torch.Tensor, G: torch.Tensor, h: torch.Tensor
) -> tuple[int, int, int]:
    for name, t in (("Q", Q), ("p", p), ("G", G), ("h", h)):
        _check_tensor(name, t)
    if p.dim() != 2:
        raise ValueError(f"solve_qp: p must have shape (B, nz), got {tuple(p.shape)}")
    B, nz = p.shape
    if nz < 1:
        raise ValueError("solve_qp: p must have shape (B, nz) with nz >= 1, got nz = 0")
    if h.dim() != 2 or h.shape[0] != B:
        raise ValueError(
            f"solve_qp: h must have shape (B, nc) = ({B}, nc) to match p {tuple(p.shape)}, "
            f"got {tuple(h.shape)}"
        )
    nc = h.shape[1]
    if not (
        (Q.dim() == 2 and Q.shape == (nz, nz)) or (Q.dim() == 3 and Q.shape == (B, nz, nz))
    ):
        raise ValueError(
            f"solve_qp: Q must have shape (nz, nz) = ({nz}, {nz}) or (B, nz, nz) = "
            f"({B}, {nz}, {nz}), got {tuple(Q.shape)}"
        )
    if not (
        (G.dim() == 2 and G.shape == (nc, nz)) or (G.dim() == 3 and G.shape == (B, nc, nz))
    ):
        raise ValueError(
            f"solve_qp: G must have shape (nc, nz) = ({nc}, {nz}) or (B, nc, nz) = "
            f"({B}, {nc}, {nz}), got {tuple(G.shape)}"
        )
    dtypes = {t.dtype for t in (Q, p, G, h)}
    if len(dtypes) != 1:
        raise ValueError(
            "solve_qp: Q, p, G and h must share one dtype, got "
            f"Q {Q.dtype}, p {p.dtype}, G {G.dtype}, h {h.dtype}"
        )
    devices = {t.device for t in (Q, p, G, h)}
    if len(devices) != 1:
        raise ValueError(f"solve_qp: Q, p, G and h must be on one device, got {devices}")
    return B, nz, nc


def _raise_bad_values(
    Q: torch.Tensor, p: torch.Tensor, G: torch.Tensor, h: torch.Tensor, status: torch.Tensor
) -> None:
    """The kernel flagged non-finite data (checked there, at no extra pass over memory)."""
    idx = torch.nonzero(status == kernels.BAD_INPUT).flatten()
    names = []
    for name, t in (("Q", Q), ("p", p), ("G", G)):
        sub = t[idx] if t.dim() == 3 or name == "p" else t
        if not bool(torch.isfinite(sub).all()):
            names.append(f"{name} contains NaN or inf")
    hs = h[idx]
    if bool(torch.isnan(hs).any()) or bool((hs == -torch.inf).any()):
        names.append("h contains NaN or -inf (+inf is allowed: it switches a row off)")
    shown = ", ".join(str(i) for i in idx[:10].tolist()) + (", ..." if len(idx) > 10 else "")
    raise ValueError(f"solve_qp: {'; '.join(names)} (instances {shown})")


def _check_settings(
    tol: Any, dep_tol: Any, max_iter: Any, active_tol: Any, kkt_tol: Any
) -> None:
    """Refuse a bad solver setting before any work, with one line naming it and its range."""
    for name, value, strict in (
        ("tol", tol, True), ("dep_tol", dep_tol, True), ("kkt_tol", kkt_tol, True),
        ("active_tol", active_tol, False),
    ):
        real = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(
            value, (bool, np.bool_)
        )
        if not (real and math.isfinite(value) and (value > 0 if strict else value >= 0)):
            bound = "> 0" if strict else ">= 0"
            raise ValueError(f"solve_qp: {name} must be a finite number {bound}, got {value!r}")
    if max_iter is not None and (
        not isinstance(max_iter, (int, np.integer))
        or isinstance(max_iter, (bool, np.bool_))
        or not 1 <= max_iter <= 2**62
    ):
        raise ValueError(
            f"solve_qp: max_iter must be None or an integer in [1, 2**62], got {max_iter!r}"
        )


def solve_qp(
    Q: torch.Tensor,
    p: torch.Tensor,
    G: torch.Tensor,
    h: torch.Tensor,
    *,
    return_info: bool = False,
    on_failure: Literal["raise", "warn", "ignore"] | None = None,
    tol: float = 1e-12,
    dep_tol: float = 1e-10,
    max_iter: int | None = None,
    active_tol: float = 1e-10,
    kkt_tol: float = 1e-10,
) -> torch.Tensor | tuple[torch.Tensor, QPInfo]:
    r"""Solve a batch of convex QPs exactly; differentiable in ``p``, ``G``, ``h`` and ``Q``.

    For every instance ``b``::

        w_b = argmin_w  1/2 w'Q_b w + p_b'w   subject to   G_b w <= h_b

    Args:
        Q: ``(B, nz, nz)`` or ``(nz, nz)`` (shared) symmetric positive definite; only its
            symmetric part ``(Q + Q')/2`` is used.  A diagonal ``Q`` takes a faster path.
        p: ``(B, nz)`` linear term.
        G: ``(B, nc, nz)`` or ``(nc, nz)`` (shared) constraint matrix.  Zero rows are allowed
            (``0'w <= h_j``: void when ``h_j >= 0``, infeasible when ``h_j < 0``), as are
            duplicated / linearly dependent rows and ``nc > nz``.
        h: ``(B, nc)`` right-hand side; ``+inf`` entries switch a row off.
        return_info: also return a :class:`QPInfo` with per-instance status, residuals,
            iteration counts and multipliers.
        on_failure: what to do when some instance is not OPTIMAL (infeasible, iteration cap,
            non-convex ``Q``, inaccurate): ``"raise"`` a :class:`QPSolveError` that counts them,
            ``"warn"`` (a ``RuntimeWarning``) or ``"ignore"`` (report only, through
            ``info.status``).  Default: ``"raise"`` when ``return_info`` is false, ``"ignore"``
            when it is true (the status is then in your hands).
        tol: relative feasibility tolerance, finite and ``> 0``: a constraint counts as violated
            when ``g_j'w - h_j > tol * (|h_j| + |g_j|_1 * xscale)``, ``xscale`` being the
            largest ``|w|_inf`` among the iterates (the unconstrained minimum included).
        dep_tol: finite and ``> 0``; a candidate constraint is treated as linearly dependent on
            the active ones when the part of its normal outside their span is below ``dep_tol``
            (relative, Q-metric).
        max_iter: cap on active-set changes per instance, an integer ``>= 1`` (default
            ``10 (nz + nc) + 50``).
        active_tol: finite and ``>= 0``; a constraint is active for the backward pass when
            ``lam_j |g_j|_inf > active_tol * max(|Q w|_inf, |p|_inf)``.
        kkt_tol: finite and ``> 0``; an instance is OPTIMAL only when its
            :attr:`QPInfo.scaled_residual` (primal feasibility, complementarity and
            stationarity, each relative to the size of its own terms) is ``<= kkt_tol``,
            otherwise INACCURATE.  The default ``1e-10`` is 5 orders above what the paper's
            safety-layer QPs show (at most ``3e-16`` over 1.9 million QPs of ``reproduce`` and a
            short ``train``) and leaves no OPTIMAL answer off by more than ``1e-8`` in the scale
            sweep below.

    Returns:
        ``w`` of shape ``(B, nz)`` in the dtype and on the device of ``p``, or ``(w, info)``.

    Invalid settings (``tol``, ``dep_tol``, ``kkt_tol`` not finite and positive, ``active_tol``
    negative or not finite, ``max_iter`` not an integer ``>= 1``) are refused with a
    ``ValueError`` naming the argument and its range, before any work.

    Scale range of exactness (measured by ``python benchmarks/qp_layer.py --scale-sweep 100``:
    one of ``Q``, ``p``, ``G``, ``h`` of random instances with entries of order 1 multiplied by
    ``10^k``, ``k = -12 .. 12``, against exact rational arithmetic).  What matters is the
    imbalance between the unconstrained minimum ``|Q^{-1}p|`` and the constraint scale
    ``|h| / |G|``, i.e. ``p`` or ``G`` scaled up or ``Q`` or ``h`` scaled down (scaling the
    others is harmless: errors <= 1e-15).  Up to an imbalance of ``1e3`` every instance is
    OPTIMAL, exact to ``3e-12`` relative.  At ``1e6`` about 8% of the instances are
    INACCURATE, at ``1e9`` and beyond every instance with an active constraint (the others
    are exact); throughout, every OPTIMAL answer is within ``1e-9`` relative of the exact one
    (none off by more than ``1e-8``).

    What a failed instance returns: ``w`` is always finite.  For INFEASIBLE and MAX_ITER it is
    the last iterate of the dual method, i.e. the minimiser of the objective subject to the
    constraints of the final working set alone (it satisfies those with equality and violates
    at least one other row); for INACCURATE it is the method's final point, whose residuals are
    too large relative to the data to call it the solution; for NOT_CONVEX it is zero.  Its
    ``lam`` are the working-set multipliers at that point (zero for NOT_CONVEX), and its
    gradients are zero.

    Gradients come from implicit differentiation of the KKT conditions at the solution (see
    :func:`safeplatoon.qp.kernels.qp_backward` for the formulas); inactive and weakly active
    constraints (``lam_j = 0``) get zero gradient.  Only first derivatives are supported.
    """
    _check_settings(tol, dep_tol, max_iter, active_tol, kkt_tol)
    B, nz, nc = _validate(Q, p, G, h)
    if max_iter is None:
        max_iter = 10 * (nz + nc) + 50
    if on_failure is None:
        on_failure = "ignore" if return_info else "raise"
    if on_failure not in ("raise", "warn", "ignore"):
        raise ValueError(f"solve_qp: on_failure must be 'raise', 'warn' or 'ignore', got {on_failure!r}")
    opts = {
        "tol": float(tol),
        "dep_tol": float(dep_tol),
        "max_iter": int(max_iter),
        "active_tol": float(active_tol),
        "kkt_tol": float(kkt_tol),
        "dtype": p.dtype,
        "device": p.device,
    }
    w, lam, status, iters, resid = _QPFunction.apply(Q, p, G, h, opts)
    st = status.numpy()  # numpy reductions: single-threaded, no torch thread-pool wake-up
    if B > 0 and int(st.max()) == kernels.BAD_INPUT:
        _raise_bad_values(Q, p, G, h, status)
    info = QPInfo(
        status=status,
        primal_residual=resid[0],
        dual_residual=resid[1],
        complementarity=resid[2],
        scaled_residual=resid[3],
        iterations=iters,
        lam=lam,
    )
    if on_failure != "ignore" and B > 0:
        bad = st != STATUS_OPTIMAL
        if bool(bad.any()):
            counts = {
                "infeasible": int((st == STATUS_INFEASIBLE).sum()),
                "max_iter": int((st == STATUS_MAX_ITER).sum()),
                "not_convex": int((st == STATUS_NOT_CONVEX).sum()),
                "inaccurate": int((st == STATUS_INACCURATE).sum()),
            }
            idx = np.flatnonzero(bad).tolist()
            shown = ", ".join(str(i) for i in idx[:10]) + (", ..." if len(idx) > 10 else "")
            parts = [f"{n} {k.replace('_', '-')}" for k, n in counts.items() if n]
            msg = (
                f"solve_qp: {len(idx)} of {B} QP instances were not solved ("
                + ", ".join(parts)
                + f"; indices {shown}). Their w is finite but not optimal (see solve_qp's "
                "docstring); pass return_info=True to get per-instance status, or "
                "on_failure='ignore' / 'warn' to report only."
            )
            if on_failure == "raise":
                raise QPSolveError(msg, info, counts, idx)
            warnings.warn(msg, RuntimeWarning, stacklevel=2)
    if return_info:
        return w, info
    return w
