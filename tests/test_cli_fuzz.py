"""Random bad values for every option of every command: each is refused with one line on
stderr, exit code 2, no traceback, and nothing is created.

The options are read from the click command objects, so a new command or flag is covered without
editing this file; its bad values follow from its type: a numeric flag (:class:`safeplatoon.cli.Number`)
gets NaN / inf spelt in several ways, values just outside its stated range, huge integers and
non-numbers; a choice gets names outside its choices; a text option gets an empty string or a
name of nothing that exists; ``--out`` gets the unwritable, empty, file and foreign targets.
The CLI runs in this process (``cli`` fixture) to stay fast.
"""

from __future__ import annotations

import importlib
import os
import re
import signal
import socket
import string
import threading
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

import click
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cli_helpers import assert_refused
from conftest import Runner
from safeplatoon.cli import Number
from safeplatoon.cli import cli as group
from safeplatoon.methods import get_method

TINY_TRAIN = (
    "platoon:\n  steps: 8\nmappo:\n  batch_size: 16\n  minibatches: 1\n  epochs: 1\n  hidden: [8]\n"
    "  tensorboard: false\n"
)
TINY_CAL = "platoon:\n  steps: 20\n"


def options() -> list[tuple[str, click.Option]]:
    """(command, option) for every value-taking option of every command."""
    out = []
    for name, cmd in sorted(group.commands.items()):
        for p in cmd.params:
            if isinstance(p, click.Option) and not p.is_flag and not p.hidden:
                out.append((name, p))
    return out


OPTIONS = options()


def test_the_walk_found_every_command_and_the_numeric_flags() -> None:
    names = {(c, o.opts[0]) for c, o in OPTIONS}
    assert {c for c, _ in names} == {"simulate", "regions", "train", "calibrate", "reproduce", "stress",
                                         "sweep", "cocalibrate"}
    numeric = {(c, o.opts[0]) for c, o in OPTIONS if isinstance(o.type, Number)}
    assert {("simulate", "--magnitude"), ("simulate", "--steps"), ("simulate", "--seed"), ("simulate", "--n"),
            ("simulate", "--vehicle"), ("regions", "--grid"), ("regions", "--steps"), ("train", "--episodes"),
            ("train", "--envs"), ("train", "--seed"), ("calibrate", "--seed"), ("stress", "--episodes"),
            ("stress", "--seed")} <= numeric
    # no numeric option is left with a plain click int/float type (they accept nan, inf, any size)
    plain_types = click.types.FloatParamType | click.types.IntParamType
    plain = [(c, o.opts[0]) for c, o in OPTIONS if isinstance(o.type, plain_types)]
    assert plain == []


