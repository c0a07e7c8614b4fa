"""Command-line interface: only the click wiring of the commands in :mod:`safeplatoon.commands`.

Bad input is refused before any work with one line naming the field and what is allowed, exit
code 2, no traceback, and no output folder left behind. Each command's module is imported when
that command runs (a deferred import, not a cycle: ``--help`` and argument errors then answer
without loading torch, numba and matplotlib).

Numeric flags take their type from the config field they set (:func:`config_number`): NaN, inf,
non-numbers and values outside the field's range are refused by the flag itself, with the range
in the message and in ``--help``.

Exit codes (:mod:`safeplatoon.commands.common`): 0 done, 2 bad input, 3 training diverged, 130
interrupted. Ctrl-C (SIGINT) and SIGTERM raise :class:`KeyboardInterrupt` in the main thread, so
a staging folder is removed on the way out (:func:`safeplatoon.runtime.io.staged_output`), and end the
command with the one line ``safeplatoon: interrupted``. Once the command is done, a real process
(``main()`` with no ``argv``) flushes stdout/stderr and leaves with ``os._exit``: the interpreter's
exit callbacks (the QP thread pool's join, where a Ctrl-C used to print a ``KeyboardInterrupt``
traceback and exit 0) and its finalisation (which resets the signal handlers) are skipped; a signal
that arrives while it flushes gives the same one line and 130. The signal handling starts when
:func:`main` runs: before that (interpreter start and imports, about a second) Python's own
handling applies.
"""

from __future__ import annotations

import math
import os
import signal
import sys
import threading
from typing import Any

import click
from pydantic import BaseModel

from .backends import BACKENDS
from .commands.exits import EXIT_BAD_INPUT, EXIT_INTERRUPTED, CommandError
from .config import REGION_SCENARIOS, SAFETY_MODES, SCENARIOS, STRESS_SCENARIOS, Config, ConfigError
from .config.cocalibration import CocalibrationConfig
from .config.drivers import POPULATIONS
from .config.train_mix import TRAIN_MIXES
from .methods import CAV_BARRIER_NAMES, METHOD_IDS, TRAINABLE, UNLAYERED
from .runtime import threads
from .runtime.progress import progress_enabled

INTERRUPTED = "safeplatoon: interrupted"
LAYERED_TRAINABLE = tuple(k for k in TRAINABLE if k not in UNLAYERED)


def _cav_barrier_option(f: Any) -> Any:
    """``--cav-barrier`` (``safety.cav_barrier``): a learned method runs / trains its registered
    variant with that barrier (``m5`` -> ``m5-braking``, :func:`safeplatoon.methods.resolve_method`)."""
    return click.option(
        "--cav-barrier", "cav_barrier", type=click.Choice(CAV_BARRIER_NAMES), default=None,
        help="CAV barrier of the safety layer: paper (h = s - tau v, default), braking "
             "(braking-aware), informed (braking-aware, the braking ahead bounded by the "
             "prediction) or jerk (braking-aware, the braking ahead growing from its observed "
             "value by at most safety.lead_jerk); m4/m5 then use their variant with it "
             "(m5-braking.pt; informed and jerk run m5.pt).",
    )(f)


def _escape_tau_option(f: Any) -> Any:
    """``--escape-tau`` (``safety.escape_tau``): the jerk barrier's escape headway (off by default;
    safety/barriers.py section 7), for the controllers that run the jerk barrier."""
    t = config_number("safety.escape_tau", float)
    return click.option(
        "--escape-tau", "escape_tau", type=t, default=None,
        help=_num("Escape headway (s) of the jerk barrier (safety.escape_tau, default off): a CAV "
                  "whose HDV behind is inside its headway, and the CAVs ahead of it, may close to "
                  "this headway, at most platoon.tau; needs a controller with the jerk barrier "
                  "(--cav-barrier jerk, m5-jerk, m4-jerk).", t),
    )(f)


def _fail(msg: str) -> None:
    click.echo(f"safeplatoon: error: {msg}", err=True)
    sys.exit(EXIT_BAD_INPUT)


