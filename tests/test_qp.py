"""Tests of safeplatoon.qp: exactness against independent references, gradients, KKT
residuals, infeasibility, dtypes, degenerate rows, validation and a hypothesis property."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from safeplatoon.qp import (
    STATUS_INACCURATE,
    STATUS_INFEASIBLE,
    STATUS_MAX_ITER,
    STATUS_NOT_CONVEX,
    STATUS_OPTIMAL,
    QPSolveError,
    QPStatus,
    solve_qp,
)
from safeplatoon.qp import layer as qp_layer
from safeplatoon.qp import reference as ref

HAS_QUADPROG = importlib.util.find_spec("quadprog") is not None
EXACT = 1e-8


def _solve(batch: ref.QPBatch, **kw):
    return solve_qp(batch.Q, batch.p, batch.G, batch.h, return_info=True, **kw)


def _max_err(a: torch.Tensor | np.ndarray, b: torch.Tensor | np.ndarray) -> float:
    a = a.detach().numpy() if isinstance(a, torch.Tensor) else a
    b = b.detach().numpy() if isinstance(b, torch.Tensor) else b
    return float(np.max(np.abs(a - b))) if a.size else 0.0


def _kkt(batch: ref.QPBatch, w: torch.Tensor, lam: torch.Tensor) -> dict[str, float]:
    """KKT residuals recomputed here in torch, independently of the kernel's own."""
    B = w.shape[0]
    Q = batch.Q.expand(B, *batch.Q.shape[-2:])
    G = batch.G.expand(B, *batch.G.shape[-2:])
    Gw = torch.einsum("bij,bj->bi", G, w)
    return {
        "stationarity": float(
            (torch.einsum("bij,bj->bi", Q, w) + batch.p + torch.einsum("bij,bi->bj", G, lam))
            .abs()
            .max()
        ),
        "primal": float((Gw - batch.h).clamp(min=0).max()),
        "dual": float((-lam).clamp(min=0).max()),
        "complementarity": float((lam * (batch.h - Gw)).abs().max()),
    }


# ------------------------------------------------------------------------------------------
# exactness
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("variant", "seed"), [("paper", 1), ("small", 2)])
def test_structured_matches_enumeration(variant: str, seed: int) -> None:
    batch = ref.random_structured_qps(300, seed, variant=variant)
    w, info = _solve(batch)
    w_ref, lam_ref, feas = ref.solve_enumerate(*batch[:4])
    assert feas.all()
    assert (info.status == STATUS_OPTIMAL).all()
    assert _max_err(w, w_ref) < EXACT
    # non-degenerate: multipliers are unique and must match as well
    assert _max_err(info.lam, lam_ref) < 1e-6
    n_active = (info.lam > 0).sum(1)
    assert int(n_active.max()) >= 3  # the batch exercises several active constraints


@pytest.mark.parametrize(
    ("nz", "nc", "n_active", "diag_Q", "degenerate", "seed"),
    [
        (3, 4, None, True, False, 10),
        (8, 12, None, True, False, 11),
        (8, 12, 8, True, False, 12),  # as many active constraints as variables
        (5, 7, 5, False, False, 13),  # general SPD Q
        (6, 12, None, True, True, 14),  # duplicated / zero / weakly active / redundant rows
        (4, 10, None, False, True, 15),
    ],
)
def test_planted_solutions(
    nz: int, nc: int, n_active: int | None, diag_Q: bool, degenerate: bool, seed: int
) -> None:
    batch = ref.random_planted_qps(
        200, nz, nc, seed, n_active=n_active, diag_Q=diag_Q, degenerate=degenerate
    )
    w, info = _solve(batch)
    assert (info.status == STATUS_OPTIMAL).all()
    assert _max_err(w, batch.w_star) < EXACT
    kkt = _kkt(batch, w, info.lam)
    assert max(kkt.values()) < 1e-9, kkt


@pytest.mark.parametrize(
    ("nz", "nc", "diag_Q", "degenerate", "seed"),
    [(4, 8, True, True, 20), (6, 10, True, True, 21), (5, 9, False, False, 22)],
)
def test_planted_matches_enumeration(
    nz: int, nc: int, diag_Q: bool, degenerate: bool, seed: int
) -> None:
    batch = ref.random_planted_qps(150, nz, nc, seed, diag_Q=diag_Q, degenerate=degenerate)
    w, _ = _solve(batch)
    w_ref, _, feas = ref.solve_enumerate(*batch[:4])
    assert feas.all()
    assert _max_err(w_ref, batch.w_star) < EXACT  # the reference itself is exact
    assert _max_err(w, w_ref) < EXACT


