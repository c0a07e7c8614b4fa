"""File output without half-written results, and validated loading of torch files.

Files
    Every file is written to a temporary sibling, flushed, fsynced and then renamed over the target
    (``os.replace`` is atomic on POSIX). Created files get the mode ``0o666 & ~umask``, like any
    file the user creates (``tempfile.mkstemp`` alone would give ``0600``). Torch files are
    serialised to memory first (:func:`torch_bytes`), so the bytes depend only on the data: the
    archive inside is always named ``archive`` (``torch.save`` on a path would name it after the
    random temporary file).

Output folders of a command (:func:`staged_output`)
    The command writes everything into a hidden staging folder beside the target
    (``.<name>.staging-<pid>-<token>``); when it is done, the staging folder is published under
    the target's name in one step. **Overwrite rule:** an existing target is replaced as a whole
    (never merged) when it is empty or was published by safeplatoon (it holds the marker file
    :data:`OUTPUT_MARKER`); any other existing folder is refused before any work. On Linux the
    publication is one ``renameat2(RENAME_EXCHANGE)`` (the old and the new folder swap names
    atomically; the old one is then deleted), so at every moment the name holds either the earlier
    complete result or the new complete result. Where the exchange is not supported (other
    systems or file systems) the old folder is first renamed aside (``.<name>.old-<pid>-<token>``)
    and the new one renamed into place: between those two renames the name is briefly absent;
    a run killed in that window leaves the earlier result under the aside name, and the next
    :func:`staged_output` on that target renames it back. An exception or ``KeyboardInterrupt``
    removes the staging folder and leaves the target untouched; the staging folder of a run
    killed outright (SIGKILL) is removed by the next :func:`staged_output` on the same target.

Run folders of ``train`` (:func:`safeplatoon.marl.mappo.prepare_run_dir`) follow another rule: the
folder is live (a checkpoint every few updates, ``--resume``), each file in it is atomic, and a
completion marker written last tells a finished run from an interrupted one.
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import io
import json
import math
import os
import shutil
import sys
import tempfile
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

from .config import ConfigError

OUTPUT_MARKER = ".safeplatoon-output"  # written last into every published output folder
_STAGING = "staging"
_ASIDE = "old"
_umask_lock = threading.Lock()
_active: set[str] = set()  # staging folders of this process that are in use


def _umask() -> int:
    with _umask_lock:
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


@contextmanager
def _atomic_target(path: str | Path, suffix: str) -> Iterator[tuple[Path, int]]:
    """A temporary sibling of ``path`` (yielded with its open descriptor); on success it is
    renamed onto ``path``, on any error it is removed and ``path`` is left untouched. The file
    gets the mode ``0o666 & ~umask``."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=suffix, dir=target.parent)
    try:
        os.fchmod(fd, 0o666 & ~_umask())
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


def write_bytes(path: str | Path, data: bytes) -> None:
    """Atomically write ``data`` to ``path``."""
    with atomic_open(path, "wb") as fh:
        fh.write(data)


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
    (e.g. ``fig.savefig``): it writes a temp file that is then renamed. Not for ``torch.save``,
    which names the archive after the file: use :func:`save_torch_file`."""
    with _atomic_target(path, Path(path).suffix) as (tmp, fd):
        os.close(fd)
        writer(str(tmp))
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())


# ------------------------------------------------------------------------------ torch files
def find_nonfinite(obj: Any, prefix: str = "") -> str | None:
    """Dotted key of the first floating-point tensor in ``obj`` (nested dicts / lists / tuples)
    that holds a NaN or an infinity; ``None`` if there is none. Python floats are not checked
    (log rows may hold NaN for "no episode ended")."""
    import torch

    if isinstance(obj, torch.Tensor):
        if (obj.is_floating_point() or obj.is_complex()) and not bool(torch.isfinite(obj).all()):
            return prefix or "<tensor>"
        return None
    if isinstance(obj, dict):
        items: Any = obj.items()
    elif isinstance(obj, list | tuple):
        items = enumerate(obj)
    else:
        return None
    for k, v in items:
        bad = find_nonfinite(v, f"{prefix}.{k}" if prefix else str(k))
        if bad is not None:
            return bad
    return None


def _canonical(obj: Any, tuples: dict[Any, tuple[Any, ...]]) -> Any:
    """A copy of the containers of ``obj`` whose pickle does not depend on object identity.

    Pickle writes an object that occurs twice once and then a reference to it, so two equal
    states can pickle differently: e.g. the same key string shared by all rows of a fresh log, but
    separate objects in rows loaded from a checkpoint. Here every ``str`` is interned and equal
    tuples are one object, while dicts and lists are rebuilt (never shared); tensors and other
    leaves are kept as they are (torch writes a tensor's data once per storage)."""
    if type(obj) is str:
        return sys.intern(obj)
    if isinstance(obj, dict):
        cls = OrderedDict if isinstance(obj, OrderedDict) else dict  # (module state dicts are ordered)
        return cls((_canonical(k, tuples), _canonical(v, tuples)) for k, v in obj.items())
    if isinstance(obj, list):
        return [_canonical(v, tuples) for v in obj]
    if type(obj) is tuple:
        t = tuple(_canonical(v, tuples) for v in obj)
        try:
            return tuples.setdefault(t, t)
        except TypeError:  # unhashable content
            return t
    return obj


def torch_bytes(obj: Any) -> bytes:
    """``torch.save(obj)`` into memory (the archive inside is always named ``archive``), after
    :func:`_canonical`: equal data gives the same bytes, however its objects were made."""
    import torch

    buf = io.BytesIO()
    torch.save(_canonical(obj, {}), buf)
    return buf.getvalue()


def save_torch_file(path: str | Path, obj: Any) -> None:
    """Write ``obj`` atomically with deterministic bytes (:func:`torch_bytes`); refuse (ValueError,
    before anything is written) data holding a non-finite tensor."""
    bad = find_nonfinite(obj)
    if bad is not None:
        raise ValueError(f"refusing to write {str(path)!r}: tensor {bad!r} is not finite")
    write_bytes(path, torch_bytes(obj))


def load_torch_file(path: str | Path, field: str = "checkpoint") -> Any:
    """``torch.load(..., weights_only=True)`` of a safeplatoon file, refusing a missing, unreadable
    or non-finite one (NaN / inf in any tensor) with one :class:`~safeplatoon.config.ConfigError`
    line naming ``field``, the file and, for a non-finite tensor, its key."""
    import torch

    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"field '{field}': file {str(p)!r} does not exist")
    try:
        data = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for corrupt files
        raise ConfigError(
            f"field '{field}': {str(p)!r} is not a readable checkpoint ({type(exc).__name__})"
        ) from None
    bad = find_nonfinite(data)
    if bad is not None:
        raise ConfigError(f"field '{field}': {str(p)!r} holds a non-finite tensor (NaN or inf) at {bad!r}")
    return data


