"""The job runner of the report: independent calls, in this process or as Ray tasks.

A :class:`Job` is a module-level function of the plan (and its own arguments) that returns a
typed result; no job reads another's result, so they run in any order and on any worker.
:func:`run_local` runs a list of calls one after the other in this process (``workers = 1``) or
as Ray tasks over ``workers`` local processes (:func:`safeplatoon.runtime.distributed.map_tasks`, in the
order given: the caller sorts them longest first). Either way the results are the same and come
back in order; a call's own error is raised as itself, not in Ray's wrapper.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

from ..runtime.distributed import (  # Ray itself loads only when a session starts
    TaskError,
    map_tasks,
    ray_session,
)
from ..runtime.progress import progress_bar

P = TypeVar("P")


@dataclass(frozen=True)
class Job(Generic[P]):
    """One job: its ``name`` (the key of its result and of its timing), the function, called as
    ``fn(plan, *args)``, and the arguments after the plan."""

    name: str
    fn: Callable[..., object]
    args: tuple[object, ...] = ()


def default_workers() -> int:
    """This machine's cores (at least 1)."""
    return max(1, os.cpu_count() or 1)


def _timed(fn: Callable[..., Any], *args: Any) -> tuple[Any, float]:
    """``fn(*args)`` and its seconds, wherever it runs."""
    t0 = time.perf_counter()
    res = fn(*args)
    return res, round(time.perf_counter() - t0, 2)


def run_local(
    calls: Sequence[tuple[Callable[..., Any], tuple[Any, ...]]], workers: int, desc: str
) -> list[tuple[Any, float]]:
    """``[(fn(*args), seconds) for fn, args in calls]``: with ``workers > 1`` each call a Ray task
    on a local Ray of ``min(workers, calls)`` CPUs, otherwise in this process, in order (a bar
    ``desc`` over the calls). A call's own error is raised as itself (one line for a
    :class:`~safeplatoon.config.ConfigError`), not in Ray's wrapper. Serves :func:`run_jobs` and
    the trainings of ``reproduce --retrain``."""
    if workers <= 1 or len(calls) <= 1:
        out = []
        bar = progress_bar(len(calls), desc, unit="task")
        try:
            for fn, args in calls:
                out.append(_timed(fn, *args))
                bar.update()
        finally:
            bar.close()
        return out
    try:
        with ray_session(num_cpus=min(workers, len(calls))):
            res = map_tasks(_timed, [(fn, *args) for fn, args in calls], desc=desc)
    except TaskError as exc:
        raise exc.cause from None
    return res  # type: ignore[return-value]


def run_jobs(plan: P, workers: int, todo: Sequence[Job[P]]) -> dict[str, tuple[Any, float]]:
    """``{job name: (result, seconds)}`` of every job of ``todo`` on ``plan``, in the order given
    (:func:`run_local`: Ray tasks with ``workers > 1``, otherwise in this process)."""
    res = run_local([(j.fn, (plan, *j.args)) for j in todo], workers, "reproduce")
    return {j.name: r for j, r in zip(todo, res, strict=True)}
