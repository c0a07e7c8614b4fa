"""The shipped clairvoyant reference regions: the loader refuses every kind of damage, the 12 x 12
evaluation equals independent single runs, and no controller saves a cell where no controller can."""

from __future__ import annotations

import copy
import hashlib
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import torch

from safeplatoon.config import ConfigError, build_config
from safeplatoon.evaluation.controllers import make_controller
from safeplatoon.evaluation.reference_regions import (
    REFERENCE_FILE,
    check_reference_setting,
    compare,
    load_reference,
    plot_over_reference,
    reference_region,
    reference_regions,
)
from safeplatoon.evaluation.regions import Region
from safeplatoon.loop.controllers import CarFollowingController
from safeplatoon.loop.rollout import run
from safeplatoon.methods import get_method
from safeplatoon.platoon.scenarios import Scenario
from safeplatoon.presets import with_drivers

# the files as they were given to the project (../shared/data/oracle-regions/)
SHA256 = {
    "regions.json": "08236130925de22d1ad177be8ee99043d2bc65b5a648fc0b6fc852b362b8063e",
    "README.md": "d6622ba5eae00cda4289ba2f158062773a86594abc2d90824f93cc858f5a65f1",
}


def test_shipped_files_are_the_given_ones_and_load() -> None:
    for name, digest in SHA256.items():
        assert hashlib.sha256((REFERENCE_FILE.parent / name).read_bytes()).hexdigest() == digest
    ref = load_reference()
    assert ref.magnitudes.shape == ref.durations.shape == (12,)
    assert torch.allclose(ref.magnitudes, torch.linspace(1, 8, 12, dtype=torch.float64), atol=1e-15, rtol=0)
    assert int(ref.saved["brake"].sum()) == 144 and int(ref.saved["hdv-accel"].sum()) == 85
    assert ref.necessary["brake"] is None
    bound = ref.necessary["hdv-accel"]
    assert bound is not None and int(bound.sum()) == 95
    # the README's picture: short pulses are saveable at every magnitude, long strong ones are not
    assert bool(ref.saved["hdv-accel"][:, 0].all()) and not bool(ref.saved["hdv-accel"][-1, -1])
    assert abs(ref.cell_area - (7 / 11) ** 2) < 1e-15


def _data() -> dict[str, Any]:
    return json.loads(REFERENCE_FILE.read_text())


def _set(path: tuple[Any, ...], value: Any) -> Callable[[dict[str, Any]], None]:
    def f(d: dict[str, Any]) -> None:
        x = d
        for p in path[:-1]:
            x = x[p]
        x[path[-1]] = value

    return f


def _drop(key: str, inside: str | None = None) -> Callable[[dict[str, Any]], None]:
    def f(d: dict[str, Any]) -> None:
        del (d[inside] if inside else d)[key]

    return f


def _move_oracle_outside_bound(d: dict[str, Any]) -> None:
    o = d["hdv-accel"]["oracle"]
    assert o[11][11] == 0 and d["hdv-accel"]["necessary_bound"][11][11] == 0 and o[0][0] == 1
    o[11][11], o[0][0] = 1, 0  # same total (85), one cell where no controller can save it