def base_args(cmd: str, opt: str, root: Path) -> list[str]:
    """A valid quick command line of ``cmd`` in which ``opt`` matters, without ``opt`` itself."""
    args = {
        "simulate": ["--steps", "3"],
        "regions": ["--scenario", "brake", "--controllers", "m1", "--grid", "2", "--steps", "3"],
        "train": ["--method", "m2", "--episodes", "4", "--envs", "2", "--config", str(root / "tiny.yaml")],
        "calibrate": ["--quick", "--config", str(root / "cal.yaml")],
        "reproduce": ["--quick"],
        "stress": ["--controllers", "m1", "--episodes", "2", "--config", str(root / "tiny.yaml")],
        "sweep": ["--methods", "m2", "--seeds", "0", "--episodes", "4", "--envs", "2",
                  "--config", str(root / "tiny.yaml")],
        "cocalibrate": ["--method", "m5", "--rounds", "1", "--episodes", "4", "--envs", "2",
                        "--coverage-envs", "2", "--config", str(root / "tiny.yaml")],
    }[cmd]
    if cmd == "simulate":
        args += {"--magnitude": ["--scenario", "brake"], "--duration": ["--scenario", "brake"],
                 "--start": ["--scenario", "brake"], "--vehicle": ["--scenario", "brake"],
                 "--period": ["--scenario", "sine"], "--trace": ["--scenario", "replay"],
                 "--checkpoint": ["--controller", "m2"]}.get(opt, [])
    if cmd == "calibrate" and opt == "--checkpoint":
        args += ["--controller", "m2"]
    if cmd == "regions" and opt == "--grid-of":  # it sets the grid and needs the reference's 1000 steps
        args = ["--scenario", "brake", "--controllers", "m1"]
    if opt == "--cav-barrier":  # the barrier matters only where a controller has a safety layer
        flag = {"simulate": "--controller", "regions": "--controllers", "stress": "--controllers",
                "train": "--method", "sweep": "--methods", "cocalibrate": "--method"}.get(cmd)
        if flag in args:
            args[args.index(flag) + 1] = "m4"
        elif flag is not None:
            args += [flag, "m4"]
    if opt == "--escape-tau":  # read by the jerk barrier only
        flag = {"simulate": "--controller", "regions": "--controllers", "stress": "--controllers"}[cmd]
        if flag in args:
            args[args.index(flag) + 1] = "m5-jerk"
        else:
            args += [flag, "m5-jerk"]
    out = []
    skip = False
    for a in args:  # drop the option under test (and its value) from the base
        if skip:
            skip = False
            continue
        if a == opt:
            skip = True
            continue
        out.append(a)
    return [cmd, *out, "--out", str(root / "out")] if opt != "--out" else [cmd, *out]


NON_FINITE = st.sampled_from(["nan", "NaN", "-nan", "inf", "+inf", "-inf", "Infinity", "1e400", "-1e999"])
LETTERS = st.text(alphabet=string.ascii_letters, min_size=1, max_size=12)  # never a finite number


def bad_numbers(t: Number) -> st.SearchStrategy[str]:
    parts = [NON_FINITE, LETTERS, st.just("")]
    if t.kind is int:
        parts.append(st.floats(allow_nan=False, allow_infinity=False).filter(lambda x: x != int(x)).map(repr))
        parts.append(st.integers(min_value=2**64, max_value=2**200).map(str))  # huge
        if t.lo is not None:
            lo = int(t.lo) + (1 if t.lo_open else 0)
            parts.append(st.integers(max_value=lo - 1, min_value=lo - 2**40).map(str))
        if t.hi is not None:
            hi = int(t.hi) - (1 if t.hi_open else 0)
            parts.append(st.integers(min_value=hi + 1, max_value=hi + 2**40).map(str))
    else:
        if t.lo is not None:
            parts.append(st.floats(max_value=t.lo, exclude_max=not t.lo_open, allow_nan=False,
                                   allow_infinity=False).map(repr))
        if t.hi is not None:
            parts.append(st.floats(min_value=t.hi, exclude_min=not t.hi_open, allow_nan=False,
                                   allow_infinity=False).map(repr))
    return st.one_of(parts)


def bad_values(cmd: str, opt: click.Option, root: Path) -> st.SearchStrategy[str]:
    t = opt.type
    if opt.name == "out":
        # (train's and sweep's run folders may hold other files: prepare_run_dir leaves them alone)
        foreign = [] if cmd in ("train", "sweep") else [str(root / "foreign")]
        return st.sampled_from(["", "/proc/x", "/proc/self/nope/x", str(root / "file"),
                                str(root / "file" / "sub"), *foreign])
    if isinstance(t, Number):
        return bad_numbers(t)
    if isinstance(t, click.Choice):
        return st.one_of(st.just(""), st.text(max_size=8)).filter(lambda s: s not in t.choices)
    # a text option (paths, lists, ranges): empty, or letters that name nothing here and parse as nothing
    return st.one_of(st.just(""), LETTERS.map(lambda s: "zz" + s))


class Accepted(Exception):
    """A bad value was not refused and the command went to work."""


def _too_long(signum: int, frame: object) -> None:
    raise Accepted("still running after 20 s: the value was accepted")


