"""The one home for Ray: a session (:func:`ray_session`) and a task map with progress (:func:`map_tasks`).

Everything in the package that runs work on more than one process goes through here; nothing
else imports ``ray`` (and nothing writes its own process pool). Ray is imported when a session
starts, so importing this module costs nothing.

- :func:`ray_session` starts a local Ray on this machine's cores (``address=None``) or joins a
  running cluster (``address="HOST:PORT"`` or ``"auto"``: the cluster recipe is in the README,
  ``ray start --head`` on one machine, ``ray start --address HOST:6379`` on the others). Quiet:
  no dashboard, warnings-only logging, worker output not forwarded to the driver (a training
  task's progress bar would interleave with the map's), no usage-stats prompt, a small object
  store (the tasks here exchange file paths and small dicts, not arrays), and workers at the
  driver's own priority (:data:`WORKER_NICENESS`; Ray's default nices them to 15).
- :func:`map_tasks` runs ``fn(*args)`` for every ``args`` in a list, each as one Ray task, and
  shows done / running / queued with an ETA (:func:`safeplatoon.progress.progress_bar`).

Every task first applies the package's thread settings in its worker (:mod:`safeplatoon.threads`:
one torch intra-op thread unless ``SAFEPLATOON_TORCH_THREADS`` says otherwise, numba's workqueue
layer, passive OpenMP waiting) and sizes the QP solver's pool to the task's CPUs
(``num_cpus_per_task``, rounded down, at least 1) instead of the machine's cores, so that tasks
side by side do not each start a pool as large as the machine (training sets its own count inside,
``mappo.threads``). PyTorch with two intra-op threads collapses ~10x when another
process shares the cores, and a Ray worker is exactly such a process. The driver's
``SAFEPLATOON_TORCH_THREADS`` (when set) is passed on to the workers of a local session.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, TypeVar

from . import threads
from .config import ConfigError
from .progress import progress_bar

R = TypeVar("R")

# [ours] object store of a local session: the tasks pass paths and small dicts (Ray's minimum
# is 75 MiB); a cluster's store is sized by its own `ray start`.
OBJECT_STORE_BYTES = 128 * 1024**2
# Environment every worker of a local session gets (the package's thread policy, no prompts).
_WORKER_ENV_KEYS = ("SAFEPLATOON_TORCH_THREADS", "NUMBA_THREADING_LAYER", "OMP_WAIT_POLICY")
POLL_S = 0.5  # [ours] seconds between progress refreshes while tasks run
# [ours] niceness of a local session's workers. Ray's default, 15, lets any other process on the
# machine take the cores first: measured on 2 cores beside one busy process, `reproduce` took 349 s
# on 2 niced workers against 295 s in one plain process. The workers do the user's own work, so
# they run at the driver's priority (0: Ray adds nothing).
WORKER_NICENESS = 0


@dataclass(frozen=True)
class RaySession:
    """What :func:`ray_session` started or joined: ``address`` (``None``: a local Ray started
    here) and the cluster's CPU count when the session began."""

    address: str | None
    num_cpus: int


def check_address(address: str | None) -> str | None:
    """``None``, ``"auto"`` or ``HOST:PORT`` (also ``ray://HOST:PORT``); anything else is one
    :class:`~safeplatoon.config.ConfigError` line naming ``address`` (checked before Ray starts)."""
    if address is None:
        return None
    a = address.strip()
    if a == "auto":
        return a
    host, sep, port = a.removeprefix("ray://").rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(
            f"field 'address': got {address!r}; allowed: HOST:PORT of a running Ray head "
            "(e.g. 10.0.0.1:6379, as `ray start --head` prints), ray://HOST:PORT or auto"
        )
    return a


def _worker_env() -> dict[str, str]:
    env = {"RAY_USAGE_STATS_ENABLED": "0"}
    env.update({k: os.environ[k] for k in _WORKER_ENV_KEYS if k in os.environ})
    env.setdefault(threads.ENV_TORCH_THREADS, str(threads.DEFAULT_TORCH_THREADS))
    return env


@contextmanager
def ray_session(address: str | None = None, num_cpus: int | None = None) -> Iterator[RaySession]:
    """A Ray session for the block; shut down on exit (also on an error or Ctrl-C).

    ``address=None``: a local Ray on ``num_cpus`` CPUs (default: this machine's cores); otherwise
    join the cluster at ``address`` (``num_cpus`` must then be ``None``: the cluster's machines
    declared their CPUs at ``ray start``). Inside an already initialised Ray (a caller's own
    session) the block runs in it and leaves it alone.
    """
    address = check_address(address)
    if num_cpus is not None and (address is not None or num_cpus < 1):
        raise ConfigError(
            f"field 'num_cpus': got {num_cpus!r}; allowed: a positive integer for a local session, "
            "none when joining a cluster (--address)"
        )
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import ray

    if ray.is_initialized():
        yield RaySession(address, int(ray.cluster_resources().get("CPU", 0)))
        return
    kw: dict[str, Any] = {
        "include_dashboard": False,
        "log_to_driver": False,
        "logging_level": logging.WARNING,
        "configure_logging": True,
    }
    if address is None:
        env = _worker_env()
        kw.update(num_cpus=num_cpus or os.cpu_count() or 1, object_store_memory=OBJECT_STORE_BYTES,
                  runtime_env={"env_vars": env}, _system_config={"worker_niceness": WORKER_NICENESS})
    else:
        kw["address"] = address
    try:
        ray.init(**kw)
    except ConnectionError as exc:
        raise ConfigError(f"field 'address': cannot join the Ray cluster at {address!r}: {exc}") from None
    try:
        yield RaySession(address, int(ray.cluster_resources().get("CPU", 0)))
    finally:
        ray.shutdown()


