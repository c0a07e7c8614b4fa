"""Thread settings of the whole package, in one place, applied when ``safeplatoon`` is imported.

The tensors here are small (platoons x vehicles) and the QP solver runs its own thread pool, so
extra intra-op threads only compete for the cores. Measured on the 2-core machine with one other
job beside it (``benchmarks/sim_throughput.py``, B = 100,000): 20.4M vehicle-steps/s with one
torch thread, 2.3M with torch's default of two. So, on ``import safeplatoon``:

- torch gets :data:`DEFAULT_TORCH_THREADS` (1) intra-op threads, or ``SAFEPLATOON_TORCH_THREADS``
  (a positive integer) when set (:func:`apply`);
- ``NUMBA_THREADING_LAYER=workqueue`` unless set: numba's default OpenMP layer shares libgomp with
  torch, and launching it resets torch's thread count to the core count (measured: small torch ops
  ~1000x slower on a busy 2-core machine). The QP kernels do not use numba's parallel layer;
- ``OMP_WAIT_POLICY=PASSIVE`` unless set: spinning OpenMP workers steal the cores the QP solver
  needs (measured 3x slower QP at B = 10,000). OpenMP reads it when torch loads, so it only takes
  effect when ``safeplatoon`` is imported before ``torch`` (the CLI does; import it first in
  scripts too).

Computations whose results must not depend on the machine (training, calibration) run under
:func:`limited` with the thread count their config section records (``mappo.threads``,
``conformal.threads``); a Ray task's solver pool gets the task's CPUs (:func:`set_solver_threads`).
Nothing else in the package sets thread counts.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager

ENV_TORCH_THREADS = "SAFEPLATOON_TORCH_THREADS"
DEFAULT_TORCH_THREADS = 1  # [ours] see the module docstring for the measurement


def set_environment_defaults() -> None:
    """``NUMBA_THREADING_LAYER`` and ``OMP_WAIT_POLICY`` defaults (a user's own setting wins)."""
    os.environ.setdefault("NUMBA_THREADING_LAYER", "workqueue")
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def torch_threads_from_env() -> int:
    """``SAFEPLATOON_TORCH_THREADS`` (default 1); anything but a positive integer raises
    :class:`ValueError` with one line naming the variable."""
    raw = os.environ.get(ENV_TORCH_THREADS, str(DEFAULT_TORCH_THREADS)).strip()
    if not raw.isdigit() or int(raw) < 1:
        raise ValueError(f"field '{ENV_TORCH_THREADS}': got {raw!r}; allowed: a positive integer")
    return int(raw)


def apply() -> int:
    """Set torch's intra-op threads from the environment; returns the count. A bad
    ``SAFEPLATOON_TORCH_THREADS`` keeps the default here (an import should not fail) and is
    refused by :func:`check`, which the CLI and :func:`limited` call before any work."""
    import torch

    try:
        n = torch_threads_from_env()
    except ValueError:
        n = DEFAULT_TORCH_THREADS
    torch.set_num_threads(n)
    return n


def check() -> None:
    """Raise :class:`ValueError` (one line) if ``SAFEPLATOON_TORCH_THREADS`` is malformed."""
    torch_threads_from_env()


@contextmanager
def limited(threads: int) -> Iterator[None]:
    """``threads`` torch intra-op threads and numba QP-pool threads inside the block; restored.
    Refuses a malformed ``SAFEPLATOON_TORCH_THREADS`` first (:func:`check`)."""
    import numba
    import torch

    check()
    old_torch, old_numba = torch.get_num_threads(), numba.get_num_threads()
    torch.set_num_threads(threads)
    set_solver_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(old_torch)
        numba.set_num_threads(old_numba)


def set_solver_threads(n: int) -> None:
    """Threads of the QP solver's pool (numba's thread count) from now on: ``n``, within 1 and
    numba's maximum (a Ray task's CPUs, :mod:`safeplatoon.runtime.distributed`). Results do not depend on it
    (each QP is solved on its own); only the time does."""
    import numba

    numba.set_num_threads(max(1, min(int(n), numba.config.NUMBA_NUM_THREADS)))


def describe() -> str:
    """One line: the thread settings in effect (the benchmarks print it)."""
    import numba
    import torch

    return (
        f"threads: torch {torch.get_num_threads()}, numba {numba.get_num_threads()} "
        f"(layer {os.environ.get('NUMBA_THREADING_LAYER')}), "
        f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}"
    )