@contextmanager
def inside(folder: Path) -> Iterator[None]:
    """In ``folder``, with a 20 s alarm: an accepted value fails the example instead of running."""
    old, handler = os.getcwd(), signal.signal(signal.SIGALRM, _too_long)
    os.chdir(folder)
    signal.alarm(20)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, handler)
        os.chdir(old)


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    r = tmp_path_factory.mktemp("fuzz")
    (r / "tiny.yaml").write_text(TINY_TRAIN)
    (r / "cal.yaml").write_text(TINY_CAL)
    (r / "file").write_text("x")
    (r / "foreign").mkdir()
    (r / "foreign" / "notes.txt").write_text("keep")
    (r / "cwd").mkdir()
    return r


def _listing(r: Path) -> list[str]:
    return sorted(str(p.relative_to(r)) for p in r.rglob("*"))


@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_every_bad_value_of_every_flag_is_refused_with_one_line_and_nothing_created(
    data: st.DataObject, cli: Runner, root: Path
) -> None:
    cmd, opt = data.draw(st.sampled_from(OPTIONS), label="option")
    flag = opt.opts[0]
    value = data.draw(bad_values(cmd, opt, root), label="value")
    before = _listing(root)
    with inside(root / "cwd"):  # an --out "" must not mean the current folder
        res = cli(*base_args(cmd, flag, root), f"{flag}={value}")
    assert_refused(res, "safeplatoon: error:")
    assert names_the_option(res.stderr.strip(), opt), (cmd, flag, value, res.stderr)
    assert _listing(root) == before, (cmd, flag, value)


def names_the_option(line: str, opt: click.Option) -> bool:
    """The refusal names the option under test: its flag (click's ``Invalid value for '--x'``) or
    the config field it sets (``field 'x'``, ``field 'section.x'``, or the field of its
    :class:`Number`), not some other flag or field of the base command line."""
    flag = opt.opts[0]
    if f"'{flag}'" in line:
        return True
    key = flag.lstrip("-").replace("-", "_")
    fields = {key, getattr(opt.type, "field", None)}
    named = re.findall(r"field '([\w.]+)'", line)
    return len(named) > 0 and all(f in fields or f.endswith("." + key) for f in named)


class ReachedWork(BaseException):  # (not an Exception: nothing in the command may catch it)
    """Raised where a command's work starts (its staging folder, or the training / sweep itself)."""


# where each command's work starts, after every check of its flags and config (commands/<cmd>.py)
WORK_STARTS = {"simulate": "staged_output", "regions": "staged_output", "calibrate": "staged_output",
               "stress": "staged_output", "reproduce": "staged_output", "train": "train", "sweep": "sweep",
               "cocalibrate": "run_cocalibration"}


def good_value(cmd: str, opt: click.Option, root: Path) -> str:
    """A value of ``opt`` that ``cmd``'s checks accept on its base command line."""
    from safeplatoon.cli import _field_info
    from safeplatoon.conformal.predictor import default_predictor_path
    from safeplatoon.marl import shipped_policy_path

    trace = root / "trace.csv"
    trace.write_text("t,v\n0,15\n100,15\n")
    config = root / ("cal.yaml" if cmd == "calibrate" else "tiny.yaml")
    good = {"out": str(root / "new"), "config_file": str(config),
            "checkpoint": str(shipped_policy_path(get_method("m2"))),
            "predictor": str(default_predictor_path()),
            "trace": str(trace), "cavs": "2,4", "controllers": "m1", "magnitudes": "1:2", "durations": "1:2",
            "methods": "m2", "seeds": "0", "address": "127.0.0.1:6379", "n": "7", "escape_tau": "0.05"}
    if cmd == "cocalibrate" and opt.name == "checkpoint":  # round 0's policy: the base line's m5
        return str(shipped_policy_path(get_method("m5")))
    t = opt.type
    given = opt.default if isinstance(opt.default, str | int | float) else None  # (click's UNSET: none)
    if opt.name in good:
        return good[opt.name]
    if isinstance(t, Number):
        default = None
        if t.field is not None and "." in t.field:
            default = _field_info(t.field).default
        if default is None:
            default = given if given is not None else (t.lo or 0) + (1 if t.lo_open else 0)
        return str(t.kind(default))
    if isinstance(t, click.Choice):
        return str(given if given is not None else t.choices[0])
    raise AssertionError(f"no good value of {cmd} {opt.opts[0]}: add one")