DAMAGE = [
    (_drop("brake"), "missing key(s) brake"),
    (_drop("grid"), "missing key(s) grid"),
    (_set(("rows",), "duration"), "rows/cols must be 'magnitude'/'duration'"),
    (_set(("grid",), [1.0] * 12), "grid must be linspace(1, 8, 12)"),
    (_set(("grid",), list(torch.linspace(1, 8, 11).tolist())), "grid must be linspace(1, 8, 12)"),
    (_set(("grid",), ["1"] * 12), "grid must be linspace(1, 8, 12)"),
    (_set(("grid", 3), 2.9090909), "grid must be linspace(1, 8, 12)"),
    (_set(("cell_area",), 0.5), "cell_area must be"),
    (_set(("brake",), [1, 2]), "brake must be an object with an 'oracle' matrix"),
    (_drop("oracle", "brake"), "brake must be an object with an 'oracle' matrix"),
    (_set(("brake", "oracle"), [[1] * 12] * 11), "brake.oracle must be a 12 x 12 list of lists"),
    (_set(("brake", "oracle", 4), [1] * 13), "brake.oracle must be a 12 x 12 list of lists"),
    (_set(("brake", "oracle", 2, 2), 2), "brake.oracle must hold only the integers 0 and 1"),
    (_set(("brake", "oracle", 2, 2), True), "brake.oracle must hold only the integers 0 and 1"),
    (_set(("brake", "oracle", 2, 2), 1.0), "brake.oracle must hold only the integers 0 and 1"),
    (_set(("brake", "oracle", 2, 2), 0), "brake.oracle saves 143 cells; the reference saves 144"),
    (_set(("hdv-accel", "oracle", 11, 0), 0), "hdv-accel.oracle saves 84 cells; the reference saves 85"),
    (_drop("necessary_bound", "hdv-accel"), "hdv-accel must have a 'necessary_bound' matrix"),
    (_set(("hdv-accel", "necessary_bound", 0), [1] * 11), "hdv-accel.necessary_bound must be a 12 x 12"),
    (_set(("hdv-accel", "necessary_bound", 11, 11), 1),
     "necessary_bound allows 96 cells; the reference's allows 95"),
    (_move_oracle_outside_bound, "hdv-accel.oracle saves a cell outside hdv-accel.necessary_bound"),
]


@pytest.mark.parametrize(("damage", "message"), DAMAGE)
def test_loader_refuses_each_damage(
    tmp_path: Path, damage: Callable[[dict[str, Any]], None], message: str
) -> None:
    d = copy.deepcopy(_data())
    damage(d)
    p = tmp_path / "regions.json"
    p.write_text(json.dumps(d))
    with pytest.raises(ConfigError) as e:
        load_reference(p)
    assert message in str(e.value) and str(p) in str(e.value)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize(
    ("content", "message"),
    [(b'{"grid": [1, 2', "is not valid JSON"), (b"[1, 2]", "must hold a JSON object"),
     (b"\xff\xfe", "cannot be read"), (None, "cannot be read")],
)
def test_loader_refuses_unreadable_files(tmp_path: Path, content: bytes | None, message: str) -> None:
    p = tmp_path / "regions.json"
    if content is not None:
        p.write_bytes(content)
    with pytest.raises(ConfigError, match=message):
        load_reference(p)


def test_the_unchanged_copy_loads(tmp_path: Path) -> None:
    p = tmp_path / "regions.json"
    p.write_text(json.dumps(_data()))  # re-serialised: the checks read values, not bytes
    assert torch.equal(load_reference(p).saved["hdv-accel"], load_reference().saved["hdv-accel"])


def test_grid_evaluation_equals_independent_single_runs() -> None:
    """M1 on the reference grid (one batched run per scenario) against single runs of the
    simulator built here, not through the region episodes."""
    cfg = build_config({})
    pc, ref = cfg.platoon, load_reference()
    regs = reference_regions(cfg, {"m1": CarFollowingController(pc)}, ref)
    assert int(regs["brake"]["m1"].safe.sum()) == 144
    assert int(regs["hdv-accel"]["m1"].safe.sum()) == 38
    cells = {"brake": [(11, 11)], "hdv-accel": [(0, 11), (2, 2), (2, 3), (11, 1), (11, 2)]}
    seen = set()
    for scen, ijs in cells.items():
        for i, j in ijs:
            m, d = ref.magnitudes[i].item(), ref.durations[j].item()
            kw = {"start": 1.0, "vehicle": 5 if scen == "hdv-accel" else 0}
            scenario = Scenario(scen, pc, 1, magnitude=m, duration=d, **kw)
            one = run(cfg, CarFollowingController(pc), scenario=scenario)
            saved = not bool(one.metrics["collision"][0])
            assert bool(regs[scen]["m1"].safe[i, j]) == saved
            assert regs[scen]["m1"].min_h[i, j].item() == one.metrics["min_h"][0].item()
            seen.add(saved)
    assert seen == {True, False}  # the cells checked include saved and lost ones