def test_tighter_duplicate_rows_dependent_step() -> None:
    """A copy of an active row with a smaller right-hand side is linearly dependent on the
    working set when it is found violated: exercises the pure dual step and the drop."""
    base = ref.random_planted_qps(100, 5, 6, 30, n_active=3)
    G = torch.cat([base.G, base.G[:, :3]], dim=1)
    h = torch.cat([base.h, base.h[:, :3] - 0.3], dim=1)
    batch = ref.QPBatch(base.Q, base.p, G, h)
    w, info = _solve(batch)
    w_ref, _, feas = ref.solve_enumerate(*batch[:4])
    # tightening can empty the feasible set (here: 1 instance of 100); both must agree on it
    assert feas.sum() >= 95
    assert np.array_equal(feas, (info.status == STATUS_OPTIMAL).numpy())
    assert _max_err(w[feas], w_ref[feas]) < EXACT


def _grid_qps(B: int, nz: int, nc: int, seed: int, kmax: int) -> ref.QPBatch:
    """Feasible QPs with integer rows in [-kmax, kmax]: degenerate vertices everywhere
    (exact duplicates, zero rows, many rows tight at once), Q diagonal in {0.5 .. 2e4}."""
    rng = np.random.default_rng(seed)
    G = rng.integers(-kmax, kmax + 1, size=(B, nc, nz)).astype(np.float64)
    w0 = rng.integers(-4, 5, size=(B, nz)) * 0.5
    h = np.einsum("bij,bj->bi", G, w0) + rng.choice([0.0, 0.0, 0.5, 2.0], size=(B, nc))
    p = rng.integers(-8, 9, size=(B, nz)).astype(np.float64)
    Q = np.zeros((B, nz, nz))
    Q[:, np.arange(nz), np.arange(nz)] = rng.choice([0.5, 1.0, 2.0, 200.0, 2e4], size=(B, nz))
    return ref.QPBatch(*(torch.from_numpy(a) for a in (Q, p, G, h)))


@pytest.mark.parametrize(("B", "nz", "nc", "kmax"), [(3000, 2, 8, 1), (800, 3, 12, 2)])
def test_degenerate_grid_vertices(B: int, nz: int, nc: int, kmax: int) -> None:
    """Rounding must not turn a tight dependent row at a degenerate vertex into a false
    'infeasible' (a bug caught by this family: 0'x = 4e-16 > 0 at x = 0)."""
    batch = _grid_qps(B, nz, nc, 33, kmax)
    w, info = _solve(batch)
    w_ref, _, feas = ref.solve_enumerate(*batch[:4])
    assert feas.all()
    assert (info.status == STATUS_OPTIMAL).all(), torch.bincount(info.status)
    assert _max_err(w, w_ref) < EXACT


def test_zero_padding_rows() -> None:
    """Zero rows 0'w <= c with c >= 0 pad a batch of different sizes without changing it."""
    base = ref.random_planted_qps(50, 4, 5, 31)
    pad_G = torch.zeros(50, 3, 4, dtype=torch.float64)
    pad_h = torch.tensor([0.0, 1.0, 5.0], dtype=torch.float64).expand(50, 3)
    w, info = solve_qp(
        base.Q, base.p, torch.cat([base.G, pad_G], 1), torch.cat([base.h, pad_h], 1),
        return_info=True,
    )
    assert (info.status == STATUS_OPTIMAL).all()
    assert _max_err(w, base.w_star) < EXACT
    assert float(info.lam[:, 5:].abs().max()) == 0.0


def test_inf_rhs_switches_a_row_off() -> None:
    base = ref.random_planted_qps(40, 4, 6, 32)
    h = base.h.clone()
    h[:, 2] = torch.inf
    w, info = solve_qp(base.Q, base.p, base.G, h, return_info=True)
    keep = [0, 1, 3, 4, 5]
    w2 = solve_qp(base.Q, base.p, base.G[:, keep], base.h[:, keep])
    assert (info.status == STATUS_OPTIMAL).all()
    assert _max_err(w, w2) < 1e-12


@pytest.mark.skipif(not HAS_QUADPROG, reason="quadprog not installed (test extra)")
def test_matches_quadprog() -> None:
    for batch in (
        ref.random_structured_qps(200, 40),
        ref.random_planted_qps(200, 8, 12, 41, diag_Q=False),
    ):
        w, _ = _solve(batch)
        w_qp, feas = ref.solve_quadprog(*batch[:4])
        assert feas.all()
        assert _max_err(w, w_qp) < EXACT


def test_matches_scipy_nnls_ldp() -> None:
    """Lawson-Hanson LDP/NNLS: a third, unrelated algorithm (scipy.optimize.nnls)."""
    for batch in (
        ref.random_structured_qps(150, 42, variant="small"),
        ref.random_planted_qps(150, 6, 10, 43),
    ):
        w, _ = _solve(batch)
        w_n, feas = ref.solve_ldp_nnls(*batch[:4])
        assert feas.all()
        assert _max_err(w, w_n) < 1e-7


def test_shared_and_batched_Q_G_agree() -> None:
    batch = ref.random_structured_qps(300, 50, shared=True)
    B = batch.p.shape[0]
    w_shared = solve_qp(batch.Q, batch.p, batch.G, batch.h)
    w_batched = solve_qp(
        batch.Q.expand(B, 8, 8).contiguous(), batch.p, batch.G.expand(B, 10, 8).contiguous(),
        batch.h,
    )
    assert torch.equal(w_shared, w_batched)