# per command, the option whose test also runs the base line without it (one the base does not need)
BARE_CHECKED = {c: next(o for k, o in OPTIONS
                        if k == c and not o.required and o.opts[0] not in ("--out", "--trace"))
                for c in WORK_STARTS}


@pytest.mark.parametrize(("cmd", "opt"), OPTIONS, ids=[f"{c}{o.opts[0]}" for c, o in OPTIONS])
def test_each_base_command_line_passes_every_check(
    cmd: str, opt: click.Option, root: Path, tmp_path: Path, cli: Runner, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The fuzz test's premise: its base command line, with a good value of the option in place
    (and, once per command, without it), passes click *and* every check of the command and its
    config, and reaches the command's work (stopped there), so a refusal in the fuzz is caused
    by the bad value."""

    def stop(*a: object, **k: object) -> None:
        raise ReachedWork

    monkeypatch.setattr(importlib.import_module(f"safeplatoon.commands.{cmd}"), WORK_STARTS[cmd], stop)
    flag = opt.opts[0]
    args = base_args(cmd, flag, root)
    if flag == "--out":
        args += ["--out", str(tmp_path / "out")]
    with ExitStack() as stack:
        value = good_value(cmd, opt, tmp_path)
        if flag == "--address":  # a good address has a head that answers: a loopback stand-in
            value = f"127.0.0.1:{stack.enter_context(_greeting_head())}"
        lines = [[*args, f"{flag}={value}"]]
        if opt is BARE_CHECKED.get(cmd):  # the base line without any option under test: once per command
            lines.append(args)
        (tmp_path / "tiny.yaml").write_text(TINY_TRAIN)
        (tmp_path / "cal.yaml").write_text(TINY_CAL)
        for line in lines:
            with pytest.raises(ReachedWork):
                res = cli(*line)
                pytest.fail(f"{line} did not reach the work: exit {res.returncode}, {res.stderr.strip()}")


@contextmanager
def _greeting_head() -> Iterator[int]:
    """A loopback listener that answers every connection as a gRPC server does first (an empty
    HTTP/2 SETTINGS frame), which is what ``distributed.probe_address`` asks of a Ray head; yields
    its port. (The probe against refused, silent and real heads: tests/test_runtime_distributed.py.)"""
    srv = socket.create_server(("127.0.0.1", 0))
    srv.settimeout(0.2)
    done = threading.Event()

    def serve() -> None:
        while not done.is_set():
            try:
                conn, _ = srv.accept()
            except TimeoutError:
                continue
            with conn:
                conn.sendall(bytes(3) + b"\x04" + bytes(5))

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    try:
        yield srv.getsockname()[1]
    finally:
        done.set()
        t.join()
        srv.close()


def test_a_refusal_of_the_base_line_does_not_count_as_naming_the_flag(cli: Runner, root: Path) -> None:
    """What the fuzz's flag check catches: a base command line refused by its own config (here a
    missing config file) answers every bad value with a line naming ``config``, not the flag."""
    opt = next(o for c, o in OPTIONS if c == "sweep" and o.opts[0] == "--episodes")
    tiny = str(root / "tiny.yaml")
    args = [str(root / "missing.yaml") if a == tiny else a for a in base_args("sweep", "--episodes", root)]
    res = cli(*args, f"--episodes={10**30}")
    assert_refused(res, "field 'config'")
    assert not names_the_option(res.stderr.strip(), opt)
    res = cli(*base_args("sweep", "--episodes", root), f"--episodes={10**30}")
    assert_refused(res, "field 'mappo.episodes'")
    assert names_the_option(res.stderr.strip(), opt)