# ------------------------------------------------------------------------------ folders
def _reason(exc: OSError) -> str:
    return exc.strerror or type(exc).__name__


def _probe(folder: Path) -> None:
    """Create and remove a file in ``folder`` (raises OSError if that is impossible)."""
    fd, name = tempfile.mkstemp(prefix=".safeplatoon-probe-", dir=folder)
    os.close(fd)
    os.unlink(name)


def check_output_folder(path: str | Path, field: str = "out") -> Path:
    """Check, before any work, that ``path`` can be written as a folder; returns it as a Path.

    Refused with one :class:`~safeplatoon.config.ConfigError` line: an empty path; a path that
    exists and is not a folder; a parent that is a file; a place where no file can be created
    (read-only folder, ``/proc``). Writability is tested by creating and removing a probe file in
    the nearest existing folder on the way to ``path`` (the folder itself if it exists, else its
    parent or the nearest existing ancestor); nothing else is created, so a later refusal leaves
    no trace.
    """

    if str(path) == "":
        raise ConfigError(f"field '{field}': empty path; allowed: a folder path")
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ConfigError(f"field '{field}': {str(p)!r} exists and is not a folder")
    probe = p if p.is_dir() else Path(os.path.abspath(p)).parent
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        raise ConfigError(f"field '{field}': cannot create {str(p)!r}: {str(probe)!r} is not a folder")
    try:
        _probe(probe)
    except OSError as exc:
        raise ConfigError(f"field '{field}': cannot write into {str(probe)!r} ({_reason(exc)})") from None
    return p


def _target(path: str | Path) -> Path:
    """Absolute target path; a symbolic link is followed (its target folder is replaced)."""
    p = Path(os.path.abspath(path))
    return Path(os.path.realpath(p)) if p.is_symlink() else p


def check_staged_output(path: str | Path, field: str = "out") -> Path:
    """:func:`check_output_folder` plus the overwrite rule of :func:`staged_output` (an existing
    non-empty folder must hold :data:`OUTPUT_MARKER`; the current folder and its ancestors and
    mount points are refused). Returns the absolute target path. Creates nothing."""

    check_output_folder(path, field)
    t = _target(path)
    if t.parent.is_dir():  # the staging folder and the rename live in the parent
        try:
            _probe(t.parent)
        except OSError as exc:
            raise ConfigError(
                f"field '{field}': cannot write into {str(t.parent)!r} ({_reason(exc)})"
            ) from None
    if t.is_dir():
        cwd = Path.cwd().resolve()
        if t.resolve() == cwd or t.resolve() in cwd.parents:
            raise ConfigError(f"field '{field}': {str(path)!r} is the current folder or holds it; "
                              "allowed: a new folder or an earlier result folder")
        if os.path.ismount(t):
            raise ConfigError(f"field '{field}': {str(path)!r} is a mount point; allowed: a folder inside it")
        if any(True for _ in t.iterdir()) and not (t / OUTPUT_MARKER).is_file():
            raise ConfigError(
                f"field '{field}': {str(path)!r} is a non-empty folder that safeplatoon did not write; "
                "allowed: a new or empty folder, or an earlier result (it is replaced as a whole)"
            )
    return t


def _sibling(target: Path, kind: str) -> Path:
    return target.with_name(f".{target.name}.{kind}-{os.getpid()}-{os.urandom(4).hex()}")


