"""safeplatoon.runtime.distributed: the Ray session and the task map (one local session for the module)."""

from __future__ import annotations

import os
import socket
import time

import pytest

from safeplatoon.config import ConfigError
from safeplatoon.runtime.distributed import (
    CONNECT_TIMEOUT_S,
    TaskError,
    check_address,
    map_tasks,
    probe_address,
    ray_session,
)


def _square_and_threads(x: int) -> tuple[int, int, str | None, int, int, int]:
    import numba
    import torch

    return (x * x, torch.get_num_threads(), os.environ.get("NUMBA_THREADING_LAYER"), os.getpid(), os.nice(0),
            numba.get_num_threads())


def _fail_on(x: int, bad: int) -> int:
    if x == bad:
        raise ValueError(f"bad value {x}")
    return x


@pytest.fixture(scope="module")
def session():
    # the workers import this test module to unpickle its functions: put tests/ on their path
    old = os.environ.get("PYTHONPATH")
    here = os.path.dirname(os.path.abspath(__file__))
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (here, old) if p)
    try:
        with ray_session(num_cpus=2) as s:
            yield s
    finally:
        if old is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = old


def test_map_tasks_order_threads_and_callback(session) -> None:
    assert session.address is None and session.num_cpus == 2
    seen: list[tuple[int, int]] = []
    res = map_tasks(_square_and_threads, [(i,) for i in range(6)], desc="t", progress=False,
                    on_result=lambda i, r: seen.append((i, r[0])))
    assert [r[0] for r in res] == [i * i for i in range(6)]  # results in argument order
    assert sorted(seen) == [(i, i * i) for i in range(6)]  # one callback per task
    assert {r[1] for r in res} == {1}  # every worker runs 1 torch thread (safeplatoon.runtime.threads)
    assert {r[2] for r in res} == {"workqueue"}
    assert all(r[3] != os.getpid() for r in res)  # really in other processes
    assert {r[4] for r in res} == {os.nice(0)}  # at the driver's priority, not Ray's niced 15
    assert {r[5] for r in res} == {1}  # a 1-CPU task's QP pool has 1 thread, not the machine's cores


def test_map_tasks_failure(session) -> None:
    out = map_tasks(_fail_on, [(i, 2) for i in range(4)], desc="t", progress=False, return_exceptions=True)
    assert out[:2] == [0, 1] and out[3] == 3
    assert isinstance(out[2], ValueError) and "bad value 2" in str(out[2])
    with pytest.raises(TaskError, match="task 1 failed: ValueError: bad value 1") as ei:
        map_tasks(_fail_on, [(i, 1) for i in range(3)], desc="t", progress=False)
    assert ei.value.index == 1 and isinstance(ei.value.cause, ValueError)


def _crash_first(marker: str) -> int:
    """Kills its own worker process on the first call (the marker file is not there yet)."""
    if not os.path.exists(marker):
        open(marker, "w").close()
        os._exit(1)
    return 7


def _always_crash() -> int:
    os._exit(1)


def _raise_once(marker: str) -> int:
    if not os.path.exists(marker):
        open(marker, "w").close()
        raise ValueError("first call")
    return 7


def test_a_crashed_worker_is_retried_once_an_exception_never(session, tmp_path) -> None:
    """WORKER_CRASH_RETRIES: a task whose worker died runs again (and then succeeds); one that
    keeps crashing fails after 1 + WORKER_CRASH_RETRIES tries; a raised exception is not retried."""
    from safeplatoon.runtime.distributed import WORKER_CRASH_RETRIES

    assert WORKER_CRASH_RETRIES == 1
    assert map_tasks(_crash_first, [(str(tmp_path / "m"),)], desc="t", progress=False) == [7]
    with pytest.raises(TaskError, match="WorkerCrashedError"):
        map_tasks(_always_crash, [()], desc="t", progress=False)
    with pytest.raises(TaskError, match="ValueError: first call"):
        map_tasks(_raise_once, [(str(tmp_path / "r"),)], desc="t", progress=False)


def test_map_tasks_empty_and_kwargs(session) -> None:
    assert map_tasks(_fail_on, [], desc="t") == []
    assert map_tasks(_fail_on, [(5,)], kwargs_list=[{"bad": 0}], desc="t", progress=False) == [5]
    with pytest.raises(ConfigError, match="kwargs_list"):
        map_tasks(_fail_on, [(5,)], kwargs_list=[], desc="t")
    with pytest.raises(ConfigError, match="num_cpus_per_task"):
        map_tasks(_fail_on, [(5,)], desc="t", num_cpus_per_task=0)


@pytest.mark.parametrize("bad", ["", "localhost", "host:", ":6379", "host:0", "host:70000", "host:abc"])
def test_bad_address_refused_before_ray(bad: str) -> None:
    with pytest.raises(ConfigError, match="field 'address'") as ei:
        check_address(bad)
    assert "\n" not in str(ei.value)


def test_good_addresses() -> None:
    assert check_address(None) is None
    assert check_address("auto") == "auto"
    assert check_address("10.0.0.1:6379") == "10.0.0.1:6379"
    assert check_address("ray://head:10001") == "ray://head:10001"


def test_num_cpus_refused() -> None:
    with pytest.raises(ConfigError, match="num_cpus"), ray_session(address="h:1", num_cpus=2):
        pass
    with pytest.raises(ConfigError, match="num_cpus"), ray_session(num_cpus=0):
        pass


def test_probe_refuses_an_address_without_a_ray_head() -> None:
    """probe_address: nothing listening is refused at once, a listener that never greets as a gRPC
    server after CONNECT_TIMEOUT_S; a local session (None) passes; the real head passes."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        free = s.getsockname()[1]
    t0 = time.monotonic()
    refused = f"field 'address': no Ray head at 127.0.0.1:{free}: Connection refused"
    with pytest.raises(ConfigError, match=refused):
        probe_address(f"127.0.0.1:{free}")
    with pytest.raises(ConfigError, match=f"no Ray head at ray://127.0.0.1:{free}"):
        probe_address(f"ray://127.0.0.1:{free}")
    assert time.monotonic() - t0 < 1
    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen(1)
        t0 = time.monotonic()
        with pytest.raises(ConfigError, match=f"no greeting within {CONNECT_TIMEOUT_S:g} s") as ei:
            probe_address(f"127.0.0.1:{srv.getsockname()[1]}")
        assert CONNECT_TIMEOUT_S - 0.1 < time.monotonic() - t0 < CONNECT_TIMEOUT_S + 2
        assert "\n" not in str(ei.value)
    probe_address(None)


def test_probe_passes_the_sessions_own_head(session) -> None:
    import ray

    host, port = ray.get_runtime_context().gcs_address.rsplit(":", 1)
    probe_address(f"{host}:{port}")
    probe_address(f"127.0.0.1:{port}")  # the GCS listens on every interface
