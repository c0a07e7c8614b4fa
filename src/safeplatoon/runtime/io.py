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
    A target name longer than :data:`STAGING_STEM_MAX` bytes is shortened in these sibling names
    (its head and a hash of the whole name, :func:`_stem`), so every target name the file system
    allows has room for them.

File-system limits (:func:`check_path_limits`, part of every folder check below)
    Before any work, and before a single ``stat`` of the path (which fails on an over-long one):
    every folder name still to be created fits the file system's ``NAME_MAX``, and the absolute
    path plus :data:`OUTPUT_PATH_RESERVE` bytes for the files a command writes beneath it (and, for
    a staged output, the staging name) fits its ``PATH_MAX`` (``os.pathconf`` of the nearest
    existing folder). A refusal names ``--out`` and the limit; no folder is created.

Inside the package (:func:`check_output_folder`)
    An output folder at or under the installed package's own folder (``safeplatoon/``, its shipped
    ``data/`` with the policies and predictors included) is refused for every command.

Run folders of ``train`` (:func:`safeplatoon.marl.mappo.prepare_run_dir`) follow another rule: the
folder is live (a checkpoint every few updates, ``--resume``), each file in it is atomic, and a
completion marker written last tells a finished run from an interrupted one.
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import hashlib
import io
import json
import math
import os
import re
import shutil
import sys
import tempfile
import threading
import zipfile
from collections import OrderedDict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

from ..config import ConfigError

OUTPUT_MARKER = ".safeplatoon-output"  # written last into every published output folder
_STAGING = "staging"
_ASIDE = "old"
# [ours] bytes of a target's name kept as is in its staging / aside names: with ".", ".staging-",
# a pid (at most 7 digits: Linux's pid_max is at most 2^22), "-" and 8 hex digits a sibling name
# is then at most 226 bytes, within the usual NAME_MAX of 255
STAGING_STEM_MAX = 200
_STEM_HASH = 16  # hex digits of sha256(name) that stand for a shortened name's tail
_SIBLING_TAIL = 1 + 7 + 1 + 8  # "-" pid (<= 7 digits) "-" token (8 hex digits)
# [ours] bytes a command may add beneath its folder: the longest path written inside one is
# sweep's "<method>/seed<k>/tb/events.out.tfevents.<time>.<host>.<pid>.<n>" (about 170 bytes with
# a 64-byte host name, the longest Linux allows; tempfile names are shorter), rounded up to 256
OUTPUT_PATH_RESERVE = 256
_NAME_MAX_DEFAULT = 255  # where os.pathconf cannot tell (POSIX systems: ext4, xfs, tmpfs, ...)
_PATH_MAX_DEFAULT = 4096  # Linux's PATH_MAX, with the terminating NUL
_PACKAGE = Path(__file__).resolve().parents[1]  # the installed package (its data/ holds shipped files)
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


# Written last into a run folder by ``train`` (:func:`safeplatoon.marl.mappo.train`): the run
# finished; it records ``<stem>_sha256`` of the run's torch files (``policy_sha256``, ``checkpoint_sha256``).
RUN_COMPLETE = "complete.json"


