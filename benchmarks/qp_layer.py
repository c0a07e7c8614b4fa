"""Forward+backward throughput and exactness of ``safeplatoon.qp.solve_qp`` against peers.

Problems: the paper-sized cooperative-CBF QPs of
:func:`safeplatoon.qp.reference.random_structured_qps` (``paper``: nz = 8, nc = 10;
``small``: nz = 5, nc = 7).  For every batch size ``B`` and every solver one call is

    w = solver(p, G, h);  dl/d(p, G, h) = autograd.grad(sum(w * weights))

timed end to end (data conversion and autograd included; the peers' one-off construction is
not).  Solvers are timed round-robin so that a shared machine's noise hits them alike, and the
median call is reported.  Exactness is measured against active-set enumeration
(:func:`safeplatoon.qp.reference.solve_enumerate`) on all instances, or on a random subset of
``--ref-max`` of them for huge ``B``; for ours the KKT residuals of *every* instance are also
reported.  Finally each solver is handed a few infeasible instances, and what it returns is
described.

Peers (optional ``bench`` extra; each is skipped with "not installed" when missing):

* ``qpth`` (Amos & Kolter's batched primal-dual interior point, default settings),
* ``cvxpylayers`` (default backend: diffcp),
* ``moreau`` (``moreau.torch.Solver``; for these sizes its default picks its dual active-set
  solver).

Usage::

    python benchmarks/qp_layer.py                       # B = 1, 100, 1000, 10000, 100000
    python benchmarks/qp_layer.py --batches 1,100 --variants small --peers ours,moreau
    python benchmarks/qp_layer.py --compare-old --batches 100,1000,10000   # kernels vs frozen

``--scale-sweep`` measures the scale range where the solver is exact: it multiplies one of
``Q``, ``p``, ``G``, ``h`` of small random instances by ``10^k`` (``k = -12 .. 12``) and compares
``w`` with an exact rational-arithmetic reference (``reference.solve_exact_rational``): per
cell the share reported OPTIMAL, their largest relative error, and how many OPTIMAL answers
are off by more than 1e-8 relative (the residual check should leave none).

``--compare-old`` times today's kernels (:mod:`safeplatoon.qp.kernels`) against the frozen
pre-split copy ``tests/qp_frozen_kernels.py``, back to back on the same data and the same thread
pool (``safeplatoon.qp.layer._run``), forward and backward separately, and prints new/old ratios
of the median and of the fastest call (below 1: the new kernels are faster; the minimum is the
least disturbed by other processes on a shared machine).

Note: torch's OpenMP threads busy-wait after each parallel torch op, and on a small machine
that steals CPU from the numba kernels that run next (here up to 3x at B = 10,000);
``OMP_WAIT_POLICY=PASSIVE`` in the environment avoids it.  The header prints the setting.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import os
import statistics
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numba
import numpy as np
import torch

from safeplatoon.qp import QPSolveError, solve_qp
from safeplatoon.qp.reference import (
    QPBatch,
    make_infeasible,
    random_structured_qps,
    solve_enumerate,
    solve_exact_rational,
)

Solve = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
WRONG = 1e-6
EXACT = 1e-8


# ------------------------------------------------------------------------------------------
# solvers
# ------------------------------------------------------------------------------------------


class Peer:
    """A solver adapter: ``build(Q, nz, nc, B)`` returns ``solve(p, G, h) -> w``."""

    name = "?"
    module = ""

    def missing(self) -> str | None:
        if self.module and importlib.util.find_spec(self.module) is None:
            return "not installed"
        return None

    def build(self, Q: torch.Tensor, nz: int, nc: int, B: int) -> Solve:
        raise NotImplementedError

    def status_note(self) -> str:
        return ""


class Ours(Peer):
    name = "ours"

    def build(self, Q: torch.Tensor, nz: int, nc: int, B: int) -> Solve:
        return lambda p, G, h: solve_qp(Q, p, G, h)


class Qpth(Peer):
    name = "qpth"
    module = "qpth"

    def build(self, Q: torch.Tensor, nz: int, nc: int, B: int) -> Solve:
        from qpth.qp import QPFunction

        fn = QPFunction(verbose=-1)
        e = torch.empty(0, dtype=torch.float64)
        return lambda p, G, h: fn(Q, p, G, h, e, e)


class CvxpyLayers(Peer):
    name = "cvxpylayers"
    module = "cvxpylayers"

    def __init__(self) -> None:
        self._layers: dict[tuple[int, int], Any] = {}

    def build(self, Q: torch.Tensor, nz: int, nc: int, B: int) -> Solve:
        if (nz, nc) not in self._layers:
            import cvxpy as cp
            from cvxpylayers.torch import CvxpyLayer

            w = cp.Variable(nz)
            p = cp.Parameter(nz)
            G = cp.Parameter((nc, nz))
            h = cp.Parameter(nc)
            obj = 0.5 * cp.quad_form(w, Q.numpy()) + p @ w
            prob = cp.Problem(cp.Minimize(obj), [G @ w <= h])
            self._layers[nz, nc] = CvxpyLayer(prob, parameters=[p, G, h], variables=[w])
        layer = self._layers[nz, nc]
        return lambda p, G, h: layer(p, G, h)[0]


class Moreau(Peer):
    name = "moreau"
    module = "moreau"

    def __init__(self) -> None:
        self._solver: Any = None

    def build(self, Q: torch.Tensor, nz: int, nc: int, B: int) -> Solve:
        import moreau
        import moreau.torch as mt

        diag = torch.diagonal(Q).clone()
        settings = moreau.Settings(batch_size=B, device="cpu")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            solver = mt.Solver(
                nz, nc,
                torch.arange(nz + 1), torch.arange(nz),  # P: diagonal CSR
                torch.arange(0, nz * nc + 1, nz), torch.arange(nz).repeat(nc),  # A: dense CSR
                cones=moreau.Cones(num_nonneg_cones=nc), settings=settings,
            )
        self._solver = solver

        def solve(p: torch.Tensor, G: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
            n = p.shape[0]
            return solver.solve(diag.expand(n, nz), G.reshape(n, nz * nc), p, h).x

        return solve

    def status_note(self) -> str:
        info = self._solver.info if self._solver is not None else None
        if info is None:
            return ""
        return "status " + ",".join(str(s) for s in info.status)


PEERS: dict[str, type[Peer]] = {
    "ours": Ours, "qpth": Qpth, "cvxpylayers": CvxpyLayers, "moreau": Moreau
}


# ------------------------------------------------------------------------------------------
# measurement
# ------------------------------------------------------------------------------------------


@dataclass
class Row:
    variant: str
    B: int
    solver: str
    qps: float | None = None
    seconds: float | None = None
    reps: int = 0
    max_err: float | None = None
    n_wrong: int | None = None
    n_checked: int = 0
    note: str = ""
    extra: dict[str, float] = field(default_factory=dict)


def fwd_bwd(solve: Solve, batch: QPBatch, weights: torch.Tensor) -> tuple[float, torch.Tensor]:
    p, G, h = (t.detach().clone().requires_grad_() for t in (batch.p, batch.G, batch.h))
    t0 = time.perf_counter()
    w = solve(p, G, h)
    grads = torch.autograd.grad((w * weights).sum(), (p, G, h), allow_unused=True)
    t1 = time.perf_counter()
    del grads
    return t1 - t0, w.detach()


def reference(batch: QPBatch, idx: np.ndarray, chunk: int = 20000) -> np.ndarray:
    out = []
    for s in range(0, len(idx), chunk):
        sel = torch.from_numpy(idx[s : s + chunk])
        G = batch.G[sel] if batch.G.dim() == 3 else batch.G
        w, _, feas = solve_enumerate(batch.Q, batch.p[sel], G, batch.h[sel])
        assert feas.all(), "structured instances are feasible by construction"
        out.append(w)
    return np.concatenate(out)


def run_variant(
    variant: str, batches: list[int], peers: list[Peer], args: argparse.Namespace
) -> list[Row]:
    rows: list[Row] = []
    est: dict[str, float] = {}  # seconds per instance, from the last measured B
    for B in batches:
        batch = random_structured_qps(B, seed=1000 + B, variant=variant)
        nz, nc = batch.p.shape[1], batch.h.shape[1]
        weights = torch.randn(B, nz, dtype=torch.float64, generator=torch.Generator().manual_seed(B))
        rng = np.random.default_rng(B)
        idx = np.arange(B) if B <= args.ref_max else np.sort(rng.choice(B, args.ref_max, False))
        w_ref = reference(batch, idx)
        active: list[tuple[Peer, Solve, Row]] = []
        for peer in peers:
            row = Row(variant, B, peer.name)
            rows.append(row)
            why = peer.missing()
            if why:
                row.note = why
                continue
            guess = est.get(peer.name, 0.0) * B
            limit = args.cvxpylayers_limit if peer.name == "cvxpylayers" else args.peer_limit
            if peer.name != "ours" and guess > limit:
                row.note = (
                    f"skipped: one call would take ~{guess:.0f} s (> {limit:.0f} s), "
                    f"extrapolated linearly from B={batches[batches.index(B) - 1]:,}"
                )
                continue
            try:
                solve = peer.build(batch.Q, nz, nc, B)
                if guess < 5.0:  # warm-up (JIT, caches), skipped when one call is long anyway
                    fwd_bwd(solve, batch, weights)
            except Exception as exc:
                row.note = f"failed: {type(exc).__name__}: {str(exc)[:60]}"
                continue
            active.append((peer, solve, row))
        times: dict[str, list[float]] = {peer.name: [] for peer, _, _ in active}
        outs: dict[str, torch.Tensor] = {}
        t_start = time.perf_counter()
        for rnd in range(args.max_reps):
            busy = False
            for peer, solve, _ in active:
                tt = times[peer.name]
                if rnd > 0 and (sum(tt) >= args.min_time and len(tt) >= args.min_reps):
                    continue
                if rnd > 0 and tt[0] > args.min_time:  # long calls: one is enough
                    continue
                busy = True
                dt, w = fwd_bwd(solve, batch, weights)
                tt.append(dt)
                outs.setdefault(peer.name, w)
            if not busy or time.perf_counter() - t_start > 20 * args.min_time + 600:
                break
        for peer, _, row in active:
            tt = times[peer.name]
            row.seconds = statistics.median(tt)
            row.reps = len(tt)
            row.qps = B / row.seconds
            est[peer.name] = row.seconds / B
            w = outs[peer.name].numpy()[idx]
            err = np.abs(w - w_ref).max(axis=1)
            err[~np.isfinite(err)] = np.inf
            row.max_err = float(err.max())
            row.n_wrong = int((err > WRONG).sum())
            row.n_checked = len(idx)
            if peer.name == "ours":
                _, info = solve_qp(*batch[:4], return_info=True)
                row.extra = {
                    "kkt_all": float(
                        max(
                            info.primal_residual.max(), info.dual_residual.max(),
                            info.complementarity.max(),
                        )
                    ),
                    "n_exact": int((err <= EXACT).sum()),
                }
        done = ", ".join(
            f"{r.solver} {r.qps:,.0f}/s" for r in rows if r.B == B and r.variant == variant and r.qps
        )
        print(f"  [{variant} B={B}] {done}", file=sys.stderr, flush=True)
    return rows


def probe_infeasible(peers: list[Peer]) -> dict[str, str]:
    """What each solver returns for 4 infeasible instances among 8 (paper variant)."""
    base = random_structured_qps(8, seed=7)
    bad = [1, 3, 5, 7]
    batch = make_infeasible(base, bad)
    nz, nc = batch.p.shape[1], batch.h.shape[1]
    out: dict[str, str] = {}
    for peer in peers:
        if peer.missing():
            out[peer.name] = peer.missing() or ""
            continue
        try:
            solve = peer.build(batch.Q, nz, nc, 8)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                w = solve(batch.p, batch.G, batch.h).detach()
        except Exception as exc:
            msg = str(exc).replace("\n", " ")
            out[peer.name] = f"raises {type(exc).__name__}: {msg[:110]}"
            continue
        G = batch.G
        viol = (torch.einsum("bij,bj->bi", G, w) - batch.h).clamp(min=0).amax(1)
        n_nan = int((~torch.isfinite(w)).any(1).sum())
        desc = (
            f"no error; {n_nan}/4 infeasible rows non-finite; "
            f"max violation on the infeasible {float(viol[bad].nan_to_num(np.inf).max()):.3g}"
        )
        note = peer.status_note()
        out[peer.name] = desc + (f"; {note}" if note else "")
    # ours, in detail
    try:
        solve_qp(*batch[:4])
    except QPSolveError as exc:
        _, info = solve_qp(*batch[:4], return_info=True)
        w = solve_qp(*batch[:4], on_failure="ignore")
        out["ours"] = (
            f"raises QPSolveError ('{str(exc)[:48]}...'); with return_info: status "
            f"{info.status.tolist()} (1 = infeasible), w finite: {bool(torch.isfinite(w).all())}"
        )
    return out


# ------------------------------------------------------------------------------------------
# report
# ------------------------------------------------------------------------------------------


def fmt_table(rows: list[Row]) -> str:
    """A markdown table of the rows."""
    cols = [
        "variant", "B", "solver", "fwd+bwd QP/s", "ours is x faster", "max abs err",
        "wrong > 1e-6", "note",
    ]
    ours = {(r.variant, r.B): r for r in rows if r.solver == "ours"}
    body = []
    for r in rows:
        o = ours.get((r.variant, r.B))
        faster = o is not None and o.qps and r.qps and r.solver != "ours"
        note = r.note
        if r.solver == "ours" and r.extra:
            note = f"max KKT residual over all {r.B}: {r.extra['kkt_all']:.1e}"
        body.append([
            r.variant,
            f"{r.B:,}",
            r.solver,
            f"{r.qps:,.0f}" if r.qps else "-",
            f"{o.qps / r.qps:,.1f}" if faster else "-",  # type: ignore[union-attr,operator]
            f"{r.max_err:.1e}" if r.max_err is not None else "-",
            f"{r.n_wrong}/{r.n_checked}" if r.n_wrong is not None else "-",
            note,
        ])
    width = [max(len(c), *(len(b[i]) for b in body)) for i, c in enumerate(cols[:-1])]
    right = {1, 3, 4, 5, 6}

    def line(cells: list[str]) -> str:
        out = [
            c.rjust(width[i]) if i in right else c.ljust(width[i])
            for i, c in enumerate(cells[:-1])
        ]
        return "| " + " | ".join([*out, cells[-1]]) + " |"

    sep = "|" + "|".join(
        "-" * (w + 1) + ":" if i in right else "-" * (w + 2) for i, w in enumerate(width)
    ) + "|---|"
    return "\n".join([line(cols), sep, *(line(b) for b in body)])


def scale_sweep(n: int, kkt_tol: float, seed: int = 0) -> str:
    """Relative error of OPTIMAL answers when one of Q, p, G, h is scaled by 10^k."""
    from safeplatoon.qp import STATUS_OPTIMAL

    rng = np.random.default_rng(seed)
    nz, nc = 3, 5
    Q = np.zeros((n, nz, nz))
    Q[:, np.arange(nz), np.arange(nz)] = rng.uniform(0.5, 4.0, (n, nz))
    G = rng.standard_normal((n, nc, nz))
    w0 = rng.standard_normal((n, nz))
    h = np.einsum("bij,bj->bi", G, w0) + rng.choice([0.25, 0.5, 1.0], (n, nc))  # w0 strictly feasible
    p = 3.0 * rng.standard_normal((n, nz))
    base = {"Q": Q, "p": p, "G": G, "h": h}
    lines = [
        "| scaled | factor | OPTIMAL | max rel err (OPTIMAL) | OPTIMAL off > 1e-8 | max rel err (others) |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name in base:
        for k in range(-12, 13, 3):
            data = dict(base)
            data[name] = base[name] * 10.0**k
            args = [torch.from_numpy(data[key]) for key in ("Q", "p", "G", "h")]
            w, info = solve_qp(*args, return_info=True, kkt_tol=kkt_tol)
            ok = info.status.numpy() == STATUS_OPTIMAL
            err = np.empty(n)
            for b in range(n):
                w_ex, feas = solve_exact_rational(data["Q"][b], data["p"][b], data["G"][b], data["h"][b])
                assert feas, "instances are feasible by construction"
                den = np.abs(w_ex).max()
                err[b] = np.abs(w[b].numpy() - w_ex).max() / (den if den > 0 else 1.0)
            e_ok = f"{err[ok].max():.1e}" if ok.any() else "-"
            e_bad = f"{err[~ok].max():.1e}" if (~ok).any() else "-"
            n_off = int((err[ok] > 1e-8).sum())
            lines.append(f"| {name} | 1e{k:+d} | {int(ok.sum())}/{n} | {e_ok} | {n_off} | {e_bad} |")
    return "\n".join(lines)


def _frozen_kernels() -> Any:
    """The pre-split kernels, ``tests/qp_frozen_kernels.py``, as a module."""
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "qp_frozen_kernels.py")
    spec = importlib.util.spec_from_file_location("qp_frozen_kernels", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # numba's cache looks the module up by name
    spec.loader.exec_module(mod)
    return mod


def _kernel_calls(frozen: Any, batch: QPBatch, old: bool) -> tuple[float, float, list[np.ndarray]]:
    """One forward and one backward pass of the new (``old=False``) or frozen kernels over the
    layer's thread pool: ``(forward seconds, backward seconds, outputs)``."""
    from safeplatoon.qp import kernels, layer

    # plain numpy copies (no views of torch tensors inside the closures below)
    Q = batch.Q.numpy().copy()[None] if batch.Q.dim() == 2 else batch.Q.numpy().copy()
    G = batch.G.numpy().copy()[None] if batch.G.dim() == 2 else batch.G.numpy().copy()
    p, h = batch.p.numpy().copy(), batch.h.numpy().copy()
    (B, nz), nc = p.shape, h.shape[1]
    v = np.random.default_rng(B).standard_normal((B, nz))
    ranges = layer._ranges(B)
    max_iter = 10 * (nz + nc) + 50
    x, lam, resid = np.empty((B, nz)), np.empty((B, nc)), np.empty((3 if old else 4, B))
    st, it = np.empty(B, dtype=np.int64), np.empty(B, dtype=np.int64)
    gp, gh = np.empty((B, nz)), np.empty((B, nc))
    # gG: one partial sum per range for a shared G, else per instance (as the layer allocates)
    gG = np.zeros((len(ranges) if G.shape[0] == 1 else B, nc, nz))
    gQ = np.zeros((1, nz, nz))  # not needed (need_q = False), as in the safety layer

    def fwd(_: int, lo: int, hi: int) -> None:
        if old:
            frozen.qp_forward(lo, hi, Q, p, G, h, 1e-12, 1e-10, max_iter, x, lam, st, it, resid)
        else:
            kernels.qp_forward(lo, hi, Q, p, G, h, (1e-12, 1e-10, max_iter, 1e-10), (x, lam, st, it, resid))

    def bwd(i: int, lo: int, hi: int) -> None:
        if old:
            frozen.qp_backward(lo, hi, i, Q, G, x, lam, p, st, v, 1e-10, True, False, gp, gh, gG, gQ)
        else:
            sol, opts, grads = (x, lam, st), (1e-10, True, False), (gp, gh, gG, gQ)
            kernels.qp_backward(lo, hi, i, Q, p, G, sol, v, opts, grads)

    t0 = time.perf_counter()
    layer._run(fwd, ranges)
    t1 = time.perf_counter()
    layer._run(bwd, ranges)
    t2 = time.perf_counter()
    return t1 - t0, t2 - t1, [x, lam, st, it, resid[:3], gp, gh, gG]  # row 3: new scaled residual