class Number(click.ParamType):
    """An int or a finite float within ``[lo, hi]`` (``lo_open`` / ``hi_open``: strict bound);
    ``field``: the config field the flag sets, named in the refusal."""

    def __init__(self, kind: type, lo: float | None = None, hi: float | None = None, *,
                 lo_open: bool = False, hi_open: bool = False, field: str | None = None) -> None:
        self.kind, self.lo, self.hi, self.field = kind, lo, hi, field
        self.lo_open, self.hi_open = lo_open, hi_open
        self.name = "integer" if kind is int else "number"

    def describe(self) -> str:
        """The allowed values in words, e.g. ``a finite number >= 0``, ``an integer in 1..200``."""
        head = "an integer" if self.kind is int else "a finite number"

        def f(x: float) -> str:
            return str(int(x)) if self.kind is int else f"{x:g}"

        if self.kind is int and self.lo is not None and self.hi is not None:
            return f"{head} in {f(self.lo)}..{f(self.hi)}"
        parts = []
        if self.lo is not None:
            parts.append(f"{'>' if self.lo_open else '>='} {f(self.lo)}")
        if self.hi is not None:
            parts.append(f"{'<' if self.hi_open else '<='} {f(self.hi)}")
        return head + (" " + " and ".join(parts) if parts else "")

    def get_metavar(self, param: click.Parameter, ctx: click.Context | None = None) -> str:
        return "INTEGER" if self.kind is int else "FLOAT"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        if isinstance(value, self.kind) and not isinstance(value, bool):
            x = value
        else:
            try:
                x = self.kind(str(value).strip())
            except ValueError:
                x = None
        where = f" (field '{self.field}')" if self.field else ""
        if x is None or (self.kind is float and not math.isfinite(x)):
            self.fail(f"got {value!r}; allowed: {self.describe()}{where}", param, ctx)
        if (self.lo is not None and (x < self.lo or (self.lo_open and x == self.lo))) or (
            self.hi is not None and (x > self.hi or (self.hi_open and x == self.hi))
        ):
            self.fail(f"got {value!r}; allowed: {self.describe()}{where}", param, ctx)
        return x


def _field_info(path: str) -> Any:
    model: type[BaseModel] = Config
    *sections, name = path.split(".")
    if sections[:1] == ["cocalibration"]:  # the settings of cocalibrate, a model of their own
        model, sections = CocalibrationConfig, sections[1:]
    for sec in sections:
        ann = model.model_fields[sec].annotation
        assert isinstance(ann, type) and issubclass(ann, BaseModel), path
        model = ann
    return model.model_fields[name]


def _bounds(path: str) -> tuple[Any, bool, Any, bool]:
    """``(lo, lo_open, hi, hi_open)`` of config field ``path`` (pydantic ``ge``/``gt``/``le``/``lt``)."""
    lo = hi = None
    lo_open = hi_open = False
    for m in _field_info(path).metadata:
        for attr, is_lo, is_open in (("ge", True, False), ("gt", True, True), ("le", False, False),
                                     ("lt", False, True)):
            if hasattr(m, attr):
                if is_lo:
                    lo, lo_open = getattr(m, attr), is_open
                else:
                    hi, hi_open = getattr(m, attr), is_open
    return lo, lo_open, hi, hi_open


def config_number(path: str, kind: type, hi_from: str | None = None) -> Number:
    """The flag type of config field ``path`` (e.g. ``"scenario.magnitude"``): its bounds and, for
    floats, finite values only (the config's ``allow_inf_nan=False``). ``hi_from``: take the upper
    bound from that field's upper bound (``scenario.vehicle`` is at most ``platoon.n``, itself at
    most 200); the config then checks the value against the actual ``n``."""
    lo, lo_open, hi, hi_open = _bounds(path)
    if hi_from is not None:
        _, _, hi, hi_open = _bounds(hi_from)
    return Number(kind, lo, hi, lo_open=lo_open, hi_open=hi_open, field=path)


def _num(help_text: str, t: Number) -> str:
    return f"{help_text} Allowed: {t.describe()}.".strip()


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="safeplatoon")
def cli() -> None:
    """Safe multi-agent RL control of mixed-autonomy platoons."""


@cli.command()
@click.option("--backend", type=click.Choice(BACKENDS), default=None,
              help="Simulator: native, or sumo (HDVs driven by SUMO; extra 'sumo'). Default: from --config.")