def _recorded_sha256(p: Path) -> str | None:
    """The sha256 that a completion record :data:`RUN_COMPLETE` beside ``p`` records for it
    (key ``<stem>_sha256``), or ``None``: no record, none for this file, or a record that is not
    a JSON object (then the per-record CRC-32 check of :func:`load_torch_file` still applies)."""
    rec = p.parent / RUN_COMPLETE
    if not rec.is_file():
        return None
    try:
        data = json.loads(rec.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    want = data.get(f"{p.stem}_sha256") if isinstance(data, dict) else None
    return want if isinstance(want, str) else None


def _damaged_record(data: bytes) -> str | None:
    """Name of the first record of the zip archive ``data`` (the container of every file
    ``torch.save`` writes) whose stored bytes fail the CRC-32 the archive records for them (or
    whose local header contradicts the central directory); ``None`` if every record is intact.
    Raises :class:`zipfile.BadZipFile` (or another error) for data that is not a zip archive."""
    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        for info in zf.infolist():
            try:
                with zf.open(info) as fh:  # reading to the end checks the record's CRC-32
                    while fh.read(1 << 20):
                        pass
            except zipfile.BadZipFile:
                return info.filename
    return None


def load_torch_file(path: str | Path, field: str = "checkpoint") -> Any:
    """``torch.load(..., weights_only=True)`` of a safeplatoon file, refusing a missing, unreadable,
    damaged or non-finite one (NaN / inf in any tensor) with one :class:`~safeplatoon.config.ConfigError`
    line naming ``field``, the file and, for a damaged record or a non-finite tensor, its name.

    Damage is checked before anything is unpickled, on the very bytes that are then loaded (read
    once): ``torch.load`` itself ignores the checksums its zip container stores, so a flipped byte
    inside a weight tensor would load silently. Two checks:

    - every file: the CRC-32 the zip container records for each of its records (weights, pickle,
      headers' names), verified with :mod:`zipfile`. It needs nothing beside the file, so it covers
      the shipped policies and predictors (their bytes unchanged), the files ``calibrate`` writes
      and any copied file; CRC-32 detects every error burst up to 32 bits, so every flipped byte.
    - a file of a finished ``train`` run (a :data:`RUN_COMPLETE` beside it recording its sha256):
      also that sha256, over the whole file (zip headers included). A digest recorded elsewhere
      (a manifest of the shipped files) was not chosen: it would have to be kept in step with
      every change of those files, and CRC-32 already catches accidental damage; neither check
      is meant to stop a deliberate forgery.
    """
    import torch

    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"field '{field}': file {str(p)!r} does not exist")
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"field '{field}': {str(p)!r} cannot be read ({_reason(exc)})") from None
    want = _recorded_sha256(p)
    if want is not None and hashlib.sha256(raw).hexdigest() != want:
        raise ConfigError(
            f"field '{field}': {str(p)!r} is damaged: its sha256 differs from the one "
            f"{str(p.parent / RUN_COMPLETE)!r} records"
        )
    try:
        bad_record = _damaged_record(raw)
    except Exception as exc:  # not a zip archive at all (truncated, junk, another format)
        raise ConfigError(
            f"field '{field}': {str(p)!r} is not a readable checkpoint ({type(exc).__name__})"
        ) from None
    if bad_record is not None:
        raise ConfigError(
            f"field '{field}': {str(p)!r} is damaged: record {bad_record!r} fails its CRC-32 check"
        )
    try:
        data = torch.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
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


def _pathconf(folder: str, name: str, default: int) -> int:
    try:
        value = os.pathconf(folder, name)
    except (OSError, ValueError):
        return default
    return value if value > 0 else default


def _stem(name: str) -> str:
    """``name`` as it appears in its staging / aside sibling names: unchanged up to
    :data:`STAGING_STEM_MAX` bytes, else its head and ``~`` and the first :data:`_STEM_HASH` hex
    digits of its sha256 (the same name always gives the same stem, so a later run finds the
    leftovers of a killed one; two long names with the same head differ by their hash)."""
    raw = os.fsencode(name)
    if len(raw) <= STAGING_STEM_MAX:
        return name
    head = name
    while len(os.fsencode(head)) > STAGING_STEM_MAX - 1 - _STEM_HASH:
        head = head[:-1]
    return f"{head}~{hashlib.sha256(raw).hexdigest()[:_STEM_HASH]}"


def _sibling_len(name: str, kind: str) -> int:
    """The longest length in bytes of a ``kind`` sibling name of target ``name``."""
    return len(os.fsencode(f".{_stem(name)}.{kind}")) + _SIBLING_TAIL


def _short(text: str, keep: int = 48) -> str:
    return repr(text) if len(text) <= keep else repr(text[:keep]) + "..."