def compare_old(batches: list[int], variants: list[str], args: argparse.Namespace) -> str:
    """Median forward / backward kernel time, new over frozen, interleaved call by call (the
    order alternates), on the same data and thread pool; the outputs are checked identical."""
    frozen = _frozen_kernels()
    for variant in variants:  # compile (or load from numba's cache) in this thread, B = 1
        for old in (False, True):
            _kernel_calls(frozen, random_structured_qps(1, seed=0, variant=variant), old)
    lines = [
        "| variant | B | median: fwd new/old | bwd new/old | fwd+bwd new/old | min: fwd new/old "
        "| bwd new/old | fwd+bwd new/old | min fwd new (ms) | min bwd new (ms) | calls |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for variant in variants:
        for B in batches:
            batch = random_structured_qps(B, seed=1000 + B, variant=variant)
            times: dict[bool, list[tuple[float, float]]] = {False: [], True: []}
            outs: dict[bool, list[np.ndarray]] = {}
            for rep in range(args.max_reps + 1):
                for old in (False, True) if rep % 2 == 0 else (True, False):
                    tf, tb, outs[old] = _kernel_calls(frozen, batch, old)
                    if rep > 0:  # rep 0 compiles / warms up
                        times[old].append((tf, tb))
                if rep >= args.min_reps and sum(map(sum, times[False])) >= args.min_time:
                    break
            for a, b in zip(outs[False], outs[True], strict=True):
                assert a.tobytes() == b.tobytes(), f"new and frozen kernels disagree at {variant} B={B}"
            cells = []
            for stat in (statistics.median, min):  # min: least disturbed by other processes
                f = {o: stat(t[0] for t in times[o]) for o in times}
                bw = {o: stat(t[1] for t in times[o]) for o in times}
                tot = {o: stat(t[0] + t[1] for t in times[o]) for o in times}
                cells.append(
                    f"{f[False] / f[True]:.3f} | {bw[False] / bw[True]:.3f} | {tot[False] / tot[True]:.3f}"
                )
                if stat is min:
                    cells.append(f"{1e3 * f[False]:.3f} | {1e3 * bw[False]:.3f}")
            lines.append(f"| {variant} | {B:,} | {' | '.join(cells)} | {len(times[False])} |")
            print(f"  [compare-old {variant} B={B}] done", file=sys.stderr, flush=True)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--batches", default="1,100,1000,10000,100000")
    ap.add_argument("--variants", default="paper,small")
    ap.add_argument("--peers", default="ours,qpth,cvxpylayers,moreau")
    ap.add_argument("--min-time", type=float, default=1.0, help="seconds of timing per cell")
    ap.add_argument("--min-reps", type=int, default=3)
    ap.add_argument("--max-reps", type=int, default=200)
    ap.add_argument(
        "--peer-limit", type=float, default=300.0,
        help="skip a peer when one call is extrapolated to take longer (seconds)",
    )
    ap.add_argument(
        "--cvxpylayers-limit", type=float, default=60.0,
        help="the same limit for cvxpylayers (default: a minute)",
    )
    ap.add_argument("--ref-max", type=int, default=20000, help="instances checked per cell")
    ap.add_argument("--json", default="", help="also write the rows to this JSON file")
    ap.add_argument("--torch-threads", type=int, default=0, help="torch.set_num_threads (0: keep)")
    ap.add_argument(
        "--compare-old", action="store_true",
        help="time the kernels against the frozen pre-split copy (tests/qp_frozen_kernels.py) instead",
    )
    ap.add_argument(
        "--scale-sweep", type=int, default=0, metavar="N",
        help="measure exactness on N instances with one of Q, p, G, h scaled by 1e-12 .. 1e12 instead",
    )
    ap.add_argument("--kkt-tol", type=float, default=1e-10, help="solve_qp's kkt_tol for --scale-sweep")
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore", UserWarning)  # peers' chatter (moreau, cvxpy)
    if args.torch_threads:
        torch.set_num_threads(args.torch_threads)
    batches = [int(b) for b in args.batches.split(",")]
    peers = [PEERS[name]() for name in args.peers.split(",")]
    load0 = os.getloadavg()
    print(
        f"# safeplatoon.qp benchmark: {os.cpu_count()} CPUs, numba threads "
        f"{numba.get_num_threads()}, torch threads {torch.get_num_threads()}, "
        f"torch {torch.__version__}, OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')}, "
        f"load average at start {load0[0]:.2f}"
    )
    if args.scale_sweep:
        print(f"# exactness against exact rational arithmetic, {args.scale_sweep} random instances "
              "(nz = 3, nc = 5, Q diagonal in [0.5, 4]) per cell; relative error |w - w*|_inf / |w*|_inf")
        print(scale_sweep(args.scale_sweep, args.kkt_tol))
        return 0
    if args.compare_old:
        print("# new kernels over the frozen pre-split kernels: per-call time ratios of the median and "
              "of the fastest call (< 1: new is faster); outputs checked equal")
        print(compare_old(batches, args.variants.split(","), args))
        load1 = os.getloadavg()
        print(f"# load average at end {load1[0]:.2f} (shared machine: timings are noisy)")
        return 0
    rows: list[Row] = []
    for variant in args.variants.split(","):
        rows += run_variant(variant, batches, peers, args)
    load1 = os.getloadavg()
    print(
        f"# fwd+bwd = forward + autograd.grad w.r.t. p, G, h; median of timed calls; "
        f"exactness vs active-set enumeration on min(B, {args.ref_max}) instances; "
        f"load average at end {load1[0]:.2f} (shared machine: timings are noisy)\n"
    )
    print(fmt_table(rows))
    print("\n# infeasible instances (4 of 8 infeasible, paper variant):")
    for name, desc in probe_infeasible(peers).items():
        print(f"- {name}: {desc}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump([asdict(r) for r in rows], fh, indent=1)
    return 0


if __name__ == "__main__":
    with contextlib.suppress(KeyboardInterrupt):
        sys.exit(main())