@click.option("--scenario", type=click.Choice(SCENARIOS), default=None,
              help="Disturbance scenario (default: from --config, else training).")
@click.option("--magnitude", type=(_t := config_number("scenario.magnitude", float)), default=None,
              help=_num("Disturbance magnitude (m/s^2).", _t))
@click.option("--duration", type=(_t := config_number("scenario.duration", float)), default=None,
              help=_num("Disturbance duration (s).", _t))
@click.option("--start", type=(_t := config_number("scenario.start", float)), default=None,
              help=_num("Disturbance start time (s).", _t))
@click.option("--vehicle", default=None,
              type=(_t := config_number("scenario.vehicle", int, hi_from="platoon.n")),
              help=_num("Disturbed vehicle index (brake: 0..n, hdv-accel: 1..n).", _t))
@click.option("--period", type=(_t := config_number("scenario.period", float)), default=None,
              help=_num("Sine period (s).", _t))
@click.option("--speed", type=(_t := config_number("scenario.speed", float)), default=None,
              help=_num("Head-velocity profiles (m/s): cruise-up/-down the change of cruise speed, "
                        "stop-and-go the low speed, urban/highway the speed a standstill maps to.", _t))
@click.option("--trace", type=str, default=None, help="CSV head-velocity trace (replay).")
@click.option("--controller", type=click.Choice(METHOD_IDS), default="m1", show_default=True)
@click.option("--checkpoint", type=str, default=None, help="Policy checkpoint (m2-m5).")
@click.option("--safety", type=click.Choice(SAFETY_MODES), default=None,
              help="CBF safety layer behind the controller (default: from --config, else none).")
@click.option("--steps", type=(_t := config_number("platoon.steps", int)), default=None,
              help=_num("Steps (default 1000; at most steps x (n + 1) x 600 B = 4 GiB recorded).", _t))
@click.option("--seed", type=(_t := config_number("seed", int)), default=None, help=_num("Seed.", _t))
@click.option("--n", "n_vehicles", type=(_t := config_number("platoon.n", int)), default=None,
              help=_num("Vehicles behind the head.", _t))
@click.option("--cavs", type=str, default=None, help="CAV positions, e.g. 2,4.")
@click.option("--config", "config_file", type=str, default=None, help="YAML or TOML config.")
@click.option("--plot", is_flag=True, help="Also write spacing/velocity/h figures.")
@click.option("--animate", is_flag=True,
              help="Also write animation.gif: the platoon on the road (at most 100 frames, 10 s).")
@click.option("--drivers", type=click.Choice(POPULATIONS), default=None,
              help="HDV driver population (default: from --config, else paper).")
@_cav_barrier_option
@_escape_tau_option
@click.option("--out", type=str, required=True, help="Output folder.")
def simulate(**kw: Any) -> None:
    """Simulate one platoon and write trajectory.csv and metrics.json."""
    from .commands.simulate import simulate_command  # deferred (module docstring)

    simulate_command(**kw)


@cli.command()
@click.option("--out", type=str, default="results", show_default=True, help="Output folder.")
@click.option("--quick", is_flag=True, help="Tiny budget: small grids, short runs (tests).")
@click.option("--retrain", is_flag=True, help="Retrain the predictor and M2-M5 from scratch first.")
@_cav_barrier_option
@click.option("--workers", type=(_t := Number(int, 1, 1024, field="workers")), default=None,
              help=_num("Processes the experiments run on, as local Ray tasks (default: this machine's "
                        "cores; 1: one after the other in this process, without Ray). Same numbers "
                        "either way.",
                        _t))
def reproduce(out: str, quick: bool, retrain: bool, cav_barrier: str | None, workers: int | None) -> None:
    """Reproduce the paper's Section IV (Figs. 2-7, Table I, claims) into --out."""
    from .commands.reproduce import reproduce_command  # deferred (module docstring)

    reproduce_command(out=out, quick=quick, retrain=retrain, cav_barrier=cav_barrier, workers=workers)


@cli.command()
@click.option("--method", type=click.Choice(TRAINABLE), required=True,
              help="m2: no safety layer; m3/m4/m5: non-cooperative / cooperative / cooperative + CP.")