def test_parallel_and_serial_paths_agree() -> None:
    batch = ref.random_planted_qps(8 * qp_layer.CHUNK, 6, 9, 51)
    w_all = solve_qp(*batch[:4])  # parallel kernel
    parts = [
        solve_qp(batch.Q[s], batch.p[s], batch.G[s], batch.h[s])  # serial kernel
        for s in torch.split(torch.arange(batch.p.shape[0]), 100)
    ]
    assert torch.equal(w_all, torch.cat(parts))


def test_thread_pool_survives_fork() -> None:
    """A child forked after the pool started (e.g. vectorised-env workers) still solves."""
    import multiprocessing as mp

    if "fork" not in mp.get_all_start_methods():
        pytest.skip("no fork on this platform")
    batch = ref.random_planted_qps(8 * qp_layer.CHUNK, 4, 6, 52)
    w = solve_qp(*batch[:4])  # starts the pool in the parent
    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    proc = ctx.Process(target=_solve_in_child, args=(batch, queue))
    proc.start()
    try:
        w_child = queue.get(timeout=60)
    finally:
        proc.join(timeout=10)
        if proc.is_alive():
            proc.kill()
    assert proc.exitcode == 0
    assert np.array_equal(w_child, w.numpy())


def _solve_in_child(batch: ref.QPBatch, queue: object) -> None:
    queue.put(solve_qp(*batch[:4]).numpy())  # type: ignore[attr-defined]


def test_inplace_modification_before_backward_is_caught() -> None:
    batch = ref.random_planted_qps(4, 3, 4, 53)
    p = batch.p.clone().requires_grad_()
    G = batch.G.clone()
    w = solve_qp(batch.Q, p, G, batch.h)
    G.mul_(2.0)  # the backward pass would silently use the modified G
    with pytest.raises(RuntimeError, match="modified by an inplace operation"):
        w.sum().backward()
    w = solve_qp(batch.Q, p, batch.G, batch.h)
    w.add_(1.0)  # nor may the solution it differentiates at change
    with pytest.raises(RuntimeError, match="modified by an inplace operation"):
        w.sum().backward()


def test_unconstrained_and_empty_batch() -> None:
    Q = torch.diag(torch.tensor([1.0, 2.0, 4.0], dtype=torch.float64))
    p = torch.tensor([[1.0, 1.0, 1.0]], dtype=torch.float64)
    w = solve_qp(Q, p, torch.zeros(0, 3, dtype=torch.float64), torch.zeros(1, 0).double())
    assert torch.allclose(w, torch.tensor([[-1.0, -0.5, -0.25]], dtype=torch.float64))
    w0, info0 = solve_qp(
        Q, p[:0], torch.zeros(2, 3).double(), torch.zeros(0, 2).double(), return_info=True
    )
    assert w0.shape == (0, 3) and info0.status.shape == (0,)


def test_structured_generator_activity() -> None:
    """The benchmark's instances have 0 to 4 active constraints in their bulk."""
    batch = ref.random_structured_qps(2000, 52)
    _, info = _solve(batch)
    n_active = (info.lam > 0).sum(1)
    assert float((n_active <= 4).float().mean()) > 0.95
    assert 0.5 < float(n_active.double().mean()) < 3.0
    small = ref.random_structured_qps(10, 0, variant="small")
    assert small.p.shape == (10, 5) and small.G.shape == (10, 7, 5)


# ------------------------------------------------------------------------------------------
# the split kernels against the frozen pre-split ones (tests/qp_frozen_kernels.py), bit for bit
# ------------------------------------------------------------------------------------------


def _run_kernels(batch: ref.QPBatch, old: bool, max_iter: int = 200, v_seed: int = 0) -> list[np.ndarray]:
    """Forward and backward kernels on one range, called directly (as the layer calls them)."""
    import qp_frozen_kernels as frozen
    from safeplatoon.qp import kernels

    Q, G = (t.numpy() if t.dim() == 3 else t.numpy()[None] for t in (batch.Q, batch.G))
    p, h = batch.p.numpy(), batch.h.numpy()
    B, nz = p.shape
    nc = h.shape[1]
    x, lam, resid = np.empty((B, nz)), np.empty((B, nc)), np.empty((3 if old else 4, B))
    status, iters = np.empty(B, dtype=np.int64), np.empty(B, dtype=np.int64)
    if old:
        frozen.qp_forward(0, B, Q, p, G, h, 1e-12, 1e-10, max_iter, x, lam, status, iters, resid)
    else:
        kernels.qp_forward(0, B, Q, p, G, h, (1e-12, 1e-10, max_iter, 1e-10), (x, lam, status, iters, resid))
    v = np.random.default_rng(v_seed).standard_normal((B, nz))
    gp, gh = np.empty((B, nz)), np.empty((B, nc))
    gG, gQ = np.zeros((G.shape[0], nc, nz)), np.zeros((Q.shape[0], nz, nz))
    if old:
        frozen.qp_backward(0, B, 0, Q, G, x, lam, p, status, v, 1e-10, True, True, gp, gh, gG, gQ)
    else:
        kernels.qp_backward(0, B, 0, Q, p, G, (x, lam, status), v, (1e-10, True, True), (gp, gh, gG, gQ))
    return [x, lam, status, iters, resid[:3], gp, gh, gG, gQ]  # row 3 (scaled residual) is new


