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
  Joining checks the address first (:func:`probe_address`: a TCP connection and the head's gRPC
  greeting within :data:`CONNECT_TIMEOUT_S`), since Ray itself retries a dead address without end.
- :func:`map_tasks` runs ``fn(*args)`` for every ``args`` in a list, each as one Ray task, and
  shows done / running / queued with an ETA (:func:`safeplatoon.runtime.progress.progress_bar`).

Nothing outlives its driver (SIGKILL included). Every task's worker watches the driver (its PID and
start time, :func:`_watch_driver`) and exits within :data:`DRIVER_POLL_S` of its death, so a killed
``sweep`` has no worker left writing into a run folder (each run folder also has one writer at a
time, enforced by :func:`safeplatoon.runtime.io.folder_lock`). A local session also starts a reaper
(:data:`_REAPER`, a stdlib-only process of its own) that SIGKILLs the Ray processes the driver
started (GCS, raylet, the dashboard and runtime-env agents, workers) when the driver dies without
ending the session; Ray's own agents otherwise outlive a killed driver by about a minute. The
dashboard itself cannot be left out (``include_dashboard=False`` still starts its head process and
both agents; they die with the rest).

Every task first applies the package's thread settings in its worker (:mod:`safeplatoon.runtime.threads`:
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
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from ..config import ConfigError
from . import threads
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
# [ours] seconds a joining session waits for the Ray head at --address to accept a TCP connection
# and answer with its gRPC (HTTP/2) greeting before the address is refused: a head on a LAN
# answers in milliseconds; Ray itself retries a dead address without end (warnings only).
CONNECT_TIMEOUT_S = 3.0
# [ours] seconds between a worker's checks that its driver still lives (:func:`_watch_driver`)
DRIVER_POLL_S = 0.25
# [ours] seconds between the reaper's scans of a local session's processes (:data:`_REAPER`; it
# learns of the driver's death at once from its pipe). One scan reads /proc/*/stat: measured 1.6 %
# of a core at 4 scans/s with ~120 processes; Ray starts its processes at session start, and a
# worker started in the last second is ended by its own watch on the driver.
REAPER_SCAN_S = 1.0
# Exit status of a worker whose driver is gone (128 + SIGKILL, what a killed process reports).
DRIVER_GONE_EXIT = 137
# [ours] times a task runs again when its worker process died under it (Ray's system failure:
# WorkerCrashedError; an exception raised by the task's function is never retried). Seen, rarely,
# with two local sessions side by side on 2 cores; Ray's own default is 3. Safe to repeat: an
# evaluation job is a pure function of its arguments, and a training run either resumes from its
# last checkpoint or is refused by its run folder's checks (one writer: its lock died with the
# crashed worker).
WORKER_CRASH_RETRIES = 1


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


def _resolve_auto() -> str | None:
    """The HOST:PORT that ``address="auto"`` joins (``RAY_ADDRESS``, else the address file the last
    ``ray start`` on this machine wrote), or ``None`` (Ray then refuses at once: no cluster)."""
    env = os.environ.get("RAY_ADDRESS", "").strip()
    if env and env != "auto":
        return env
    try:
        text = Path(os.environ.get("RAY_TMPDIR", "/tmp"), "ray", "ray_current_cluster").read_text()
    except OSError:
        return None
    return text.strip() or None


_HTTP2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes(3) + b"\x04" + bytes(5)  # + empty SETTINGS


def probe_address(address: str | None, timeout: float = CONNECT_TIMEOUT_S) -> None:
    """Refuse, within about ``timeout`` seconds, an ``address`` where no Ray head answers: a TCP
    connection to HOST:PORT and the server's HTTP/2 SETTINGS frame (every gRPC server, a Ray head's
    GCS and the Ray Client server included, sends one first), else one
    :class:`~safeplatoon.config.ConfigError` line naming ``address``. ``None`` (a local Ray) passes;
    ``auto`` probes the address it would join. Called before any output folder is created."""
    a = check_address(address)
    if a is None:
        return
    target = _resolve_auto() if a == "auto" else a
    if target is None:
        return
    host, _, port = target.removeprefix("ray://").rpartition(":")
    host = host.strip("[]")
    why, connected = "", False
    try:
        with socket.create_connection((host, int(port)), timeout=timeout) as sock:
            connected = True
            sock.settimeout(timeout)
            sock.sendall(_HTTP2_PREFACE)
            head = b""
            while len(head) < 9:
                chunk = sock.recv(9 - len(head))
                if not chunk:
                    break
                head += chunk
            if len(head) < 9 or head[3] != 0x04:
                why = "it accepted the connection but did not answer as a Ray head (no gRPC greeting)"
    except TimeoutError:
        why = f"{'no greeting' if connected else 'no connection'} within {timeout:g} s"
    except (OSError, ValueError) as exc:
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
    if why:
        shown = a if a == target else f"auto ({target})"
        raise ConfigError(
            f"field 'address': no Ray head at {shown}: {why}; start one there with "
            "`ray start --head --port PORT` or pass the address it prints (HOST:PORT)"
        )