def check_path_limits(path: str | Path, field: str = "out", *, staged: bool = False) -> None:
    """Refuse, with one :class:`~safeplatoon.config.ConfigError` line, an output folder ``path``
    that the file system cannot hold with what a command writes in it (module docstring): a folder
    name still to be created above ``NAME_MAX``, or the absolute path plus
    :data:`OUTPUT_PATH_RESERVE` (and, ``staged``, the staging folder's name beside it) above
    ``PATH_MAX``. The limits are those of the nearest existing folder on the way. Reads only the
    folders on the way (no ``stat`` of an over-long path); creates nothing."""
    text = os.fspath(path)
    if text == "":
        return  # refused by check_output_folder
    parts = Path(os.path.abspath(text)).parts
    base = parts[0]
    root_max = _pathconf(base, "PC_PATH_MAX", _PATH_MAX_DEFAULT)
    i = 1
    while i < len(parts):  # the nearest existing folder: walk down while the next one exists
        nxt = os.path.join(base, parts[i])
        if len(os.fsencode(nxt)) >= root_max or not os.path.isdir(nxt):
            break
        base, i = nxt, i + 1
    name_max = _pathconf(base, "PC_NAME_MAX", _NAME_MAX_DEFAULT)
    path_max = _pathconf(base, "PC_PATH_MAX", _PATH_MAX_DEFAULT)
    for comp in parts[i:]:
        n = len(os.fsencode(comp))
        if n > name_max:
            raise ConfigError(
                f"field '{field}': folder name {_short(comp)} is {n} bytes; allowed: at most {name_max} "
                f"bytes per name on this file system (NAME_MAX)"
            )
    if staged and len(parts) > 1:
        need = _sibling_len(parts[-1], _STAGING)
        if need > name_max:  # only where NAME_MAX is below the usual 255
            most = name_max - (need - len(os.fsencode(parts[-1])))
            raise ConfigError(
                f"field '{field}': folder name {_short(parts[-1])} leaves no room for its staging folder's "
                f"name ({need} bytes); allowed: at most {max(most, 1)} bytes on this file system "
                f"(NAME_MAX {name_max})"
            )
    full = len(os.fsencode(os.path.abspath(text)))
    extra = 0
    if staged and len(parts) > 1:
        extra = max(0, _sibling_len(parts[-1], _STAGING) - len(os.fsencode(parts[-1])))
    if full + extra + 1 + OUTPUT_PATH_RESERVE >= path_max:
        most = path_max - 1 - OUTPUT_PATH_RESERVE - 1 - extra
        raise ConfigError(
            f"field '{field}': the path is {full} bytes (made absolute); allowed: at most {most} bytes "
            f"here (PATH_MAX {path_max}, less {OUTPUT_PATH_RESERVE} for the files written inside it)"
        )


def check_output_folder(path: str | Path, field: str = "out") -> Path:
    """Check, before any work, that ``path`` can be written as a folder; returns it as a Path.

    Refused with one :class:`~safeplatoon.config.ConfigError` line: an empty path; a path beyond
    the file system's limits (:func:`check_path_limits`); a folder at or under the installed
    package's own folder (its shipped ``data/`` included); a path that exists and is not a folder;
    a parent that is a file; a place where no file can be created
    (read-only folder, ``/proc``). Writability is tested by creating and removing a probe file in
    the nearest existing folder on the way to ``path`` (the folder itself if it exists, else its
    parent or the nearest existing ancestor); nothing else is created, so a later refusal leaves
    no trace.
    """

    if str(path) == "":
        raise ConfigError(f"field '{field}': empty path; allowed: a folder path")
    check_path_limits(path, field)
    p = Path(path)
    real = Path(os.path.realpath(os.path.abspath(p)))
    if real == _PACKAGE or _PACKAGE in real.parents:
        raise ConfigError(
            f"field '{field}': {str(p)!r} is inside the installed package ({str(_PACKAGE)!r}, its shipped "
            "data included); allowed: a folder outside it"
        )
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
    mount points are refused; the staging folder's name must fit beside it,
    :func:`check_path_limits`). Returns the absolute target path. Creates nothing."""

    check_path_limits(path, field, staged=True)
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
    return target.with_name(f".{_stem(target.name)}.{kind}-{os.getpid()}-{os.urandom(4).hex()}")


_SIBLING_RE = re.compile(r"[0-9]+-[0-9a-f]{8}")  # the "<pid>-<token>" tail of a sibling name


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
    names = sorted(os.listdir(parent))
    for kind in (_ASIDE, _STAGING):  # restore an aside result before anything else
        head = f".{_stem(t.name)}.{kind}-"  # matched literally: a name may hold glob characters
        for name in names:
            if not (name.startswith(head) and _SIBLING_RE.fullmatch(name[len(head):])):
                continue
            p = parent / name
            if not p.exists() or str(p) in _active or _owner_alive(p.name):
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
