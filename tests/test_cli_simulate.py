"""``safeplatoon simulate`` through the real console script."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from cli_helpers import assert_refused, safeplatoon, safeplatoon_inprocess
from conftest import Runner

METRIC_KEYS = {
    "collision",
    "first_collision_time",
    "min_spacing",
    "min_h",
    "avg_time_headway",
    "aave",
    "relaxed_steps",
    "episode_return",
}


@pytest.mark.slow
def test_simulate_writes_trajectory_and_metrics(tmp_path: Path) -> None:
    out = tmp_path / "run"
    res = safeplatoon("simulate", "--scenario", "hdv-accel", "--steps", "200", "--plot", "--out", str(out))
    assert res.returncode == 0, res.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert METRIC_KEYS <= m.keys()
    assert m["collision"] is True and m["first_collision_time"] == pytest.approx(5.1)
    assert m["relaxed_steps"] == 0
    rows = list(csv.DictReader((out / "trajectory.csv").open()))
    assert list(rows[0].keys()) == ["t", "vehicle", "kind", "s", "v", "a", "h"]
    assert len(rows) == 200 * 8
    head = [r for r in rows if r["vehicle"] == "0"]
    assert all(r["kind"] == "head" and r["s"] == "" and r["h"] == "" for r in head)
    kinds = {r["vehicle"]: r["kind"] for r in rows}
    assert kinds["2"] == kinds["4"] == "cav" and kinds["5"] == "hdv"
    # h = s - tau v and a is the acceleration applied to the next step
    r1 = [r for r in rows if r["vehicle"] == "5"]
    assert float(r1[20]["h"]) == pytest.approx(float(r1[20]["s"]) - 0.3 * float(r1[20]["v"]))
    dv = float(r1[21]["v"]) - float(r1[20]["v"])
    assert dv == pytest.approx(0.1 * float(r1[20]["a"]))
    assert float(r1[20]["a"]) == pytest.approx(2.5)
    for name in ("spacing", "velocity", "h"):
        assert (out / f"{name}.png").stat().st_size > 1000


def test_config_file_and_flag_precedence(tmp_path: Path) -> None:
    yml = tmp_path / "c.yaml"
    yml.write_text(
        "platoon:\n  n: 5\n  cavs: [1, 3]\n  steps: 50\nscenario:\n  name: brake\n  magnitude: 2.0\n"
    )
    out = tmp_path / "o"
    res = safeplatoon("simulate", "--config", str(yml), "--steps", "40", "--out", str(out))
    assert res.returncode == 0, res.stderr
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["platoon"]["n"] == 5 and cfg["platoon"]["cavs"] == [1, 3]
    assert cfg["platoon"]["steps"] == 40  # the flag overrides the file
    assert cfg["scenario"]["magnitude"] == 2.0
    toml = tmp_path / "c.toml"
    toml.write_text('[platoon]\nn = 3\ncavs = [2]\nsteps = 30\n[scenario]\nname = "sine"\n')
    res = safeplatoon("simulate", "--config", str(toml), "--out", str(tmp_path / "o2"))
    assert res.returncode == 0, res.stderr
    rows = list(csv.DictReader((tmp_path / "o2" / "trajectory.csv").open()))
    assert len(rows) == 30 * 4


def test_replay_from_csv(tmp_path: Path) -> None:
    trace = tmp_path / "lead.csv"
    trace.write_text("t,velocity\n0,15\n5,10\n10,15\n")
    out = tmp_path / "o"
    res = safeplatoon(
        "simulate", "--scenario", "replay", "--trace", str(trace), "--steps", "80", "--out", str(out)
    )
    assert res.returncode == 0, res.stderr
    rows = [r for r in csv.DictReader((out / "trajectory.csv").open()) if r["vehicle"] == "0"]
    assert float(rows[50]["v"]) == pytest.approx(10.0)


def _bad_config(tmp_path: Path) -> str:
    p = tmp_path / "bad.yaml"
    p.write_text("platoon: [unclosed\n")
    return str(p)


def _unknown_field(tmp_path: Path) -> str:
    p = tmp_path / "unk.yaml"
    p.write_text("platoon:\n  nn: 3\n")
    return str(p)


def _corrupt_ckpt(tmp_path: Path) -> str:
    p = tmp_path / "c.pt"
    p.write_bytes(b"not a checkpoint at all")
    return str(p)


@pytest.mark.parametrize(
    ("args", "needles"),
    [
        (["--scenario", "teleport"], ["--scenario", "teleport", "brake"]),
        (["--controller", "m9"], ["--controller", "m1"]),
        (["--cavs", "2,9"], ["cavs", "1..7"]),
        (["--cavs", "0"], ["cavs"]),
        (["--cavs", "a,b"], ["cavs"]),
        (["--scenario", "brake", "--duration", "-1"], ["--duration", "scenario.duration", ">= 0"]),
        (["--config", "/nonexistent/c.yaml"], ["config", "cannot read"]),
        (["--config", "BAD"], ["config", "malformed"]),
        (["--config", "UNKNOWN"], ["platoon.nn", "unknown field"]),
        (["--controller", "m5", "--checkpoint", "/nonexistent.pt"], ["checkpoint", "does not exist"]),
        (["--controller", "m5", "--checkpoint", "CORRUPT"], ["checkpoint", "not a readable"]),
        (["--scenario", "replay"], ["scenario.trace"]),
        (["--scenario", "hdv-accel", "--vehicle", "12"], ["scenario.vehicle", "1..7"]),
        (["--n", "1"], ["platoon.n"]),
    ],
)
def test_bad_input_is_refused(tmp_path: Path, cli: Runner, args: list[str], needles: list[str]) -> None:
    subst = {"BAD": _bad_config, "UNKNOWN": _unknown_field, "CORRUPT": _corrupt_ckpt}
    args = [subst[a](tmp_path) if a in subst else a for a in args]
    out = tmp_path / "never"
    res = cli("simulate", *args, "--out", str(out))
    assert_refused(res, *needles)
    assert not out.exists()


def _red_pixels(frame: Image.Image) -> int:
    rgb = np.asarray(frame.convert("RGB"), dtype=np.int32)
    return int(((rgb[..., 0] > 200) & (rgb[..., 1] < 60) & (rgb[..., 2] < 60)).sum())


def test_simulate_animate_writes_gif(tmp_path: Path) -> None:
    """``--animate``: a GIF, one frame per step up to 100 steps, boxes coloured by kind, and the
    collision of HDV 5 (at 5.1 s, spacing <= 0 after it) outlined in red."""
    out = tmp_path / "run"
    res = safeplatoon("simulate", "--scenario", "hdv-accel", "--steps", "100", "--animate", "--out", str(out))
    assert res.returncode == 0, res.stderr
    with Image.open(out / "animation.gif") as im:
        assert im.format == "GIF"
        assert im.n_frames == 101  # states 0..100, stride ceil(100 / 100) = 1
        assert im.info["duration"] == 100  # 10 frames per second
        im.seek(0)
        first = im.convert("RGB")
        rgb = np.asarray(first, dtype=np.int32)
        cav = np.abs(rgb - np.array([0x1F, 0x77, 0xB4])).sum(-1) < 30
        assert cav.sum() > 200  # the two CAV boxes (and the legend patch) in the CAV colour
        red0 = _red_pixels(first)  # the legend's red outline only
        im.seek(80)  # t = 8 s: HDV 5 has run into CAV 4
        assert _red_pixels(im) > red0 + 20
        assert np.asarray(im.convert("RGB")).tobytes() != first.tobytes()


def test_simulate_flag_runs_the_matching_policy(cli: Runner, tmp_path: Path) -> None:
    """``--controller m5 --cav-barrier braking`` runs m5-braking: scenario 1 without relaxation and
    with the CAVs' h >= 0; ``--controller m1 --safety coop --cav-barrier braking`` puts M1 behind a
    braking layer. Refusals: m3 has no braking variant; an unknown barrier."""
    res = cli("simulate", "--scenario", "brake", "--controller", "m5", "--cav-barrier", "braking",
              "--out", str(tmp_path / "a"))
    assert res.returncode == 0, res.stderr
    met = json.loads((tmp_path / "a" / "metrics.json").read_text())
    assert (met["controller"], met["cav_barrier"], met["relaxed_steps"]) == ("m5-braking", "braking", 0)
    assert met["min_h"] >= -1e-9 and not met["collision"]
    res = cli("simulate", "--scenario", "brake", "--steps", "200", "--controller", "m1", "--safety", "coop",
              "--cav-barrier", "braking", "--out", str(tmp_path / "b"))
    assert res.returncode == 0, res.stderr
    met = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert met["cav_barrier"] == "braking"
    cfg = json.loads((tmp_path / "b" / "config.json").read_text())
    assert cfg["safety"]["cav_barrier"] == "braking"
    res = cli("simulate", "--controller", "m5", "--steps", "5", "--out", str(tmp_path / "c"))
    assert "cav_barrier" not in json.loads((tmp_path / "c" / "metrics.json").read_text())  # as before
    res = cli("simulate", "--controller", "m3", "--cav-barrier", "braking", "--out", str(tmp_path / "d"))
    assert_refused(res, "field 'safety.cav_barrier'", "m3")
    assert_refused(cli("simulate", "--cav-barrier", "cbf", "--out", str(tmp_path / "e")), "cav-barrier")
    assert not (tmp_path / "d").exists() and not (tmp_path / "e").exists()
def test_the_controller_name_is_resolved_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``simulate --controller m5 --cav-barrier braking``: the name is looked up in the registry
    once (``methods.get_method``, spied on in every module that holds it), at the command, and the
    run is m5-braking's; below it the Method is passed down. An unknown name given to the command
    itself is the one ConfigError line of before."""
    import sys

    import safeplatoon.commands.simulate as sim
    import safeplatoon.evaluation.controllers
    import safeplatoon.marl.policy
    import safeplatoon.marl.safety_head  # noqa: F401  (every module that could look a name up)
    import safeplatoon.methods as methods
    from safeplatoon.config import ConfigError

    looked_up: list[str] = []
    real = methods.get_method

    def spy(method_id: str, field: str = "method") -> methods.Method:
        looked_up.append(method_id)
        return real(method_id, field)

    for name, mod in list(sys.modules.items()):
        if name.startswith("safeplatoon") and getattr(mod, "get_method", None) is real:
            monkeypatch.setattr(mod, "get_method", spy)
    res = safeplatoon_inprocess("simulate", "--scenario", "brake", "--controller", "m5", "--cav-barrier",
                                "braking", "--steps", "40", "--out", str(tmp_path / "a"))
    assert res.returncode == 0, res.stderr
    assert looked_up == ["m5"]
    met = json.loads((tmp_path / "a" / "metrics.json").read_text())
    assert (met["controller"], met["cav_barrier"], met["safety"]) == ("m5-braking", "braking", "coop-cp")
    with pytest.raises(ConfigError) as err:
        sim.simulate_command(scenario=None, magnitude=None, duration=None, start=None, vehicle=None,
                             period=None, trace=None, controller="m9", checkpoint=None, steps=None,
                             seed=None, n_vehicles=None, cavs=None, config_file=None, plot=False,
                             out=str(tmp_path / "b"))
    assert str(err.value) == f"field 'controller': got 'm9'; allowed: {', '.join(methods.METHOD_IDS)}"
    assert not (tmp_path / "b").exists()