@click.option("--episodes", type=(_t := config_number("mappo.episodes", int)), default=None,
              help=_num("Episodes over all envs (default 450, paper IV-A; at most 10,000 PPO updates).", _t))
@click.option("--seed", type=(_t := config_number("seed", int)), default=None,
              help=_num("Seed (default 0).", _t))
@click.option("--envs", type=(_t := config_number("mappo.envs", int)), default=None,
              help=_num("Parallel environments, a divisor of the batch (default 16).", _t))
@click.option("--config", "config_file", type=str, default=None, help="YAML or TOML config.")
@click.option("--resume", is_flag=True, help="Continue the interrupted run in --out.")
@click.option("--drivers", type=click.Choice(POPULATIONS), default=None,
              help="HDV driver population (default: from --config, else paper).")
@_cav_barrier_option
@click.option("--out", type=str, required=True, help="Output folder.")
def train(**kw: Any) -> None:
    """Train a MAPPO policy (M2-M5) and write checkpoint.pt, policy.pt and log.csv."""
    from .commands.train import train_command  # deferred (module docstring)

    train_command(**kw)


@cli.command()
@click.option("--methods", type=str, required=True, help="Comma-separated trainable methods, e.g. m2,m5.")
@click.option("--seeds", type=str, required=True, help="A-B (inclusive), k or a,b,c.")
@click.option("--episodes", type=(_t := config_number("mappo.episodes", int)), default=None,
              help=_num("Episodes over all envs per run (default 450, paper IV-A).", _t))
@click.option("--envs", type=(_t := config_number("mappo.envs", int)), default=None,
              help=_num("Parallel environments per run.", _t))
@click.option("--drivers", type=click.Choice(POPULATIONS), default=None, help="HDV driver population.")
@click.option("--train-mix", type=click.Choice(TRAIN_MIXES), default=None,
              help="Training mix (default paper).")
@click.option("--config", "config_file", type=str, default=None, help="YAML or TOML config.")
@click.option("--address", type=str, default=None,
              help="Join a running Ray cluster (HOST:PORT); default: a local Ray on this machine.")
@click.option("--num-cpus", type=(_t := Number(int, 1, 1024, field="num_cpus")), default=None,
              help=_num("CPUs of the local Ray (default: this machine's cores).", _t))
@click.option("--out", type=str, required=True, help="Sweep folder (DIR/<method>/seed<k>/).")
def sweep(**kw: Any) -> None:
    """Train every (method, seed) as a Ray task into --out (resumable) and write summary.json/.csv."""
    from .commands.sweep import sweep_command  # deferred (module docstring)

    sweep_command(**kw)


@cli.command()
@click.option("--backend", type=click.Choice(BACKENDS), default=None,
              help="Simulator: native, or sumo (HDVs driven by SUMO; extra 'sumo'). Default: from --config.")
@click.option("--scenario", type=click.Choice(REGION_SCENARIOS), required=True)
@click.option("--controllers", type=str, required=True, help="Comma-separated, e.g. m1,m2,m5.")
@click.option("--grid", type=(_t := Number(int, 2, 400, field="grid")), default=None,
              help=_num("Points per axis, default 25 (memory: grid^2 x controllers x (n + 1) x 400 B "
                        "<= 4 GiB).", _t))
@click.option("--grid-of", "grid_of", type=click.Choice(("reference",)), default=None,
              help="reference: the shipped clairvoyant reference's 12 x 12 grid (1-8 on both axes); each "
                   "controller's cells are set against it and drawn over it. Not with --grid, --magnitudes, "
                   "--durations.")
@click.option("--magnitudes", type=str, default=None, help="LO:HI in m/s^2 (default per scenario).")
@click.option("--durations", type=str, default=None, help="LO:HI in s (default 1:8).")
@click.option("--steps", type=(_t := config_number("platoon.steps", int)), default=None,
              help=_num("Steps per run (default 1000, at most 100,000).", _t))
@click.option("--config", "config_file", type=str, default=None, help="YAML or TOML config.")
@click.option("--drivers", type=click.Choice(POPULATIONS), default=None,
              help="HDV driver population (default: from --config, else paper).")
@_cav_barrier_option
@_escape_tau_option
@click.option("--out", type=str, required=True, help="Output folder.")
def regions(**kw: Any) -> None:
    """Safety-guaranteed regions (paper Fig. 3) over a magnitude x duration grid."""
    from .commands.regions import regions_command  # deferred (module docstring)

    regions_command(**kw)