def _run_task(fn: Callable[..., R], args: tuple[Any, ...], kwargs: dict[str, Any], solver_threads: int) -> R:
    """Body of every task: the package's thread settings in this worker, the QP solver's pool sized
    to the task's CPUs (``solver_threads``), then ``fn``."""
    threads.set_environment_defaults()
    threads.apply()
    threads.set_solver_threads(solver_threads)
    return fn(*args, **kwargs)


class TaskError(RuntimeError):
    """A task of :func:`map_tasks` failed: ``index`` of its arguments, ``cause`` the exception
    the task raised (``str(err)`` is one line)."""

    def __init__(self, index: int, cause: BaseException) -> None:
        super().__init__(f"task {index} failed: {type(cause).__name__}: {cause}".replace("\n", " "))
        self.index, self.cause = index, cause


def _cause(exc: BaseException) -> BaseException:
    cause = getattr(exc, "cause", None)
    return cause if isinstance(cause, BaseException) else exc


def map_tasks(
    fn: Callable[..., R],
    args_list: Sequence[tuple[Any, ...]],
    *,
    desc: str,
    num_cpus_per_task: float = 1,
    kwargs_list: Sequence[dict[str, Any]] | None = None,
    on_result: Callable[[int, R], None] | None = None,
    return_exceptions: bool = False,
    progress: bool | None = None,
) -> list[R | BaseException]:
    """``[fn(*args) for args in args_list]``, each call one Ray task, in the session of the caller
    (a :func:`ray_session` block, or a local one started just for this call).

    ``fn`` and its arguments must be picklable (a module-level function). Results come back in
    the order of ``args_list``; ``on_result(i, result)`` is called in the driver as each task
    finishes (in completion order), e.g. to write a summary as runs end. A failing task: with
    ``return_exceptions`` its exception takes its place in the list and the others go on;
    otherwise the tasks still queued are cancelled and :class:`TaskError` is raised. Ctrl-C
    cancels every unfinished task. The bar (``progress``: ``None`` = the package policy) shows
    ``done/total`` with the rate and ETA of finished tasks, and ``running`` / ``queued`` counts:
    running is the unfinished tasks the cluster's CPUs can hold at once, ``floor(CPUs /
    num_cpus_per_task)``, the rest are queued.
    """
    if num_cpus_per_task <= 0:
        raise ConfigError(f"field 'num_cpus_per_task': got {num_cpus_per_task!r}; allowed: > 0")
    kws = list(kwargs_list) if kwargs_list is not None else [{} for _ in args_list]
    if len(kws) != len(args_list):
        raise ConfigError("field 'kwargs_list': must have one entry per args_list entry")
    if not args_list:
        return []
    import ray

    if not ray.is_initialized():
        with ray_session():
            return map_tasks(fn, args_list, desc=desc, num_cpus_per_task=num_cpus_per_task,
                             kwargs_list=kws, on_result=on_result, return_exceptions=return_exceptions,
                             progress=progress)
    remote = ray.remote(num_cpus=num_cpus_per_task, max_retries=0)(_run_task)
    solver = max(1, int(num_cpus_per_task))  # a 1-CPU task's QP pool: 1 thread, not the machine's cores
    refs = [remote.remote(fn, tuple(a), dict(k), solver) for a, k in zip(args_list, kws, strict=True)]
    index = {r.hex(): i for i, r in enumerate(refs)}
    results: list[Any] = [None] * len(refs)
    pending = list(refs)
    slots = max(1, int(ray.cluster_resources().get("CPU", 1) // num_cpus_per_task))
    bar = progress_bar(len(refs), desc, unit="task", force=progress)
    t0 = time.perf_counter()
    try:
        while pending:
            running = min(len(pending), slots)
            bar.set_postfix(running=running, queued=len(pending) - running, refresh=True)
            ready, pending = ray.wait(pending, num_returns=1, timeout=POLL_S)
            for r in ready:
                i = index[r.hex()]
                try:
                    res = ray.get(r)
                except ray.exceptions.RayError as exc:
                    cause = _cause(exc)
                    if not return_exceptions:
                        for p in pending:
                            ray.cancel(p, force=True)
                        raise TaskError(i, cause) from cause
                    res = cause
                results[i] = res
                if on_result is not None:
                    on_result(i, res)
                bar.update(1)
    except KeyboardInterrupt:
        for p in pending:
            ray.cancel(p, force=True)
        raise
    finally:
        bar.set_postfix(running=0, queued=0, wall=f"{time.perf_counter() - t0:.0f}s", refresh=True)
        bar.close()
    return results
