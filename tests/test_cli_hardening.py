"""Every command hardened at the CLI: output folders checked before any work and
published whole, finite and ranged flags, stated size limits, training faults and restarts,
deterministic bytes, the umask, exit codes and interrupts.

Classes covered elsewhere (not repeated here): non-finite config values and the YAML cases
(``tests/test_config.py``), a replay row without its value
(``tests/test_platoon_scenarios_traces.py::test_cli_replay_refuses_a_trace_row_without_value``), the
staging and publish rules themselves and SIGKILL mid-publish (``tests/test_runtime_io.py``), divergence and
byte-identical files in the library (``tests/test_marl_train_faults.py``). Random bad flags:
``tests/test_cli_fuzz.py``; signals sent to real runs: ``tests/test_cli_faults.py``.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import signal
import stat
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from cli_helpers import assert_refused, safeplatoon
from conftest import Runner
from safeplatoon.commands import common
from safeplatoon.config import ConfigError
from safeplatoon.marl.mappo import RUN_COMPLETE
from safeplatoon.runtime.io import OUTPUT_MARKER

# A training of 2 updates of 16 transitions (steps 8, episodes 4, envs 2), a few seconds.
TINY_TRAIN = (
    "platoon:\n  steps: 8\nmappo:\n  batch_size: 16\n  minibatches: 1\n  epochs: 1\n  hidden: [8]\n"
    "  tensorboard: false\n"
)


def _tiny(tmp_path: Path) -> str:
    p = tmp_path / "tiny.yaml"
    p.write_text(TINY_TRAIN)
    return str(p)


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _command_args(cmd: str, tmp_path: Path) -> list[str]:
    """A valid, quick command line of each command, without --out."""
    return {
        "simulate": ["simulate", "--steps", "5"],
        "regions": ["regions", "--scenario", "brake", "--controllers", "m1", "--grid", "2", "--steps", "5"],
        "calibrate": ["calibrate", "--quick"],
        "train": ["train", "--method", "m2", "--episodes", "4", "--envs", "2", "--config", _tiny(tmp_path)],
        "reproduce": ["reproduce", "--quick"],
    }[cmd]


COMMANDS = ("simulate", "regions", "calibrate", "train", "reproduce")


# ------------------------------------------------------------------ output folders before any work
@pytest.mark.parametrize("cmd", COMMANDS)
@pytest.mark.parametrize("kind", ["proc", "parent-file", "empty", "is-file", "foreign"])
def test_bad_out_is_refused_before_any_work(
    tmp_path: Path, cli: Runner, monkeypatch: pytest.MonkeyPatch, cmd: str, kind: str
) -> None:
    (tmp_path / "file").write_text("x")
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    out, needle = {
        "proc": ("/proc/x", "cannot write"),
        "parent-file": (str(tmp_path / "file" / "sub"), "not a folder"),
        "empty": ("", "empty path"),
        "is-file": (str(tmp_path / "file"), "not a folder"),
        "foreign": (str(foreign), "did not write"),
    }[kind]
    if cmd == "train" and kind == "foreign":
        pytest.skip("train's run folder is live and shared (prepare_run_dir): other files are left alone")
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)  # --out "" must not mean the current folder
    args = _command_args(cmd, tmp_path)
    before = sorted(p.name for p in tmp_path.iterdir())
    # the work is never reached: any call would fail the test
    for target in ("simulate.run_backend", "regions.safety_regions", "calibrate.fit_predictor", "train.train",
                   "reproduce._reproduce"):
        monkeypatch.setattr(f"safeplatoon.commands.{target}", _no_work)
    assert_refused(cli(*args, "--out", out), "field 'out'", needle)
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    assert list(cwd.iterdir()) == []
    assert (foreign / "notes.txt").read_text() == "keep me" and len(list(foreign.iterdir())) == 1


def _no_work(*a: Any, **k: Any) -> None:
    raise AssertionError("work started before the output folder was checked")


# ------------------------------------------------------------------ second pass: limits and nonsense
# (the file system's name and path limits, the package's own folder, empty list items, --trace
# outside replay or too short, --cav-barrier without a layer; YAML keys given twice:
# tests/test_config.py)
WORK = {  # the work of each command: never reached by a refusal
    "simulate": "simulate.run_backend", "regions": "regions.safety_regions",
    "calibrate": "calibrate.fit_predictor", "train": "train.train", "reproduce": "reproduce._reproduce",
    "stress": "stress.stress_test", "sweep": "sweep.sweep",
}
ALL_COMMANDS = (*COMMANDS, "stress", "sweep")


def _all_args(cmd: str, tmp_path: Path) -> list[str]:
    tiny = _tiny(tmp_path)
    return {
        "stress": ["stress", "--controllers", "m1", "--episodes", "2", "--config", tiny],
        "sweep": ["sweep", "--methods", "m2", "--seeds", "0", "--episodes", "4", "--envs", "2",
                  "--config", tiny],
    }.get(cmd) or _command_args(cmd, tmp_path)


def _forbid_work(monkeypatch: pytest.MonkeyPatch) -> None:
    for target in WORK.values():
        monkeypatch.setattr(f"safeplatoon.commands.{target}", _no_work)


def _listing(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


@pytest.mark.parametrize("cmd", ALL_COMMANDS)
@pytest.mark.parametrize("kind", ["name", "path", "name-above"])
def test_out_beyond_the_file_system_limits_is_refused_before_any_work(
    tmp_path: Path, cli: Runner, monkeypatch: pytest.MonkeyPatch, cmd: str, kind: str
) -> None:
    """A folder name above NAME_MAX (last or inner component) or a path above PATH_MAX (less the
    room the files inside need): one line naming --out and the limit, no parent folder created."""
    name_max = os.pathconf(tmp_path, "PC_NAME_MAX")
    path_max = os.pathconf(tmp_path, "PC_PATH_MAX")
    deep = "/".join(["d" * 200] * (path_max // 201 + 1))  # every name legal, the path too long
    out, needles = {
        "name": (str(tmp_path / ("n" * (name_max + 1))), (f"is {name_max + 1} bytes", f"at most {name_max}",
                                                          "NAME_MAX")),
        "name-above": (str(tmp_path / "a" / ("n" * (name_max + 1)) / "b"), ("NAME_MAX",)),
        "path": (str(tmp_path / deep), ("(made absolute)", f"PATH_MAX {path_max}")),
    }[kind]
    _forbid_work(monkeypatch)
    args = _all_args(cmd, tmp_path)
    before = _listing(tmp_path)
    assert_refused(cli(*args, "--out", out), "field 'out'", *needles)
    assert _listing(tmp_path) == before  # no parent folder, no staging folder


def test_out_names_up_to_the_limit_work_through_the_console_script(tmp_path: Path) -> None:
    """A last name of exactly NAME_MAX bytes (its staging folder's name is shortened) and a path
    just within the stated path limit both publish their result; a rerun replaces it."""
    name_max = os.pathconf(tmp_path, "PC_NAME_MAX")
    out = tmp_path / ("o" * name_max)
    for steps in ("3", "4"):
        res = safeplatoon("simulate", "--steps", steps, "--out", str(out))
        assert res.returncode == 0, res.stderr
        assert (out / OUTPUT_MARKER).is_file() and (out / "trajectory.csv").is_file()
        assert [p.name for p in tmp_path.iterdir()] == [out.name]  # no staging folder left
    assert len((out / "trajectory.csv").read_text().splitlines()) == 1 + 4 * 8


def test_train_run_folder_near_the_limits(tmp_path: Path, cli: Runner) -> None:
    """train's run folder (no staging): one byte over NAME_MAX is refused, a name of exactly
    NAME_MAX bytes trains."""
    name_max = os.pathconf(tmp_path, "PC_NAME_MAX")
    assert_refused(cli(*_command_args("train", tmp_path), "--out", str(tmp_path / ("r" * (name_max + 1)))),
                   "field 'out'", "NAME_MAX")
    out = tmp_path / ("r" * name_max)
    res = cli(*_command_args("train", tmp_path), "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert {"policy.pt", "checkpoint.pt", RUN_COMPLETE} <= {p.name for p in out.iterdir()}


@pytest.mark.parametrize("cmd", ALL_COMMANDS)
@pytest.mark.parametrize("where", ["data/policies", "data/new/run", "", "new"])
def test_out_inside_the_installed_package_is_refused(
    tmp_path: Path, cli: Runner, monkeypatch: pytest.MonkeyPatch, cmd: str, where: str
) -> None:
    import safeplatoon

    pkg = Path(safeplatoon.__file__).resolve().parent
    before = _listing(pkg / "data")
    _forbid_work(monkeypatch)
    out = pkg / where if where else pkg
    assert_refused(cli(*_all_args(cmd, tmp_path), "--out", str(out)), "field 'out'",
                   "inside the installed package")
    link = tmp_path / "link"  # also through a symbolic link
    link.symlink_to(pkg / "data")
    assert_refused(cli(*_all_args(cmd, tmp_path), "--out", str(link / "x")), "inside the installed package")
    assert _listing(pkg / "data") == before and not (pkg / "new").exists()


@pytest.mark.parametrize(
    ("args", "field", "needle"),
    [
        (["simulate", "--steps", "3", "--cavs", "2,,4"], "field 'cavs'", "item 2 of 3 is empty"),
        (["simulate", "--steps", "3", "--cavs", "2,4,"], "field 'cavs'", "item 3 of 3 is empty"),
        (["regions", "--scenario", "brake", "--controllers", "m5,"], "field 'controllers'",
         "item 2 of 2 is empty"),
        (["regions", "--scenario", "brake", "--controllers", "m5,,m4"], "field 'controllers'",
         "item 2 of 3 is empty"),
        (["regions", "--scenario", "brake", "--controllers", " , "], "field 'controllers'", "empty list"),
        (["stress", "--controllers", "m5,", "--episodes", "2"], "field 'controllers'",
         "item 2 of 2 is empty"),
        (["stress", "--controllers", ",m5"], "field 'controllers'", "item 1 of 2 is empty"),
        (["sweep", "--methods", "m2,", "--seeds", "0"], "field 'methods'", "item 2 of 2 is empty"),
        (["sweep", "--methods", "m2,,m5", "--seeds", "0"], "field 'methods'", "item 2 of 3 is empty"),
    ],
)
def test_empty_list_items_are_refused(
    tmp_path: Path, cli: Runner, monkeypatch: pytest.MonkeyPatch, args: list[str], field: str, needle: str
) -> None:
    _forbid_work(monkeypatch)
    out = tmp_path / "o"
    assert_refused(cli(*args, "--out", str(out)), field, needle, "allowed:")
    assert not out.exists()


def test_list_flags_refuse_empty_items_and_take_spaces_around_items(tmp_path: Path, cli: Runner) -> None:
    assert_refused(cli("simulate", "--steps", "3", "--cavs", "2, ,4", "--out", str(tmp_path / "x")),
                   "field 'cavs'", "item 2 of 3 is empty")
    assert not (tmp_path / "x").exists()
    res = cli("regions", "--scenario", "brake", "--controllers", " m1 , m3", "--grid", "2", "--steps", "5",
              "--out", str(tmp_path / "r"))
    assert res.returncode == 0, res.stderr
    assert set(json.loads((tmp_path / "r" / "regions.json").read_text())) == {"m1", "m3"}
    res = cli("simulate", "--steps", "3", "--cavs", " 2, 4 ", "--out", str(tmp_path / "s"))
    assert res.returncode == 0, res.stderr
    assert json.loads((tmp_path / "s" / "config.json").read_text())["platoon"]["cavs"] == [2, 4]


def test_trace_outside_replay_and_too_short_traces_are_refused(tmp_path: Path) -> None:
    trace = tmp_path / "lead.csv"
    trace.write_text("t,v\n0,15\n2.5,10\n5,15\n")
    out = tmp_path / "o"
    res = safeplatoon("simulate", "--scenario", "brake", "--trace", str(trace), "--out", str(out))
    assert_refused(res, "field 'scenario.trace'", "only the replay scenario", "'brake'")
    replay = ["simulate", "--scenario", "replay", "--trace", str(trace)]
    res = safeplatoon(*replay, "--steps", "100", "--out", str(out))
    assert_refused(res, "field 'scenario.trace'", "spans t = 0..5 s", "the run needs t = 0..10 s",
                   "100 steps x 0.1 s")
    assert not out.exists()
    res = safeplatoon(*replay, "--steps", "50", "--out", str(out))
    assert res.returncode == 0, res.stderr  # exactly covered
    rows = [r for r in csv.DictReader((out / "trajectory.csv").open()) if r["vehicle"] == "0"]
    assert len(rows) == 50 and float(rows[25]["v"]) == pytest.approx(10.0)
    assert float(rows[-1]["v"]) == pytest.approx(14.8)  # t = 4.9 s; its last step heads for 5 s


@pytest.mark.parametrize(
    "args",
    [
        ["simulate", "--scenario", "sine", "--trace", "TRACE"],
        ["simulate", "--trace", "TRACE"],  # the default scenario (training)
        ["simulate", "--scenario", "replay", "--trace", "TRACE", "--start", "3", "--steps", "30"],
        ["simulate", "--config", "CONFIG"],  # a config file's trace with its default scenario
        ["regions", "--scenario", "brake", "--controllers", "m1", "--config", "CONFIG"],
        ["train", "--method", "m2", "--config", "CONFIG"],
    ],
)
def test_trace_refusals_in_every_command(
    tmp_path: Path, cli: Runner, monkeypatch: pytest.MonkeyPatch, args: list[str]
) -> None:
    trace = tmp_path / "lead.csv"
    trace.write_text("t,v\n0,15\n5,15\n")
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"scenario:\n  trace: {trace}\n")
    _forbid_work(monkeypatch)
    out = tmp_path / "o"
    args = [{"TRACE": str(trace), "CONFIG": str(cfg)}.get(a, a) for a in args]
    needle = "the run needs t = 3..6 s" if "--start" in args else "only the replay scenario"
    assert_refused(cli(*args, "--out", str(out)), "field 'scenario.trace'", needle)
    assert not out.exists()


@pytest.mark.parametrize(
    ("args", "names"),
    [
        (["simulate", "--controller", "m2"], "m2 runs"),
        (["simulate", "--controller", "m1"], "m1 runs"),
        (["simulate", "--controller", "linear"], "linear runs"),
        (["simulate", "--controller", "m2-robust"], "m2-robust runs"),
        (["train", "--method", "m2"], "m2 runs"),
        (["train", "--method", "m2-robust"], "m2-robust runs"),
        (["regions", "--scenario", "brake", "--controllers", "m1,m2"], "m1, m2 run"),
        (["stress", "--controllers", "m2,linear", "--episodes", "2"], "m2, linear run"),
    ],
)
@pytest.mark.parametrize("barrier", ["braking", "paper"])
def test_cav_barrier_without_a_layer_is_refused(
    tmp_path: Path, cli: Runner, monkeypatch: pytest.MonkeyPatch, args: list[str], names: str, barrier: str
) -> None:
    _forbid_work(monkeypatch)
    out = tmp_path / "o"
    res = cli(*args, "--cav-barrier", barrier, "--out", str(out))
    assert_refused(res, "field 'safety.cav_barrier'", f"{names} without a safety layer",
                   f"{barrier} is available for: ")
    if barrier == "braking":
        assert f"{barrier} is available for: m4, m5" in res.stderr  # the words of m3's refusal
    assert ("with --safety" in res.stderr) == (args[0] == "simulate")
    assert not out.exists()


def test_cav_barrier_with_a_layer_somewhere_still_runs(tmp_path: Path, cli: Runner) -> None:
    """m2 behind --safety takes the barrier (its layer runs it), and so does m1 behind a layer of
    the config file, while m2 alone is refused. (A list with one layered controller:
    tests/test_commands_regions.py, tests/test_commands_stress.py.)"""
    assert_refused(cli("simulate", "--controller", "m2", "--cav-barrier", "braking", "--steps", "5",
                       "--out", str(tmp_path / "x")), "field 'safety.cav_barrier'", "m2 runs without")
    res = cli("simulate", "--controller", "m2", "--safety", "coop", "--cav-barrier", "braking",
              "--steps", "5", "--out", str(tmp_path / "a"))
    assert res.returncode == 0, res.stderr
    assert json.loads((tmp_path / "a" / "metrics.json").read_text())["cav_barrier"] == "braking"
    yml = tmp_path / "coop.yaml"
    yml.write_text("safety: {mode: coop}\n")  # a layer from the config file counts too
    res = cli("simulate", "--controller", "m1", "--config", str(yml), "--cav-barrier", "braking",
              "--steps", "5", "--out", str(tmp_path / "b"))
    assert res.returncode == 0, res.stderr


def test_simulate_replaces_an_earlier_result_as_a_whole(tmp_path: Path, cli: Runner) -> None:
    out = tmp_path / "o"
    res = cli("simulate", "--steps", "20", "--plot", "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert {"h.png", "trajectory.csv", "metrics.json", "config.json", OUTPUT_MARKER} <= {
        p.name for p in out.iterdir()}
    res = cli("simulate", "--steps", "10", "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [OUTPUT_MARKER, "config.json", "metrics.json", "trajectory.csv"])  # no old figure beside
    assert len((out / "trajectory.csv").read_text().splitlines()) == 1 + 10 * 8  # 10 steps x 8 vehicles
    assert [p.name for p in tmp_path.iterdir()] == ["o"]  # no staging folder left


@pytest.mark.parametrize("error", [KeyboardInterrupt, RuntimeError])
def test_a_failure_while_writing_keeps_the_earlier_result(
    tmp_path: Path, cli: Runner, monkeypatch: pytest.MonkeyPatch, error: type[BaseException]
) -> None:
    out = tmp_path / "o"
    args = ["regions", "--scenario", "brake", "--controllers", "m1", "--grid", "3", "--steps", "20"]
    assert cli(*args, "--out", str(out)).returncode == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}

    def broken(*a: Any, **k: Any) -> None:  # regions.json is already in the staging folder here
        raise error("boom")

    monkeypatch.setattr("safeplatoon.commands.regions.plot_regions", broken)
    if error is KeyboardInterrupt:
        res = cli(*args, "--grid", "4", "--out", str(out))
        assert res.returncode == 130 and res.stderr.strip() == "safeplatoon: interrupted", res
    else:
        with pytest.raises(RuntimeError):
            cli(*args, "--grid", "4", "--out", str(out))
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert [p.name for p in tmp_path.iterdir()] == ["o"]


# ------------------------------------------------------------------ seeds and sizes
@pytest.mark.parametrize("cmd", ["simulate", "train", "calibrate"])
@pytest.mark.parametrize("seed", ["18446744073709551616", "4294967296", "-1", "1.5", "nan", "true"])
def test_seeds_outside_the_stated_range_are_refused(tmp_path: Path, cli: Runner, cmd: str, seed: str) -> None:
    out = tmp_path / "o"
    assert_refused(cli(*_command_args(cmd, tmp_path), f"--seed={seed}", "--out", str(out)),
                   "--seed", "0..4294967295")
    assert not out.exists()


def test_the_largest_seed_runs(tmp_path: Path, cli: Runner) -> None:
    res = cli("simulate", "--steps", "3", "--seed", str(2**32 - 1), "--out", str(tmp_path / "o"))
    assert res.returncode == 0, res.stderr


def test_simulate_steps_above_the_memory_estimate_are_refused(tmp_path: Path, cli: Runner) -> None:
    most = math.floor(4 * 2**30 / (8 * 600))  # steps x (n + 1) x 600 B within 4 GiB, n = 7
    for steps in (100_000_000, most + 1):
        res = cli("simulate", "--steps", str(steps), "--out", str(tmp_path / "o"))
        assert_refused(res, "platoon.steps", f"at most {most}", "GiB")
    yml = tmp_path / "n20.yaml"
    yml.write_text("platoon: {n: 20, cavs: [2, 4]}\n")
    most20 = math.floor(4 * 2**30 / (21 * 600))
    assert_refused(cli("simulate", "--config", str(yml), "--steps", str(most20 + 1), "--out",
                       str(tmp_path / "o")), f"at most {most20}")
    assert not (tmp_path / "o").exists()


def test_regions_and_train_sizes_are_refused_with_their_maximum(tmp_path: Path, cli: Runner) -> None:
    yml = tmp_path / "n200.yaml"
    yml.write_text("platoon: {n: 200, cavs: [2, 4]}\n")
    # 400^2 cells x 5 controllers x 201 vehicles x 400 B = 60 GiB
    assert_refused(cli("regions", "--scenario", "brake", "--controllers", "m1,m2,m3,m4,m5", "--grid", "400",
                       "--config", str(yml), "--out", str(tmp_path / "o")), "field 'grid'", "4.00 GiB")
    assert_refused(cli("regions", "--scenario", "brake", "--controllers", "m1", "--grid", "401",
                       "--out", str(tmp_path / "o")), "--grid", "2..400")
    # 2048-transition updates of 1000 steps: at most 10,000 updates = 20,480 episodes
    assert_refused(cli("train", "--method", "m2", "--episodes", "20481", "--out", str(tmp_path / "o")),
                   "mappo.episodes", "episodes <= 20480")
    assert_refused(cli("train", "--method", "m2", "--envs", "4097", "--out", str(tmp_path / "o")),
                   "--envs", "1..4096")
    big = tmp_path / "big.yaml"
    big.write_text("mappo: {batch_size: 1048576, envs: 16}\n")
    assert_refused(cli("train", "--method", "m2", "--config", str(big), "--out", str(tmp_path / "o")),
                   "mappo.batch_size", "GiB")
    assert not (tmp_path / "o").exists()
    assert common.MAX_UPDATES == 10_000 and common.MEMORY_BUDGET == 4 * 2**30  # the README's numbers


def test_driver_population_is_checked_when_the_config_is_resolved(tmp_path: Path, cli: Runner) -> None:
    # a cross-section check of population.check_config (noisy drivers own the HDV noise)
    yml = tmp_path / "d.yaml"
    yml.write_text("drivers: {population: noisy}\nplatoon: {hdv_noise_std: 0.1}\n")
    with pytest.raises(ConfigError, match=r"^field 'platoon.hdv_noise_std': population 'noisy'"):
        common.resolve(str(yml))  # the one place the commands resolve their config
    for cmd in ("simulate", "regions", "calibrate", "train"):
        out = tmp_path / "o"
        args = ["train", "--method", "m2"] if cmd == "train" else _command_args(cmd, tmp_path)
        assert_refused(cli(*args, "--config", str(yml), "--out", str(out)), "field 'platoon.hdv_noise_std'")
        assert not out.exists()


# ------------------------------------------------------------------ training at the CLI
def _train(cli: Runner, tmp_path: Path, out: Path, *extra: str) -> Any:
    return cli("train", "--method", "m2", "--episodes", "4", "--envs", "2", "--config", _tiny(tmp_path),
               "--out", str(out), *extra)


def test_training_killed_before_its_first_checkpoint_starts_again(
    tmp_path: Path, cli: Runner, monkeypatch: pytest.MonkeyPatch
) -> None:
    ref = tmp_path / "ref"
    assert _train(cli, tmp_path, ref).returncode == 0
    import safeplatoon.marl.mappo as mappo

    real = mappo.save_checkpoint

    def killed(*a: Any, **k: Any) -> None:
        raise KeyboardInterrupt  # Ctrl-C just before the first checkpoint: log.csv only

    for extra in ((), ("--resume",)):
        out = tmp_path / f"run{len(extra)}"
        monkeypatch.setattr(mappo, "save_checkpoint", killed)
        res = _train(cli, tmp_path, out)
        assert res.returncode == 130 and res.stderr.strip() == "safeplatoon: interrupted", res
        assert (out / "log.csv").is_file() and not (out / "checkpoint.pt").exists()
        monkeypatch.setattr(mappo, "save_checkpoint", real)
        res = _train(cli, tmp_path, out, *extra)  # a fresh start or --resume: both start again
        assert res.returncode == 0, res.stderr
        assert res.stdout.startswith("note: ") and "starting from scratch" in res.stdout
        assert (out / RUN_COMPLETE).is_file()
        for f in ("policy.pt", "checkpoint.pt"):
            assert _sha(out / f) == _sha(ref / f)


def test_divergence_exits_3_with_one_line_and_keeps_the_checkpoint(
    tmp_path: Path, cli: Runner, monkeypatch: pytest.MonkeyPatch
) -> None:
    import safeplatoon.marl.mappo as mappo

    real = mappo.MAPPOTrainer.minibatch_loss

    def faulty(self: Any, *args: Any) -> Any:
        L = real(self, *args)
        return L._replace(pg=L.pg * math.nan) if self.update + 1 == 2 else L  # update 2 diverges

    monkeypatch.setattr(mappo.MAPPOTrainer, "minibatch_loss", faulty)
    out = tmp_path / "run"
    res = _train(cli, tmp_path, out)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 3 and len(lines) == 1 and "Traceback" not in res.stderr, res
    assert "training diverged" in lines[0] and "kept the last good checkpoint" in lines[0]
    assert (out / "checkpoint.pt").is_file() and not (out / RUN_COMPLETE).exists()
    monkeypatch.setattr(mappo.MAPPOTrainer, "minibatch_loss", real)
    res = _train(cli, tmp_path, out, "--resume")  # the kept checkpoint resumes
    assert res.returncode == 0, res.stderr
    assert (out / RUN_COMPLETE).is_file()


@pytest.mark.slow
def test_same_seed_gives_identical_bytes_through_the_console_script(
    tmp_path: Path, cli_subprocess: Runner
) -> None:
    runs = [tmp_path / "a", tmp_path / "b"]
    for out in runs:
        res = cli_subprocess("train", "--method", "m4", "--episodes", "4", "--envs", "2", "--seed", "7",
                             "--config", _tiny(tmp_path), "--out", str(out))
        assert res.returncode == 0, res.stderr
    for f in ("policy.pt", "checkpoint.pt"):
        assert _sha(runs[0] / f) == _sha(runs[1] / f), f
    other = tmp_path / "c"
    assert cli_subprocess("train", "--method", "m4", "--episodes", "4", "--envs", "2", "--seed", "8",
                          "--config", _tiny(tmp_path), "--out", str(other)).returncode == 0
    assert _sha(other / "policy.pt") != _sha(runs[0] / "policy.pt")  # the check can fail


def _console(*args: str, umask: int | None = None, **kw: Any) -> subprocess.CompletedProcess[str]:
    exe = Path(sys.executable).with_name("safeplatoon")
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    return subprocess.run([str(exe), *args], capture_output=True, text=True, env=env, timeout=300,
                          preexec_fn=(lambda: os.umask(umask)) if umask is not None else None, **kw)


@pytest.mark.slow
@pytest.mark.parametrize("umask", [0o027])  # not the usual 022: group write and all other bits off
def test_files_written_by_the_cli_follow_the_umask(tmp_path: Path, umask: int) -> None:
    out = tmp_path / "sim"
    assert _console("simulate", "--steps", "5", "--out", str(out), umask=umask).returncode == 0
    run = tmp_path / "run"
    assert _console("train", "--method", "m2", "--episodes", "4", "--envs", "2", "--config",
                    _tiny(tmp_path), "--out", str(run), umask=umask).returncode == 0
    for folder in (out, run):
        assert stat.S_IMODE(folder.stat().st_mode) == 0o777 & ~umask
        files = [p for p in folder.iterdir() if p.is_file()]
        assert len(files) >= 3
        for p in files:
            assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~umask, p


# ------------------------------------------------------------------ exit codes and interrupts
def test_sigterm_ends_a_command_like_ctrl_c_and_the_handlers_are_restored(
    tmp_path: Path, cli: Runner, monkeypatch: pytest.MonkeyPatch
) -> None:
    import safeplatoon.commands.simulate as sim

    real = sim.run_backend

    def terminated(*a: Any, **k: Any) -> Any:
        res = real(*a, **k)
        os.kill(os.getpid(), signal.SIGTERM)  # delivered to the main thread: raises at once
        return res

    monkeypatch.setattr(sim, "run_backend", terminated)
    before = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    res = cli("simulate", "--steps", "5", "--out", str(tmp_path / "o"))
    assert res.returncode == 130 and res.stderr == "safeplatoon: interrupted\n" and res.stdout == "", res
    assert not (tmp_path / "o").exists()
    assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == before


LATE = """
import atexit, os, signal, sys
import safeplatoon.commands.simulate as sim
from safeplatoon.cli import main

real = sim.simulate_command

def then_ctrl_c(**kw):  # Ctrl-C right after the result was published and its line printed
    real(**kw)
    if MOMENT == "at-end":
        os.kill(os.getpid(), signal.SIGINT)

def late():  # the interpreter's exit callbacks, where the QP pool joins its threads
    os.kill(os.getpid(), signal.SIGINT)
    print("exit callback ran", flush=True)

sim.simulate_command = then_ctrl_c
atexit.register(late)
MOMENT, out = sys.argv[1:]
sys.argv = ["safeplatoon", "simulate", "--steps", "3", "--out", out]
main()
"""


@pytest.mark.slow
@pytest.mark.parametrize("moment", ["at-end", "at-exit"])
def test_a_late_ctrl_c_gives_no_traceback(tmp_path: Path, moment: str) -> None:
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    res = subprocess.run([sys.executable, "-c", LATE, moment, str(tmp_path / "o")], capture_output=True,
                         text=True, env=env, timeout=120)
    assert "-> " in res.stdout and (tmp_path / "o" / OUTPUT_MARKER).is_file()  # the command had finished
    if moment == "at-end":  # inside main: the one line and 130
        assert (res.returncode, res.stderr) == (130, "safeplatoon: interrupted\n"), res
    else:  # main leaves with os._exit: the exit callbacks never run, so nothing can interrupt them
        assert (res.returncode, res.stderr) == (0, ""), res
        assert "exit callback ran" not in res.stdout