@cli.command()
@click.option("--backend", type=click.Choice(BACKENDS), default=None,
              help="Simulator: native, or sumo (HDVs driven by SUMO; extra 'sumo'). Default: from --config.")
@click.option("--out", type=str, required=True, help="Output folder.")
@click.option("--config", "config_file", type=str, default=None, help="YAML or TOML config.")
@click.option("--seed", type=(_t := config_number("seed", int)), default=None, help=_num("Seed.", _t))
@click.option("--controller", type=click.Choice(METHOD_IDS), default="m1", show_default=True,
              help="CAV behaviour the data is collected with.")
@click.option("--checkpoint", type=str, default=None, help="Policy checkpoint (m2-m5).")
@click.option("--quick", is_flag=True, help="Tiny data and training (seconds; smoke tests).")
@click.option("--drivers", type=click.Choice(POPULATIONS), default=None,
              help="HDV driver population (default: from --config, else paper).")
def calibrate(**kw: Any) -> None:
    """Train the acceleration predictors and calibrate the conformal bound (paper Sec. III-C):
    writes predictor.pt, coverage.json and conformal.png."""
    from .commands.calibrate import calibrate_command  # deferred (module docstring)

    calibrate_command(**kw)


@cli.command()
@click.option("--method", type=click.Choice(LAYERED_TRAINABLE), required=True,
              help="Layered method whose policy the predictor protects (m3, m4, m5 or a variant).")
@click.option("--rounds", type=(_t := config_number("cocalibration.rounds", int)), default=None,
              help=_num("Rounds after round 0, each: calibrate on the last policy, retrain (default 3).", _t))
@click.option("--rel-tol", "rel_tol", default=None,
              type=(_t := config_number("cocalibration.rel_tol", float)),
              help=_num("Stop once C changes by less than this fraction between rounds (default 0.05).", _t))
@click.option("--refit/--recalibrate-only", "refit", default=None,
              help="Refit the predictor nets each round (default), or keep them and recalibrate C only.")
@click.option("--update", type=click.Choice(["replace", "ratchet"]), default=None,
              help="A round's C: the quantile on the last policy (replace, default) or never below the "
                   "last round's (ratchet).")
@click.option("--coverage-envs", "coverage_envs", default=None,
              type=(_t := config_number("cocalibration.coverage_envs", int)),
              help=_num("Fresh rollouts each round's coverage is measured on (default 40).", _t))
@click.option("--coverage-steps", "coverage_steps", default=None,
              type=(_t := config_number("cocalibration.coverage_steps", int)),
              help=_num("Steps of those rollouts (default platoon.steps).", _t))
@click.option("--episodes", type=(_t := config_number("mappo.episodes", int)), default=None,
              help=_num("Training episodes per round (default 450, paper IV-A).", _t))
@click.option("--envs", type=(_t := config_number("mappo.envs", int)), default=None,
              help=_num("Parallel training environments.", _t))
@click.option("--seed", type=(_t := config_number("seed", int)), default=None, help=_num("Seed.", _t))
@click.option("--checkpoint", type=str, default=None,
              help="Round 0's policy, trained with the config's predictor (default: train it in round 0).")
@click.option("--config", "config_file", type=str, default=None, help="YAML or TOML config.")
@click.option("--drivers", type=click.Choice(POPULATIONS), default=None,
              help="HDV driver population (default: from --config, else paper).")
@_cav_barrier_option
@click.option("--quick", is_flag=True, help="The calibrate command's tiny predictor budget (smoke runs).")
@click.option("--resume", is_flag=True, help="Continue the interrupted run in --out.")
@click.option("--out", type=str, required=True, help="Output folder (rounds.json, round-<r>/).")
def cocalibrate(**kw: Any) -> None:
    """Closed-loop conformal calibration: calibrate on the deployed policy, retrain, repeat until C
    settles; writes rounds.json."""
    from .commands.cocalibrate import cocalibrate_command  # deferred (module docstring)

    cocalibrate_command(**kw)


