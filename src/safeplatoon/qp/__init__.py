r"""Batched, exact, differentiable convex QP solver (generic; knows nothing of vehicles).

For every instance ``b`` of a batch, :func:`solve_qp` returns

    w_b = argmin_w  1/2 w'Q_b w + p_b'w   subject to   G_b w <= h_b

with ``Q_b`` symmetric positive definite, and backpropagates to ``p``, ``G``, ``h`` (and
``Q``) by implicit differentiation of the KKT conditions at the solution (OptNet, Amos &
Kolter 2017).  It is the inner layer of the CBF safety filter, which solves one small QP per
(environment, vehicle) at every simulation step and in every PPO minibatch.

Algorithm and why
-----------------
The sizes are tiny and fixed — 3 to 8 variables, 4 to 12 constraints, diagonal ``Q`` — and
the batches are huge (up to 2e5 instances per call).  That calls for an *exact, finite*
method per instance, run in compiled code across instances, not for a batched iterative one:

* **Forward: Goldfarb-Idnani dual active-set method** (Goldfarb & Idnani 1983; the method
  behind ``quadprog``, implemented here from the paper).  It starts at the unconstrained
  minimum ``-Q^{-1}p``, repeatedly adds the most violated constraint (dropping any whose
  multiplier would turn negative), and stops after finitely many steps — typically
  ``#active + 1`` scans of the ``nc`` rows, each ``O(nc nz)`` — at the exact solution:
  active constraints hold with equality by construction, so the answer agrees with an
  exact reference to rounding (``1e-12`` measured), with no tolerance to tune.  It keeps a
  factorisation ``J = L^{-T} P`` of the working set updated by Givens rotations (numerically
  stable at the ``Q`` conditioning of the safety layer, diagonal ``2 .. 2e4``), it needs no
  feasible starting point, and it *proves* infeasibility (a violated row that is a
  non-negative combination of active rows with no multiplier to release) instead of
  returning garbage.  Degenerate data — duplicated rows, zero padding rows, rows linearly
  dependent on the active ones, weakly active rows, more rows than variables — are handled
  by the dependence test of the add step.
* Interior-point and operator-splitting methods (qpth's batched PDIPM, diffcp/SCS behind
  cvxpylayers) are inexact at their default settings (here up to 0.1 to 1 absolute error on
  a few instances in 10^4 for qpth, 1e-2 typical for SCS), need tens of iterations each with a
  dense ``(nz + nc)``-sized factorisation, and at these sizes run two to three orders of
  magnitude slower on a CPU.  Moreau's dual active-set solver (the closest peer) is exact as
  well, but 10-25x slower here fwd+bwd (``benchmarks/qp_layer.py``).
* **Backward: one equality-constrained KKT solve per instance** on the final active set,
  ``[Q G_A'; G_A 0]``, done through ``W = L^{-1} G_A'`` and a Householder QR of ``W``
  (no normal equations): ``O(nz^2 |A|)`` per instance.  The formulas and their derivation
  are in :func:`safeplatoon.qp.kernels.qp_backward`.

Both passes are numba ``@njit(cache=True, nogil=True)`` kernels over a range of instances;
:mod:`safeplatoon.qp.layer` splits a batch into ``numba.get_num_threads()`` contiguous
ranges run by a small thread pool (the kernels release the GIL).  A thread pool rather than
``prange`` keeps the first-call compile at a few seconds (a ``parallel=True`` kernel more
than doubles it) and does not put a second OpenMP pool next to torch's.  Everything is
computed in float64; float32 inputs get float32 outputs.

Public API
----------
:func:`solve_qp`, :class:`QPInfo`, :class:`QPStatus` and the ``STATUS_*`` constants,
:class:`QPSolveError`.  Independent references and problem generators used by the tests and
the benchmark live in :mod:`safeplatoon.qp.reference`.
"""

from .layer import (
    STATUS_INACCURATE,
    STATUS_INFEASIBLE,
    STATUS_MAX_ITER,
    STATUS_NOT_CONVEX,
    STATUS_OPTIMAL,
    QPInfo,
    QPSolveError,
    QPStatus,
    solve_qp,
)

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