def _owner_alive(name: str) -> bool:
    try:
        pid = int(name.rsplit("-", 2)[-2])
    except (ValueError, IndexError):
        return False
    if pid == os.getpid():
        return False  # our own: not active (checked before), so left over
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_stale(target: str | Path) -> list[Path]:
    """Remove the staging folders beside ``target`` left by runs that are no longer alive, and
    put back an earlier result that a killed run had moved aside (``target`` absent); returns the
    paths removed or restored."""
    t = _target(target)
    parent = t.parent
    if not parent.is_dir():
        return []
    done: list[Path] = []
    for kind in (_ASIDE, _STAGING):  # restore an aside result before anything else
        for p in sorted(parent.glob(f".{t.name}.{kind}-*-*")):
            if str(p) in _active or _owner_alive(p.name):
                continue
            if kind == _ASIDE and not t.exists() and (p / OUTPUT_MARKER).is_file():
                os.rename(p, t)
            else:
                shutil.rmtree(p, ignore_errors=True)
            done.append(p)
    return done


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap the names ``a`` and ``b`` (Linux ``renameat2``); False if unsupported."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    r = fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE)
    if r == 0:
        return True
    e = ctypes.get_errno()
    if e in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(e, os.strerror(e), str(b))


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _publish(staging: Path, target: Path) -> None:
    """Give ``staging`` the name ``target`` (replacing an existing folder as a whole)."""
    if not target.exists():
        os.rename(staging, target)
    elif _exchange(staging, target):
        shutil.rmtree(staging, ignore_errors=True)  # now holds the earlier result
    else:
        aside = _sibling(target, _ASIDE)
        os.rename(target, aside)
        try:
            os.rename(staging, target)
        except BaseException:
            os.rename(aside, target)
            raise
        shutil.rmtree(aside, ignore_errors=True)
    _fsync_dir(target.parent)


@contextmanager
def staged_output(out: str | Path, field: str = "out") -> Iterator[Path]:
    """Yield a fresh staging folder for a command's whole output; publish it as ``out`` on success.

    See the module docstring for the rule. Refusals (:func:`check_staged_output`) are one-line
    ConfigErrors raised before anything is created. On entry, staging folders that killed runs
    left beside ``out`` are removed (:func:`clean_stale`) and missing parents are created. On an
    exception (``KeyboardInterrupt`` included) the staging folder is removed and ``out`` is left as
    it was. The marker :data:`OUTPUT_MARKER` is written into the folder last, just before it is
    published.
    """
    target = check_staged_output(out, field)
    clean_stale(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = _sibling(target, _STAGING)
    os.mkdir(staging)  # mode 0o777 & ~umask
    _active.add(str(staging))
    try:
        yield staging
        with atomic_open(staging / OUTPUT_MARKER) as fh:
            fh.write("written by safeplatoon; the folder is replaced as a whole by the next run\n")
        _fsync_dir(staging)
        _publish(staging, target)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    finally:
        _active.discard(str(staging))


# ------------------------------------------------------------------------------ folder lock
LOCK_FILE = ".safeplatoon-lock"  # held in a run folder while its one writer runs (folder_lock)


def _refuse_locked(folder: Path, fd: int, field: str) -> ConfigError:
    try:
        holder = os.pread(fd, 32, 0).decode("ascii", "replace").strip() or "unknown"
    except OSError:
        holder = "unknown"
    return ConfigError(
        f"field '{field}': {str(folder)!r} is being written by another process (pid {holder}); "
        f"wait for it to end, or use another --{field.replace('_', '-')}"
    )


@contextmanager
def folder_lock(folder: str | Path, field: str = "out") -> Iterator[Path]:
    """Hold the one-writer lock of ``folder`` (created if missing) for the block.

    The lock is an exclusive ``flock`` on ``folder/`` :data:`LOCK_FILE`: the kernel releases it
    when the holder ends in any way (SIGKILL included), so a lock is never left stale. A second
    writer (another process, or a second block of this one) is refused at once, not queued: one
    :class:`~safeplatoon.config.ConfigError` line naming ``field`` and the holder's pid. The file
    holds the holder's pid while it runs and is removed when the block ends (a killed holder
    leaves it behind, unlocked, for the next writer to take)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK_FILE
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            err = _refuse_locked(folder, fd, field)
            os.close(fd)
            raise err from None
        try:  # the holder before us may have removed the file (and another made a new one)
            if os.stat(path).st_ino == os.fstat(fd).st_ino:
                break
        except FileNotFoundError:
            pass
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield folder
    finally:
        try:
            os.unlink(path)  # while still locked: a writer waiting on this file sees it gone
        except FileNotFoundError:
            pass
        os.close(fd)


def check_unlocked(folder: str | Path, field: str = "out") -> None:
    """Refuse (as :func:`folder_lock` would) a ``folder`` whose lock another writer holds now;
    creates and changes nothing."""
    path = Path(folder) / LOCK_FILE
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    except OSError:
        return  # no lock file: no writer
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        raise _refuse_locked(Path(folder), fd, field) from None
    finally:
        os.close(fd)
