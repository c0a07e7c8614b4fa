"""Compile and cache the numba kernels once, ahead of the first real run:
``python -m safeplatoon.commands.warmup`` (the Makefile's install step runs it).

The QP solver and the fused safety layer are numba kernels compiled on first use and cached on disk
(``cache=True``: ``__pycache__`` beside their sources, or ``NUMBA_CACHE_DIR``). Without the cache
every process that first solves a QP compiles them (about 25 CPU-seconds), and ``reproduce`` starts
its jobs side by side on every core, so each worker pays it at once. This runs the code paths that
``reproduce`` and the tests compile: the brake scenario under M5 with the paper's CAV barrier and
with the braking-aware one: the QP forward pass, both CAV kernels, the HDV rows and the expansion,
every signature a ``reproduce`` run compiles, and the same again for each controller as a Ray task
receives it (its numpy constants read-only: a signature of their own, which the tests that send
controllers to Ray workers compile); then one differentiated solve (the QP backward pass,
which the tests that differentiate through the solver compile). Nothing is written; the numbers of
later runs do not change (a cached kernel is the compiled kernel).
``benchmarks/first_run.py`` measures a first run with and without it.
"""

from __future__ import annotations

import pickle
import time
from typing import TypeVar

import torch

from ..backends.dispatch import run_backend
from ..config import build_config
from ..evaluation.controllers import make_controller
from ..methods import M5, M5_BRAKING
from ..qp import solve_qp

T = TypeVar("T")

WARM_METHODS = (M5, M5_BRAKING)  # the paper's CAV barrier and the braking-aware one
WARM_STEPS = 300  # [ours] 30 s of the brake scenario: its braking makes QPs hard (every kernel runs)


def as_ray_delivers(obj: T) -> T:
    """``obj`` pickled and loaded with its out-of-band buffers read-only, as a Ray worker gets an
    argument from the object store (numpy arrays then load read-only)."""
    buffers: list[pickle.PickleBuffer] = []
    data = pickle.dumps(obj, protocol=5, buffer_callback=buffers.append)
    return pickle.loads(data, buffers=[b.raw().toreadonly() for b in buffers])


def warm_caches() -> float:
    """Run the kernels' code paths once (module doc); the seconds it took."""
    t0 = time.perf_counter()
    cfg = build_config({"scenario": {"name": "brake"}, "platoon": {"steps": WARM_STEPS}})
    for m in WARM_METHODS:
        ctrl = make_controller(m, cfg, None)
        run_backend(cfg, ctrl, batch_size=1, record=False)
        # the same controller as a Ray task receives it: its numpy constants arrive read-only (Ray's
        # zero-copy deserialisation), a signature of their own for the fused kernels
        run_backend(cfg, as_ray_delivers(ctrl), batch_size=1, record=False)
    # min 1/2 w'Qw + p'w s.t. w_1 + w_2 <= -1 (active at the optimum), differentiated in p
    Q = torch.tensor([[2.0, 0.5], [0.5, 1.0]], dtype=torch.float64).expand(2, 2, 2)
    p = torch.ones(2, 2, dtype=torch.float64, requires_grad=True)
    G = torch.ones(2, 1, 2, dtype=torch.float64)
    h = -torch.ones(2, 1, dtype=torch.float64)
    solve_qp(Q, p, G, h).sum().backward()
    return time.perf_counter() - t0


def main() -> None:
    print(f"safeplatoon: numba kernels compiled and cached ({warm_caches():.1f} s)")


if __name__ == "__main__":
    main()