def _bitwise_equal(a: np.ndarray, b: np.ndarray) -> bool:
    """Same shape and the same bits (so -0.0 differs from 0.0, and NaN equals itself)."""
    return a.shape == b.shape and a.tobytes() == b.tobytes()


def _nonconvex_and_nonfinite(seed: int) -> ref.QPBatch:
    base = ref.random_planted_qps(40, 4, 6, seed, diag_Q=False)
    Q, p, h = base.Q.clone(), base.p.clone(), base.h.clone()
    Q[3] = -Q[3]  # not convex
    p[5, 1] = torch.nan  # bad input
    h[7, 2] = torch.inf  # a switched-off row
    return ref.QPBatch(Q, p, base.G, h)


@pytest.mark.parametrize(
    "make",
    [
        lambda: ref.random_structured_qps(400, 100),
        lambda: ref.random_structured_qps(300, 101, variant="small", shared=True),
        lambda: ref.random_planted_qps(300, 8, 12, 102, n_active=8),
        lambda: ref.random_planted_qps(300, 6, 12, 103, degenerate=True),
        lambda: ref.random_planted_qps(300, 5, 10, 104, diag_Q=False, degenerate=True),
        lambda: _grid_qps(1500, 2, 8, 105, 1),
        lambda: _grid_qps(600, 3, 12, 106, 2),
        lambda: ref.make_infeasible(ref.random_planted_qps(60, 5, 8, 107), list(range(0, 60, 3))),
        lambda: _nonconvex_and_nonfinite(108),
    ],
)
def test_split_kernels_match_frozen_kernels_bitwise(make) -> None:
    """Every output of the forward and backward kernels (w, lam, status, iterations, residuals,
    all four gradients) has the same bits as the pre-split kernels."""
    batch = make()
    for max_iter in (200, 3):  # 3: the iteration cap hits mid-way on the harder instances
        new = _run_kernels(batch, old=False, max_iter=max_iter)
        old = _run_kernels(batch, old=True, max_iter=max_iter)
        for name, a, b in zip(
            ("x", "lam", "status", "iters", "resid", "gp", "gh", "gG", "gQ"), new, old, strict=True
        ):
            assert _bitwise_equal(a, b), name


# ------------------------------------------------------------------------------------------
# KKT residuals
# ------------------------------------------------------------------------------------------


def test_kkt_residuals() -> None:
    for batch in (
        ref.random_structured_qps(500, 60),
        ref.random_planted_qps(300, 7, 11, 61, diag_Q=False),
        ref.random_planted_qps(300, 5, 12, 62, degenerate=True),
    ):
        w, info = _solve(batch)
        kkt = _kkt(batch, w, info.lam)
        assert max(kkt.values()) < 1e-9, kkt
        # the kernel's own residuals agree with the independent recomputation
        assert float(info.primal_residual.max()) < 1e-9
        assert float(info.dual_residual.max()) < 1e-9
        assert float(info.complementarity.max()) < 1e-9
        assert abs(float(info.dual_residual.max()) - kkt["stationarity"]) < 1e-12
        assert int(info.iterations.min()) >= 0


# ------------------------------------------------------------------------------------------
# gradients
# ------------------------------------------------------------------------------------------


def test_gradcheck_p_G_h() -> None:
    batch = ref.random_planted_qps(4, 5, 7, 70, n_active=3)
    inputs = [t.clone().requires_grad_() for t in (batch.p, batch.G, batch.h)]
    assert torch.autograd.gradcheck(lambda p, G, h: solve_qp(batch.Q, p, G, h), inputs)


def test_gradcheck_general_Q_and_shared() -> None:
    batch = ref.random_planted_qps(3, 4, 6, 71, n_active=2, diag_Q=False)
    inputs = [t.clone().requires_grad_() for t in batch[:4]]
    assert torch.autograd.gradcheck(lambda Q, p, G, h: solve_qp(Q, p, G, h), inputs)
    # shared (nz, nz) Q and (nc, nz) G: gradients are summed over the batch
    s = ref.random_planted_qps(1, 4, 6, 72, n_active=2)
    Q, G = s.Q[0].clone().requires_grad_(), s.G[0].clone().requires_grad_()
    p = torch.cat([s.p, s.p + 0.01, s.p - 0.02]).requires_grad_()
    h = s.h.expand(3, 6).clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda Q, p, G, h: solve_qp(Q, p, G, h), [Q, p, G, h])