def _start_time(pid: int) -> int | None:
    """Start time of process ``pid`` (clock ticks since boot, ``/proc/PID/stat``), ``None`` if it
    is gone (or a zombie) or ``/proc`` is unreadable."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2:].split()
    return None if fields[0] in ("Z", "X") else int(fields[19])


def _boot_id() -> str:
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return ""


def driver_identity() -> tuple[str, int, int | None]:
    """``(boot id, pid, start time)`` of this process: what a worker needs to tell whether its
    driver still lives (robust to PID reuse: a new process under the same PID starts later)."""
    return _boot_id(), os.getpid(), _start_time(os.getpid())


_watched: list[tuple[str, int, int | None]] = []  # the driver this worker process watches


def _watch_loop() -> None:
    while True:
        time.sleep(DRIVER_POLL_S)
        _, pid, start = _watched[-1]
        if _start_time(pid) != start:
            os._exit(DRIVER_GONE_EXIT)  # the driver is gone: stop now, as a SIGKILL would


def _watch_driver(driver: tuple[str, int, int | None]) -> None:
    """End this worker process (exit :data:`DRIVER_GONE_EXIT`) within about
    :data:`DRIVER_POLL_S` of its driver's death, SIGKILL included. Only where the driver is
    visible here (same machine, same PID namespace, seen alive now): a worker on another machine
    of a cluster is ended by its raylet when the driver's job ends."""
    boot, pid, start = driver
    if start is None or not boot or boot != _boot_id() or _start_time(pid) != start:
        return
    first = not _watched
    _watched[:] = [driver]  # a worker serves one job (one driver); the latest task's
    if first:
        threading.Thread(target=_watch_loop, name="safeplatoon-driver-watch", daemon=True).start()


# The reaper of a local session: a small process of its own (stdlib only, its own session) that
# records the driver's descendants (Ray's GCS, raylet, agents and workers) every REAPER_SCAN_S; when
# the driver dies without saying goodbye on the pipe (SIGKILL), it SIGKILLs the recorded processes
# that still live (same PID and start time). Without it Ray's dashboard and runtime-env agents
# outlive a killed driver by about a minute (they wait on the dead GCS to report the raylet's death).
_REAPER = """
import os, select, signal, sys, time
pid, start, poll = int(sys.argv[1]), sys.argv[2], float(sys.argv[3])
def st(p):
    try:
        s = open(f"/proc/{p}/stat").read()
    except OSError:
        return None
    f = s[s.rindex(")") + 2:].split()
    return None if f[0] in ("Z", "X") else (int(f[1]), f[19])
known = {}
while True:
    r, _, _ = select.select([0], [], [], poll)
    if r:
        data = os.read(0, 64)
        if b"bye" in data:
            sys.exit(0)
        if not data:
            break
    table = {}
    for name in os.listdir("/proc"):
        if name.isdigit():
            s = st(int(name))
            if s is not None:
                table[int(name)] = s
    if pid not in table or table[pid][1] != start:
        break
    todo, seen = [pid], set()
    while todo:
        p = todo.pop()
        for c, (pp, cs) in table.items():
            if pp == p and c not in seen and c != os.getpid():
                seen.add(c)
                known[c] = cs
                todo.append(c)
for c, cs in known.items():
    s = st(c)
    if s is not None and s[1] == cs:
        try:
            os.kill(c, signal.SIGKILL)
        except OSError:
            pass
"""


def _start_reaper() -> subprocess.Popen[bytes] | None:
    """The reaper (:data:`_REAPER`) of a local session about to start; ``None`` without ``/proc``."""
    start = _start_time(os.getpid())
    if start is None:
        return None
    return subprocess.Popen(
        [sys.executable, "-S", "-c", _REAPER, str(os.getpid()), str(start), str(REAPER_SCAN_S)],
        stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        start_new_session=True, close_fds=True)


def _stop_reaper(reaper: subprocess.Popen[bytes] | None) -> None:
    if reaper is None or reaper.stdin is None:
        return
    try:
        reaper.stdin.write(b"bye")
        reaper.stdin.close()
    except OSError:
        pass
    try:
        reaper.wait(timeout=5)
    except subprocess.TimeoutExpired:
        reaper.send_signal(signal.SIGKILL)
        reaper.wait()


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
    reaper = None
    if address is None:
        env = _worker_env()
        kw.update(num_cpus=num_cpus or os.cpu_count() or 1, object_store_memory=OBJECT_STORE_BYTES,
                  runtime_env={"env_vars": env}, _system_config={"worker_niceness": WORKER_NICENESS})
        reaper = _start_reaper()
    else:
        probe_address(address)  # Ray itself would retry a dead address without end
        kw["address"] = address
    try:
        try:
            ray.init(**kw)
        except ConnectionError as exc:
            raise ConfigError(f"field 'address': cannot join the Ray cluster at {address!r}: {exc}") from None
        try:
            yield RaySession(address, int(ray.cluster_resources().get("CPU", 0)))
        finally:
            ray.shutdown()
    finally:
        _stop_reaper(reaper)


def _run_task(fn: Callable[..., R], args: tuple[Any, ...], kwargs: dict[str, Any], solver_threads: int,
              driver: tuple[str, int, int | None] | None = None) -> R:
    """Body of every task: the watch on its ``driver`` (:func:`_watch_driver`), the package's thread
    settings in this worker, the QP solver's pool sized to the task's CPUs (``solver_threads``),
    then ``fn``."""
    if driver is not None:
        _watch_driver(driver)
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
    remote = ray.remote(num_cpus=num_cpus_per_task, max_retries=WORKER_CRASH_RETRIES,
                        retry_exceptions=False)(_run_task)
    solver = max(1, int(num_cpus_per_task))  # a 1-CPU task's QP pool: 1 thread, not the machine's cores
    driver = driver_identity()  # each worker ends itself when this process dies (_watch_driver)
    refs = [remote.remote(fn, tuple(a), dict(k), solver, driver) for a, k in zip(args_list, kws, strict=True)]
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
