"""Command-line interface: only the click wiring of the commands in :mod:`safeplatoon.commands`.

Bad input is refused before any work with one line naming the field and what is allowed, exit
code 2, no traceback, and no output folder left behind. Each command's module is imported when
that command runs (a deferred import, not a cycle: ``--help`` and argument errors then answer
without loading torch, numba and matplotlib).
"""

from __future__ import annotations

import sys
from typing import Any

import click

from . import threads
from .config import SAFETY_MODES, SCENARIOS, ConfigError
from .drivers import POPULATIONS
from .methods import METHOD_IDS, TRAINABLE
from .progress import progress_enabled
from .train_mix import TRAIN_MIXES


def _fail(msg: str) -> None:
    click.echo(f"safeplatoon: error: {msg}", err=True)
    sys.exit(2)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="safeplatoon")
def cli() -> None:
    """Safe multi-agent RL control of mixed-autonomy platoons."""


@cli.command()
@click.option("--scenario", type=click.Choice(SCENARIOS), default=None,
              help="Disturbance scenario (default: from --config, else training).")
@click.option("--magnitude", type=float, default=None, help="Disturbance magnitude (m/s^2).")
@click.option("--duration", type=float, default=None, help="Disturbance duration (s).")
@click.option("--start", type=float, default=None, help="Disturbance start time (s).")
@click.option("--vehicle", type=int, default=None, help="Disturbed vehicle index.")
@click.option("--period", type=float, default=None, help="Sine period (s).")
@click.option("--trace", type=str, default=None, help="CSV head-velocity trace (replay).")
@click.option("--controller", type=click.Choice(METHOD_IDS), default="m1", show_default=True)
@click.option("--checkpoint", type=str, default=None, help="Policy checkpoint (m2-m5).")
@click.option("--safety", type=click.Choice(SAFETY_MODES), default=None,
              help="CBF safety layer behind the controller (default: from --config, else none).")
@click.option("--steps", type=click.IntRange(min=1), default=None, help="Steps (default 1000).")
@click.option("--seed", type=click.IntRange(min=0), default=None)
@click.option("--n", "n_vehicles", type=int, default=None, help="Vehicles behind the head.")
@click.option("--cavs", type=str, default=None, help="CAV positions, e.g. 2,4.")
@click.option("--config", "config_file", type=str, default=None, help="YAML or TOML config.")
@click.option("--plot", is_flag=True, help="Also write spacing/velocity/h figures.")
@click.option("--animate", is_flag=True,
              help="Also write animation.gif: the platoon on the road (at most 100 frames, 10 s).")
@click.option("--out", type=str, required=True, help="Output folder.")
def simulate(**kw: Any) -> None:
    """Simulate one platoon and write trajectory.csv and metrics.json."""
    from .commands.simulate import simulate_command  # deferred (module docstring)

    simulate_command(**kw)


@cli.command()
@click.option("--out", type=str, default="results", show_default=True, help="Output folder.")
@click.option("--quick", is_flag=True, help="Tiny budget: small grids, short runs (tests).")
@click.option("--retrain", is_flag=True, help="Retrain the predictor and M2-M5 from scratch first.")
def reproduce(out: str, quick: bool, retrain: bool) -> None:
    """Reproduce the paper's Section IV (Figs. 2-7, Table I, claims) into --out."""
    from .commands.reproduce import reproduce_command  # deferred (module docstring)

    reproduce_command(out=out, quick=quick, retrain=retrain)


@cli.command()
@click.option("--method", type=click.Choice(TRAINABLE), required=True,
              help="m2: no safety layer; m3/m4/m5: non-cooperative / cooperative / cooperative + CP.")
@click.option("--episodes", type=click.IntRange(min=1), default=None,
              help="Episodes over all envs (default 450, paper IV-A).")
@click.option("--seed", type=click.IntRange(min=0), default=None, help="Seed (default 0).")
@click.option("--envs", type=click.IntRange(min=1), default=None,
              help="Parallel environments, a divisor of the batch (default 16).")
