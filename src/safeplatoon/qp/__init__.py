"""Placeholder; full docstring below."""
from .layer import (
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
    "STATUS_INFEASIBLE",
    "STATUS_MAX_ITER",
    "STATUS_NOT_CONVEX",
    "STATUS_OPTIMAL",
    "QPInfo",
    "QPSolveError",
    "QPStatus",
    "solve_qp",
]
