"""One progress policy for every long job (regions, reproduce, calibrate, train).

A tqdm bar with an ETA on stderr when stderr is a terminal; nothing at all otherwise (logs, CI,
pipes, the tests). The environment variable ``SAFEPLATOON_PROGRESS`` overrides the terminal
test: ``1`` always shows bars, ``0`` never does. Bars never touch stdout, so the one-line result
a command prints there stays machine-readable.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from typing import IO

from tqdm import tqdm

from ..config import ConfigError

ENV = "SAFEPLATOON_PROGRESS"


def progress_enabled(force: bool | None = None) -> bool:
    """``force`` if given, else ``SAFEPLATOON_PROGRESS`` (``0`` / ``1``) if set, else whether
    stderr is a terminal."""
    if force is not None:
        return force
    raw = os.environ.get(ENV)
    if raw is None or raw == "":
        return sys.stderr.isatty()
    if raw not in ("0", "1"):
        raise ConfigError(
            f"field '{ENV}': got {raw!r}; allowed: 0, 1 (unset: bars when stderr is a terminal)"
        )
    return raw == "1"


def progress_bar(
    total: int | None,
    desc: str,
    *,
    unit: str = "it",
    initial: int = 0,
    leave: bool = True,
    force: bool | None = None,
    file: IO[str] | None = None,
) -> tqdm:
    """A tqdm bar (count, rate, elapsed and ETA) on ``file`` (default stderr), disabled unless
    :func:`progress_enabled`. A disabled bar prints nothing and its ``update`` is a no-op.
    Nested bars (a rollout inside a ``reproduce`` stage) pass ``leave=False``."""
    return tqdm(
        total=total,
        initial=initial,
        desc=desc,
        unit=unit,
        leave=leave,
        disable=not progress_enabled(force),
        dynamic_ncols=True,
        file=file if file is not None else sys.stderr,
    )


class Laps:
    """Named wall-clock laps of a long job: ``laps("regions")`` records in ``laps.times`` the
    seconds (rounded to 0.01) since the previous lap, or since the ``Laps`` was made."""

    def __init__(self, clock: Callable[[], float] = time.perf_counter) -> None:
        self.times: dict[str, float] = {}
        self._clock = clock
        self._t0 = clock()

    def __call__(self, name: str) -> None:
        now = self._clock()
        self.times[name] = round(now - self._t0, 2)
        self._t0 = now
