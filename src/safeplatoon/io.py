"""Atomic file output: a result or checkpoint is either complete or absent, never half-written.

Everything is written to a temporary file in the destination folder, flushed, fsynced and then
renamed over the target (``os.replace`` is atomic on POSIX).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

from .config import ConfigError


@contextmanager
def _atomic_target(path: str | Path, suffix: str) -> Iterator[tuple[Path, int]]:
    """A temporary sibling of ``path`` (yielded with its open descriptor); on success it is
    renamed onto ``path``, on any error it is removed and ``path`` is left untouched."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=suffix, dir=target.parent)
    try:
        yield Path(tmp), fd
        os.replace(tmp, target)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


@contextmanager
def atomic_open(path: str | Path, mode: str = "w") -> Iterator[IO[Any]]:
    """Open a temporary sibling of ``path`` for writing; rename it onto ``path`` on success."""
    with _atomic_target(path, ".tmp") as (_, fd):
        with os.fdopen(fd, mode, **({} if "b" in mode else {"encoding": "utf-8", "newline": ""})) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())


def _clean(obj: Any) -> Any:
    """JSON-safe copy: non-finite floats become ``None`` (JSON has no NaN/inf)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    return obj


def write_json(path: str | Path, obj: Any) -> None:
    with atomic_open(path) as fh:
        json.dump(_clean(obj), fh, indent=2, sort_keys=False, allow_nan=False)
        fh.write("\n")


def write_with(path: str | Path, writer: Callable[[str], None]) -> None:
    """Atomically produce ``path`` with a library writer that takes a file name
    (e.g. ``torch.save``, ``fig.savefig``): it writes a temp file that is then renamed."""
    with _atomic_target(path, Path(path).suffix) as (tmp, fd):
        os.close(fd)
        writer(str(tmp))
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())


def check_output_folder(path: str | Path) -> Path:
    """The ``--out`` folder as a Path; refused (one ConfigError line) if it exists as a file."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ConfigError(f"field 'out': {str(p)!r} exists and is not a folder")
    return p


def load_torch_file(path: str | Path, field: str = "checkpoint") -> Any:
    """``torch.load(..., weights_only=True)`` of a safeplatoon file, refusing a missing or
    unreadable one with one :class:`~safeplatoon.config.ConfigError` line naming ``field``."""
    import torch

    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"field '{field}': file {str(p)!r} does not exist")
    try:
        return torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for corrupt files
        raise ConfigError(
            f"field '{field}': {str(p)!r} is not a readable checkpoint ({type(exc).__name__})"
        ) from None