@pytest.mark.slow
def test_no_controller_saves_a_cell_the_reference_rules_out(tmp_path: Path) -> None:
    """M1, M5 (paper barrier) and M5-braking on both reference grids: none saves a brake cell
    the reference does not (it saves all 144) nor an hdv-accel cell outside the necessary bound;
    the counts are the measured ones (M5 65 / 70)."""
    cfg = with_drivers(build_config({}), "paper")
    ref = load_reference()
    ctrls = {n: make_controller(get_method(n), cfg, None) for n in ("m1", "m5", "m5-braking")}
    regs = reference_regions(cfg, ctrls, ref)
    got = {s: {n: compare(r, ref, s) for n, r in rs.items()} for s, rs in regs.items()}
    for s, cs in got.items():
        for n, c in cs.items():
            assert c.outside_bound == () and c.beyond == (), (s, n)
            assert c.saved + len(c.missed) == c.reference_saved
    assert {n: c.saved for n, c in got["brake"].items()} == {"m1": 144, "m5": 65, "m5-braking": 144}
    assert {n: c.saved for n, c in got["hdv-accel"].items()} == {"m1": 38, "m5": 70, "m5-braking": 53}
    # the stacked run of the learned M5 equals its own single runs (a saved and a lost cell)
    pc = cfg.platoon
    for i, j, saved in ((0, 11, True), (11, 11, False)):
        scen = Scenario("brake", pc, 1, magnitude=ref.magnitudes[i].item(), duration=ref.durations[j].item(),
                        start=1.0, vehicle=0)
        one = run(cfg, make_controller(get_method("m5"), cfg, None), scenario=scen)
        assert bool(regs["brake"]["m5"].safe[i, j]) == (not bool(one.metrics["collision"][0])) == saved
        # a batch of 432 platoons there, of 1 here: equal to rounding (5e-8 m measured), not bit for bit
        got = regs["brake"]["m5"].min_h[i, j].item()
        assert got == pytest.approx(one.metrics["min_h"][0].item(), abs=1e-6)
    path = plot_over_reference(regs["hdv-accel"], ref, "hdv-accel", tmp_path / "r.png")
    assert path.stat().st_size > 1000


def test_compare_counts_the_cells_of_a_hand_made_region() -> None:
    ref = load_reference()
    safe = ref.saved["hdv-accel"].clone()
    safe[0, 0] = False  # a cell the reference saves: missed
    safe[2, 10] = True  # not saved by the reference, inside the necessary bound: beyond only
    safe[11, 11] = True  # outside the necessary bound: beyond and outside
    z = torch.zeros(12, 12, dtype=torch.float64)
    c = compare(Region(ref.magnitudes.clone(), ref.durations.clone(), safe, z, z), ref, "hdv-accel")
    assert (c.saved, c.cells, c.reference_saved, c.necessary_allowed) == (86, 144, 85, 95)
    assert c.missed == ((0, 0),) and c.beyond == ((2, 10), (11, 11)) and c.outside_bound == ((11, 11),)
    assert c.to_json()["outside_bound"] == [[11, 11]]
    b = compare(reference_region(ref, "brake"), ref, "brake")
    assert (b.saved, b.missed, b.beyond, b.outside_bound, b.necessary_allowed) == (144, (), (), (), None)
    other = Region(torch.linspace(1, 8, 12, dtype=torch.float32).double() + 1e-3, ref.durations, safe, z, z)
    with pytest.raises(ValueError, match="not on the reference's grid"):
        compare(other, ref, "hdv-accel")


@pytest.mark.parametrize(
    ("update", "field"),
    [({"platoon": {"n": 8}}, "platoon.n"), ({"platoon": {"cavs": [2, 5]}}, "platoon.cavs"),
     ({"platoon": {"steps": 999}}, "platoon.steps"), ({"platoon": {"dt": 0.05}}, "platoon.dt"),
     ({"platoon": {"hdv_noise_std": 0.1}}, "platoon.hdv_noise_std"),
     ({"drivers": {"population": "noisy"}}, "drivers.population"),
     ({"scenario": {"start": 2.0}}, "scenario.start"), ({"backend": "sumo"}, "backend")],
)
def test_reference_setting_refuses_other_physics(update: dict[str, Any], field: str) -> None:
    with pytest.raises(ConfigError, match=f"field '{field}'"):
        check_reference_setting(build_config(update))


def test_reference_setting_accepts_observation_changes() -> None:
    check_reference_setting(build_config({}))
    check_reference_setting(build_config({"v2v": {"delay_steps": 5}, "safety": {"cav_barrier": "braking"}}))