@click.option("--config", "config_file", type=str, default=None, help="YAML or TOML config.")
@click.option("--resume", is_flag=True, help="Continue the interrupted run in --out.")
@click.option("--out", type=str, required=True, help="Output folder.")
def train(**kw: Any) -> None:
    """Train a MAPPO policy (M2-M5) and write checkpoint.pt, policy.pt and log.csv."""
    from .commands.train import train_command  # deferred (module docstring)

    train_command(**kw)


@cli.command()
@click.option("--methods", type=str, required=True, help="Comma-separated trainable methods, e.g. m2,m5.")
@click.option("--seeds", type=str, required=True, help="A-B (inclusive), k or a,b,c.")
@click.option("--episodes", type=click.IntRange(min=1), default=None,
              help="Episodes over all envs per run (default 450, paper IV-A).")
@click.option("--envs", type=click.IntRange(min=1), default=None, help="Parallel environments per run.")
@click.option("--drivers", type=click.Choice(POPULATIONS), default=None, help="HDV driver population.")
@click.option("--train-mix", type=click.Choice(TRAIN_MIXES), default=None,
              help="Training mix (default paper).")
@click.option("--config", "config_file", type=str, default=None, help="YAML or TOML config.")
@click.option("--address", type=str, default=None,
              help="Join a running Ray cluster (HOST:PORT); default: a local Ray on this machine.")
@click.option("--num-cpus", type=click.IntRange(min=1), default=None,
              help="CPUs of the local Ray (default: this machine's cores).")
@click.option("--out", type=str, required=True, help="Sweep folder (DIR/<method>/seed<k>/).")
def sweep(**kw: Any) -> None:
    """Train every (method, seed) as a Ray task into --out (resumable) and write summary.json/.csv."""
    from .commands.sweep import sweep_command  # deferred (module docstring)

    sweep_command(**kw)


@cli.command()
@click.option("--scenario", type=click.Choice(("brake", "hdv-accel")), required=True)
@click.option("--controllers", type=str, required=True, help="Comma-separated, e.g. m1,m2,m5.")
@click.option("--grid", type=click.IntRange(min=2, max=400), default=25, show_default=True,
              help="Points per axis.")
@click.option("--magnitudes", type=str, default=None, help="LO:HI in m/s^2 (default per scenario).")
@click.option("--durations", type=str, default=None, help="LO:HI in s (default 1:8).")
@click.option("--steps", type=click.IntRange(min=1), default=None, help="Steps per run (default 1000).")
@click.option("--config", "config_file", type=str, default=None, help="YAML or TOML config.")
@click.option("--out", type=str, required=True, help="Output folder.")
def regions(**kw: Any) -> None:
    """Safety-guaranteed regions (paper Fig. 3) over a magnitude x duration grid."""
    from .commands.regions import regions_command  # deferred (module docstring)

    regions_command(**kw)


@cli.command()
@click.option("--out", type=str, required=True, help="Output folder.")
@click.option("--config", "config_file", type=str, default=None, help="YAML or TOML config.")
@click.option("--seed", type=click.IntRange(min=0), default=None)
@click.option("--controller", type=click.Choice(METHOD_IDS), default="m1", show_default=True,
              help="CAV behaviour the data is collected with.")
@click.option("--checkpoint", type=str, default=None, help="Policy checkpoint (m2-m5).")
@click.option("--quick", is_flag=True, help="Tiny data and training (seconds; smoke tests).")
def calibrate(**kw: Any) -> None:
    """Train the acceleration predictors and calibrate the conformal bound (paper Sec. III-C):
    writes predictor.pt, coverage.json and conformal.png."""
    from .commands.calibrate import calibrate_command  # deferred (module docstring)

    calibrate_command(**kw)


def main(argv: list[str] | None = None) -> None:
    try:
        threads.check()  # the package applied the thread settings on import (safeplatoon.threads)
    except ValueError as e:
        _fail(str(e))
    try:
        progress_enabled()  # refuses a bad SAFEPLATOON_PROGRESS before any work
        cli.main(args=argv, prog_name="safeplatoon", standalone_mode=False)
    except click.exceptions.Exit as e:
        sys.exit(e.exit_code)
    except click.exceptions.Abort:
        _fail("aborted")
    except click.ClickException as e:
        _fail(e.format_message().replace("\n", " "))
    except ConfigError as e:
        _fail(str(e))


if __name__ == "__main__":  # pragma: no cover
    main()