def test_gradients_match_autograd_through_explicit_kkt() -> None:
    """At batch size 300 (parallel kernels): our VJP equals torch autograd through the
    equality-constrained KKT solve on the known active set."""
    batch = ref.random_planted_qps(300, 6, 9, 73)
    B, nz = batch.p.shape
    p, G, h = (t.clone().requires_grad_() for t in (batch.p, batch.G, batch.h))
    v = torch.randn(B, nz, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    w, info = solve_qp(batch.Q, p, G, h, return_info=True)
    gp, gG, gh = torch.autograd.grad((w * v).sum(), (p, G, h))
    active = info.lam > 0
    p2, G2, h2 = (t.clone().requires_grad_() for t in (batch.p, batch.G, batch.h))
    loss = torch.zeros((), dtype=torch.float64)
    for b in range(B):
        A = torch.nonzero(active[b]).flatten()
        m = len(A)
        K = torch.zeros(nz + m, nz + m, dtype=torch.float64)
        K[:nz, :nz] = batch.Q[b]
        K[:nz, nz:] = G2[b, A].T
        K[nz:, :nz] = G2[b, A]
        sol = torch.linalg.solve(K, torch.cat([-p2[b], h2[b, A]]))
        loss = loss + (sol[:nz] * v[b]).sum()
    rp, rG, rh = torch.autograd.grad(loss, (p2, G2, h2))
    assert _max_err(gp, rp) < 1e-9
    assert _max_err(gG, rG) < 1e-9
    assert _max_err(gh, rh) < 1e-9
    assert float(gh[~active].abs().max()) == 0.0  # inactive rows: zero gradient for h


# ------------------------------------------------------------------------------------------
# infeasible / failing instances
# ------------------------------------------------------------------------------------------


def test_infeasible_instances() -> None:
    base = ref.random_planted_qps(30, 5, 8, 80)
    bad = [1, 4, 5, 9, 20, 29]
    batch = ref.make_infeasible(base, bad)
    w, info = _solve(batch)
    status = info.status
    assert torch.nonzero(status == STATUS_INFEASIBLE).flatten().tolist() == bad
    good = status == STATUS_OPTIMAL
    assert int(good.sum()) == 30 - len(bad)
    assert torch.isfinite(w).all() and torch.isfinite(info.lam).all()
    assert torch.isfinite(info.primal_residual).all()
    assert float(info.primal_residual[bad].min()) > 0.0  # it says it violates something
    # the independent reference agrees on which instances are infeasible
    _, _, feas = ref.solve_enumerate(*batch[:4])
    assert np.array_equal(~feas, (status == STATUS_INFEASIBLE).numpy())
    # the feasible ones are untouched by their infeasible neighbours
    assert _max_err(w[good], base.w_star[good]) < EXACT
    # default call raises, saying how many
    with pytest.raises(QPSolveError, match=r"6 of 30 QP instances.*6 infeasible") as exc:
        solve_qp(*batch[:4])
    assert exc.value.num_infeasible == 6 and exc.value.indices == bad
    # report only
    w2 = solve_qp(*batch[:4], on_failure="ignore")
    assert torch.equal(w2, w)
    with pytest.warns(RuntimeWarning, match="6 of 30"):
        solve_qp(*batch[:4], on_failure="warn")
    with pytest.raises(QPSolveError):
        solve_qp(*batch[:4], return_info=True, on_failure="raise")
    # gradients: finite, zero on the infeasible instances
    p, h = batch.p.clone().requires_grad_(), batch.h.clone().requires_grad_()
    w3 = solve_qp(batch.Q, p, batch.G, h, on_failure="ignore")
    w3.sum().backward()
    assert torch.isfinite(p.grad).all() and torch.isfinite(h.grad).all()
    assert float(p.grad[bad].abs().max()) == 0.0 and float(h.grad[bad].abs().max()) == 0.0


def test_zero_row_with_negative_rhs_is_infeasible() -> None:
    Q = torch.eye(2, dtype=torch.float64)
    p = torch.zeros(2, 2, dtype=torch.float64)
    G = torch.tensor([[0.0, 0.0], [1.0, 0.0]], dtype=torch.float64)
    h = torch.tensor([[-1e-3, 1.0], [0.0, 1.0]], dtype=torch.float64)
    w, info = solve_qp(Q, p, G, h, return_info=True)
    assert info.status.tolist() == [STATUS_INFEASIBLE, STATUS_OPTIMAL]
    assert torch.isfinite(w).all()


def test_max_iter_and_not_convex_reported() -> None:
    batch = ref.random_planted_qps(20, 6, 10, 81, n_active=5)
    w, info = _solve(batch, max_iter=2)
    assert (info.status == STATUS_MAX_ITER).all() and torch.isfinite(w).all()
    with pytest.raises(QPSolveError, match="max-iter"):
        solve_qp(*batch[:4], max_iter=2)
    Q = torch.diag(torch.tensor([1.0, -1.0], dtype=torch.float64))
    p = torch.ones(3, 2, dtype=torch.float64)
    G = torch.ones(1, 2, dtype=torch.float64)
    h = torch.ones(3, 1, dtype=torch.float64)
    w, info = solve_qp(Q, p, G, h, return_info=True)
    assert (info.status == STATUS_NOT_CONVEX).all() and torch.equal(w, torch.zeros(3, 2).double())
    with pytest.raises(QPSolveError, match="not-convex"):
        solve_qp(Q, p, G, h)
    assert int(QPStatus.INFEASIBLE) == STATUS_INFEASIBLE


# ------------------------------------------------------------------------------------------
# dtypes and validation
# ------------------------------------------------------------------------------------------


def test_float32_inputs() -> None:
    batch = ref.random_structured_qps(400, 90)
    args32 = [t.float().requires_grad_(i > 0) for i, t in enumerate(batch[:4])]
    w32, info = solve_qp(*args32, return_info=True)
    assert w32.dtype == torch.float32 and info.lam.dtype == torch.float32
    w64 = solve_qp(*[t.detach().double() for t in args32])  # same (rounded) data in float64
    assert torch.allclose(w32.double(), w64, rtol=1e-6, atol=1e-6)
    assert _max_err(w32.double(), solve_qp(*batch[:4])) < 1e-4
    w32.sum().backward()
    assert args32[1].grad.dtype == torch.float32 and torch.isfinite(args32[3].grad).all()


def test_validation_errors() -> None:
    Q = torch.eye(3, dtype=torch.float64)
    p = torch.zeros(4, 3, dtype=torch.float64)
    G = torch.ones(2, 3, dtype=torch.float64)
    h = torch.ones(4, 2, dtype=torch.float64)
    solve_qp(Q, p, G, h)
    cases = [
        ((Q[:2], p, G, h), r"Q must have shape \(nz, nz\) = \(3, 3\)"),
        ((Q.expand(5, 3, 3), p, G, h), r"Q must have shape .*\(B, nz, nz\) = \(4, 3, 3\)"),
        ((Q, p[0], G, h), r"p must have shape \(B, nz\)"),
        ((Q, p, G[:, :2], h), r"G must have shape \(nc, nz\) = \(2, 3\)"),
        ((Q, p, G.expand(3, 2, 3), h), r"G must have shape .*\(B, nc, nz\) = \(4, 2, 3\)"),
        ((Q, p, G, h[:3]), r"h must have shape \(B, nc\) = \(4, nc\)"),
        ((Q, p, G, h[:, :1]), r"G must have shape \(nc, nz\) = \(1, 3\)"),
        ((Q, p.float(), G, h), "must share one dtype"),
        ((Q, p.long(), G, h), "p must be float32 or float64"),
        ((Q.half(), p, G, h), "Q must be float32 or float64"),
    ]
    for args, msg in cases:
        with pytest.raises(ValueError, match=msg):
            solve_qp(*args)
    with pytest.raises(TypeError, match=r"G must be a torch\.Tensor"):
        solve_qp(Q, p, G.numpy(), h)
    bad_p = p.clone()
    bad_p[2, 1] = torch.nan
    with pytest.raises(ValueError, match=r"p contains NaN or inf \(instances 2\)"):
        solve_qp(Q, bad_p, G, h)
    bad_h = h.clone()
    bad_h[1, 0] = -torch.inf
    with pytest.raises(ValueError, match="h contains NaN or -inf"):
        solve_qp(Q, p, G, bad_h)
    with pytest.raises(ValueError, match="on_failure"):
        solve_qp(Q, p, G, h, on_failure="explode")  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("kw", "msg"),
    [
        ({"tol": float("nan")}, r"tol must be a finite number > 0, got nan"),
        ({"tol": float("inf")}, r"tol must be a finite number > 0, got inf"),
        ({"tol": 0.0}, r"tol must be a finite number > 0, got 0\.0"),
        ({"tol": -1.0}, r"tol must be a finite number > 0, got -1\.0"),
        ({"tol": "1e-9"}, r"tol must be a finite number > 0, got '1e-9'"),
        ({"dep_tol": float("nan")}, r"dep_tol must be a finite number > 0, got nan"),
        ({"dep_tol": float("inf")}, r"dep_tol must be a finite number > 0, got inf"),
        ({"dep_tol": 0.0}, r"dep_tol must be a finite number > 0"),
        ({"kkt_tol": float("nan")}, r"kkt_tol must be a finite number > 0, got nan"),
        ({"kkt_tol": -1e-9}, r"kkt_tol must be a finite number > 0"),
        ({"active_tol": -1.0}, r"active_tol must be a finite number >= 0, got -1\.0"),
        ({"active_tol": float("inf")}, r"active_tol must be a finite number >= 0, got inf"),
        ({"max_iter": -5}, r"max_iter must be None or an integer in \[1, 2\*\*62\], got -5"),
        ({"max_iter": 0}, r"max_iter must be None or an integer in \[1, 2\*\*62\], got 0"),
        ({"max_iter": 1.5}, r"max_iter must be None or an integer .*, got 1\.5"),
        ({"max_iter": True}, r"max_iter must be None or an integer .*, got True"),
        ({"max_iter": 2**70}, r"max_iter must be None or an integer .*, got 1180591620717411303424"),
    ],
)
def test_bad_settings_refused_before_any_work(
    kw: dict[str, object], msg: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Each bad setting is refused with one line naming it and its range, before the kernel
    runs (today nan/inf tol returned OPTIMAL with a violated row, nan dep_tol a false
    'infeasible', max_iter = -5 was accepted)."""
    batch = ref.random_planted_qps(4, 3, 4, 110, n_active=2)

    def no_kernel(*args: object) -> None:
        raise AssertionError("the kernel ran")

    monkeypatch.setattr(qp_layer.kernels, "qp_forward", no_kernel)
    with pytest.raises(ValueError, match=msg) as exc:
        solve_qp(*batch[:4], **kw)
    assert "\n" not in str(exc.value)


def test_good_settings_accepted() -> None:
    batch = ref.random_planted_qps(20, 4, 6, 111, n_active=3)
    good = ({"tol": 1e-9, "dep_tol": 1e-8}, {"max_iter": np.int64(50)}, {"active_tol": 0.0}, {"kkt_tol": 1})
    for kw in good:
        w, info = _solve(batch, **kw)
        assert (info.status == STATUS_OPTIMAL).all() and _max_err(w, batch.w_star) < EXACT


def _badly_scaled() -> dict[str, ref.QPBatch]:
    d = torch.float64
    eye = torch.eye(2, dtype=d)
    half = torch.full((1, 2), 0.5, dtype=d)
    return {
        "p = -1e16": ref.QPBatch(eye, torch.full((1, 2), -1e16, dtype=d), eye, half),
        "Q = 1e-20 I": ref.QPBatch(1e-20 * eye, torch.full((1, 2), -1.0, dtype=d), eye, half),
    }


@pytest.mark.parametrize("name", ["p = -1e16", "Q = 1e-20 I"])
def test_badly_scaled_instances_are_not_optimal(name: str) -> None:
    """min 1/2 w'Qw + p'w s.t. w <= 0.5 has w* = (0.5, 0.5) (exact rational reference); the
    method's point is w = 0 with complementarity lam * 0.5 (5e15 for p = -1e16): INACCURATE,
    and raise mode raises."""
    batch = _badly_scaled()[name]
    w_ex, feas = ref.solve_exact_rational(*(t.numpy()[0] if t.dim() == 2 and t.shape[0] == 1 else t.numpy()
                                           for t in batch[:4]))
    assert feas and np.array_equal(w_ex, [0.5, 0.5])
    w, info = _solve(batch)
    assert info.status.tolist() == [STATUS_INACCURATE]
    assert _max_err(w[0], w_ex) > 0.1  # the flag is deserved: w is wrong
    assert float(info.scaled_residual[0]) > 1e-3
    assert float(info.complementarity[0]) > 0.1
    with pytest.raises(QPSolveError, match=r"1 of 1 QP instances were not solved \(1 inaccurate") as exc:
        solve_qp(*batch[:4])
    assert exc.value.num_inaccurate == 1 and exc.value.indices == [0]
    assert int(QPStatus.INACCURATE) == STATUS_INACCURATE
    # no gradient through an untrusted point
    p = batch.p.clone().requires_grad_()
    solve_qp(batch.Q, p, batch.G, batch.h, on_failure="ignore").sum().backward()
    assert float(p.grad.abs().max()) == 0.0


def _scaled_residual(batch: ref.QPBatch, w: torch.Tensor, lam: torch.Tensor) -> np.ndarray:
    """QPInfo.scaled_residual recomputed in numpy (rows with finite h; no all-zero h here)."""
    B = w.shape[0]
    Q = batch.Q.expand(B, *batch.Q.shape[-2:]).numpy()
    G = batch.G.expand(B, *batch.G.shape[-2:]).numpy()
    p, h, wn, ln = batch.p.numpy(), batch.h.numpy(), w.numpy(), lam.numpy()
    GW = G * wn[:, None, :]
    v = GW.sum(2) - h
    c = np.abs(h).max(1) + np.abs(GW).sum(2).max(1)
    primal = np.maximum(v.max(1), 0.0) / c
    comp = np.abs(ln * v).max(1) / np.maximum(ln.max(1) * c, 1e-300)
    terms = np.concatenate([p[:, :, None], Q * wn[:, None, :], G.transpose(0, 2, 1) * ln[:, None, :]], 2)
    stat = np.abs(terms.sum(2)).max(1) / np.abs(terms).sum(2).max(1)
    return np.maximum(np.maximum(primal, comp), stat)


@st.composite
def well_scaled_qps(draw: st.DrawFn) -> ref.QPBatch:
    """Random continuous instances, entries of order 1: Q diagonal in [0.5, 20], G and p
    normal-ish, h = G w0 + slack with slack in [0, 2] (feasible, often several rows active)."""
    nz = draw(st.integers(1, 6))
    nc = draw(st.integers(1, 8))
    B = draw(st.integers(1, 6))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    G = rng.standard_normal((B, nc, nz))
    h = np.einsum("bij,bj->bi", G, rng.standard_normal((B, nz))) + rng.uniform(0, 2, (B, nc))
    Q = np.zeros((B, nz, nz))
    Q[:, np.arange(nz), np.arange(nz)] = rng.uniform(0.5, 20.0, (B, nz))
    p = 5.0 * rng.standard_normal((B, nz))
    return ref.QPBatch(*(torch.from_numpy(a) for a in (Q, p, G, h)))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(well_scaled_qps())
def test_property_optimal_means_small_scaled_residuals(batch: ref.QPBatch) -> None:
    """Well-scaled instances are all OPTIMAL, their scaled residual (the kernel's, and an
    independent recomputation) is tiny and w matches the enumeration reference."""
    w, info = _solve(batch)
    assert (info.status == STATUS_OPTIMAL).all()
    assert float(info.scaled_residual.max()) <= 1e-10
    assert float(_scaled_residual(batch, w, info.lam).max()) <= 1e-12
    assert abs(float(info.scaled_residual.max()) - float(_scaled_residual(batch, w, info.lam).max())) < 1e-14
    w_ref, _, feas = ref.solve_enumerate(*batch[:4])
    assert feas.all()
    assert _max_err(w, w_ref) < EXACT * (1.0 + float(np.abs(w_ref).max()))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    well_scaled_qps(),
    st.sampled_from(["Q", "p", "G", "h"]),
    st.integers(-12, 12).map(lambda k: 10.0**k),
)
def test_property_optimal_is_exact_at_any_scale(batch: ref.QPBatch, which: str, factor: float) -> None:
    """One of Q, p, G, h scaled by 1e-12 .. 1e12: whatever is reported OPTIMAL is within 1e-8
    (relative) of the exact rational-arithmetic solution; the rest is INACCURATE, never a
    silently wrong OPTIMAL."""
    data = batch._replace(**{which: getattr(batch, which) * factor})
    w, info = _solve(data)
    status = info.status.numpy()
    assert set(status.tolist()) <= {STATUS_OPTIMAL, STATUS_INACCURATE}
    for b in np.flatnonzero(status == STATUS_OPTIMAL):
        w_ex, feas = ref.solve_exact_rational(*(t[b].numpy() for t in data[:4]))
        assert feas
        den = max(float(np.abs(w_ex).max()), 1e-300)
        assert float(np.abs(w[b].numpy() - w_ex).max()) / den <= 1e-8


# ------------------------------------------------------------------------------------------
# property test
# ------------------------------------------------------------------------------------------


@st.composite
def feasible_qps(draw: st.DrawFn) -> ref.QPBatch:
    """Feasible instances on a coarse grid (entries multiples of 0.5): exact duplicates,
    zero rows, dependent rows and weakly active constraints occur often."""
    nz = draw(st.integers(1, 8))
    nc = draw(st.integers(0, 12))
    B = draw(st.integers(1, 4))
    grid = st.integers(-4, 4).map(lambda k: 0.5 * k)
    G = np.array(draw(st.lists(grid, min_size=B * nc * nz, max_size=B * nc * nz)))
    w0 = np.array(draw(st.lists(grid, min_size=B * nz, max_size=B * nz)))
    slack = np.array(
        draw(st.lists(st.sampled_from([0.0, 0.0, 0.5, 2.0]), min_size=B * nc, max_size=B * nc))
    )
    p = np.array(draw(st.lists(st.integers(-8, 8), min_size=B * nz, max_size=B * nz)))
    qd = np.array(draw(st.lists(st.sampled_from([0.5, 1.0, 2.0, 200.0]), min_size=nz, max_size=nz)))
    G = G.reshape(B, nc, nz)
    h = np.einsum("bij,bj->bi", G, w0.reshape(B, nz)) + slack.reshape(B, nc)
    return ref.QPBatch(
        torch.from_numpy(np.diag(qd)),
        torch.from_numpy(p.reshape(B, nz).astype(np.float64)),
        torch.from_numpy(G),
        torch.from_numpy(h),
    )


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(feasible_qps())
def test_property_feasible_and_exact(batch: ref.QPBatch) -> None:
    w, info = _solve(batch)
    assert (info.status == STATUS_OPTIMAL).all()
    scale = 1.0 + float(batch.h.abs().max()) if batch.h.numel() else 1.0
    assert float(info.primal_residual.max()) <= 1e-10 * scale
    w_ref, _, feas = ref.solve_enumerate(*batch[:4])
    assert feas.all()
    assert _max_err(w, w_ref) < EXACT * (1.0 + float(np.abs(w_ref).max()))


# ------------------------------------------------------------------------------------------
# benchmark script (ours only: the peers are an optional extra)
# ------------------------------------------------------------------------------------------


def test_benchmark_script_runs(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import sys
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "qp_layer.py"
    spec = importlib.util.spec_from_file_location("qp_layer_bench", path)
    assert spec is not None and spec.loader is not None
    bench = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, bench)  # dataclasses look their module up
    spec.loader.exec_module(bench)
    argv = ["--batches", "1,300", "--variants", "small", "--peers", "ours", "--min-time", "0.01"]
    assert bench.main(argv) == 0
    out = capsys.readouterr().out
    import re

    assert re.search(r"\| small +\| +300 \| ours +\|", out) and "0/300" in out
    assert "raises QPSolveError" in out