@cli.command()
@click.option("--backend", type=click.Choice(BACKENDS), default=None,
              help="Simulator: native, or sumo (HDVs driven by SUMO; extra 'sumo'). Default: from --config.")
@click.option("--controllers", type=str, required=True, help="Comma-separated, e.g. m3,m4,m5,m5-no-econ.")
@click.option("--drivers", type=click.Choice(POPULATIONS), default=None,
              help="HDV driver population (default: from --config, else paper).")
@click.option("--scenario", type=click.Choice(STRESS_SCENARIOS), default=None,
              help="Disturbance (default: from --config, else mixed).")
@click.option("--episodes", type=(_t := config_number("stress.episodes", int)), default=None,
              help=_num("Episodes per controller (default: from --config, else 1000).", _t))
@click.option("--seed", type=(_t := config_number("seed", int)), default=None, help=_num("Seed.", _t))
@click.option("--predictor", type=str, default=None,
              help="Conformal predictor file (default: the one shipped for --drivers).")
@click.option("--config", "config_file", type=str, default=None, help="YAML or TOML config.")
@_cav_barrier_option
@_escape_tau_option
@click.option("--out", type=str, required=True, help="Output folder.")
def stress(**kw: Any) -> None:
    """Randomized safety-critical episodes: rates with intervals per controller."""
    from .commands.stress import stress_command  # deferred (module docstring)

    stress_command(**kw)


def _raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt(signal.Signals(signum).name)


def _exit_interrupted(signum: int, frame: Any) -> None:
    os.write(2, (INTERRUPTED + "\n").encode())
    os._exit(EXIT_INTERRUPTED)


def _run(argv: list[str] | None) -> int:
    """The command's exit code (refusals print their one line)."""
    try:
        threads.check()  # the package applied the thread settings on import (safeplatoon.runtime.threads)
    except ValueError as e:
        click.echo(f"safeplatoon: error: {e}", err=True)
        return EXIT_BAD_INPUT
    args = sys.argv[1:] if argv is None else list(argv)
    try:
        progress_enabled()  # refuses a bad SAFEPLATOON_PROGRESS before any work
        # make_context + invoke rather than cli.main: main turns KeyboardInterrupt into Abort
        with cli.make_context("safeplatoon", args) as ctx:
            cli.invoke(ctx)
    except click.exceptions.Exit as e:
        return int(e.exit_code)
    except click.exceptions.Abort:
        click.echo("safeplatoon: error: aborted", err=True)
        return EXIT_BAD_INPUT
    except click.ClickException as e:
        click.echo(f"safeplatoon: error: {e.format_message().replace(chr(10), ' ')}", err=True)
        return EXIT_BAD_INPUT
    except CommandError as e:
        click.echo(f"safeplatoon: error: {e}", err=True)
        return e.code
    except ConfigError as e:
        click.echo(f"safeplatoon: error: {e}", err=True)
        return EXIT_BAD_INPUT
    return 0


def main(argv: list[str] | None = None) -> None:
    """Run one command and exit with its code (module docstring). ``argv``: the arguments, else
    ``sys.argv[1:]`` of a real process; given (tests run the CLI in their own process), the
    signal handlers are put back as they were and a command that succeeds returns (any other
    code raises ``SystemExit``)."""
    in_main_thread = threading.current_thread() is threading.main_thread()  # signal.signal's rule
    previous: dict[int, Any] = {}
    if in_main_thread:
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, _raise_interrupt)
    try:
        code = _run(argv)
    except KeyboardInterrupt:
        click.echo(INTERRUPTED, err=True)
        code = EXIT_INTERRUPTED
    finally:
        if in_main_thread:
            if argv is None:  # a real process on its way out: a late signal ends it at once
                for sig in previous:
                    signal.signal(sig, _exit_interrupted)
            else:
                for sig, handler in previous.items():
                    signal.signal(sig, handler)
    if argv is None and in_main_thread:
        # Done: every file is closed and published. Leave now, without the interpreter's exit
        # callbacks (the QP pool's thread join) and its finalisation, which resets the signal
        # handlers to the defaults: a Ctrl-C there would end the process by SIGINT (or print a
        # KeyboardInterrupt traceback from an atexit callback and exit 0).
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(code)
    if code:
        sys.exit(code)


if __name__ == "__main__":  # pragma: no cover
    main()
