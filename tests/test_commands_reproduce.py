"""``safeplatoon reproduce --quick`` end to end, with the schema of every output file."""

from __future__ import annotations

import csv
import hashlib
import json
import re
from pathlib import Path

import pytest

from cli_helpers import assert_refused, safeplatoon

METHODS = ["m1", "m2", "m3", "m4", "m5"]
BRAKING = ["m4-braking", "m5-braking"]  # section "A braking-aware barrier"
ROBUST = ["m2-robust", "m5-robust"]  # the robust-mix policies


@pytest.fixture(scope="module")
def quick_results(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``reproduce --quick`` with the default workers (this machine's cores: Ray tasks on 2+)."""
    out = tmp_path_factory.mktemp("quick") / "results"
    res = safeplatoon("reproduce", "--quick", "--out", str(out))
    assert res.returncode == 0, res.stderr
    return out


@pytest.mark.slow
def test_reproduce_quick_outputs(quick_results: Path) -> None:
    out = quick_results
    # table.csv: method, avg_time_headway, aave for M1..M5
    rows = list(csv.DictReader((out / "table.csv").open()))
    assert [r["method"] for r in rows] == METHODS
    assert list(rows[0]) == ["method", "avg_time_headway", "aave"]
    for r in rows:
        assert float(r["avg_time_headway"]) > 0 and float(r["aave"]) >= 0
    # regions.json: {scenario: {controller: {area, safe, magnitudes, durations}}}
    reg = json.loads((out / "regions.json").read_text())
    assert set(reg) == {"brake", "hdv-accel"}
    for scen in reg.values():
        assert set(scen) == set(METHODS) | set(BRAKING)
        for v in BRAKING:  # the variants' grids also hold the CAVs' own minima per cell
            assert len(scen[v]["cav_min_h"]) == len(scen[v]["magnitudes"])
        for r in scen.values():
            M, D = len(r["magnitudes"]), len(r["durations"])
            assert len(r["safe"]) == M and all(len(row) == D for row in r["safe"])
            assert all(c in (0, 1) for row in r["safe"] for c in row)
            cell = (r["magnitudes"][1] - r["magnitudes"][0]) * (r["durations"][1] - r["durations"][0])
            assert abs(r["area"] - sum(map(sum, r["safe"])) * cell) < 1e-9
    # claims.json: list of claims with measured numbers and a boolean verdict
    claims = json.loads((out / "claims.json").read_text())
    assert len(claims) >= 12
    ids = {c["id"] for c in claims}
    assert {
        "sc1_m2_collides",
        "sc2_m4_m5_h_nonnegative",
        "region_sc1_m5_over_m2",
        "table_th_m5_near_m2",
    } <= ids
    for c in claims:
        assert set(c) >= {"id", "claim", "paper", "measured", "reproduced", "test"}
        assert isinstance(c["reproduced"], bool)
        # across seeds: seed 0 is the record itself; holds_in counts the per-seed verdicts
        assert c["per_seed"][0] == {"seed": 0, "measured": c["measured"], "reproduced": c["reproduced"]}
        k = sum(r["reproduced"] for r in c["per_seed"])
        n = len(c["per_seed"])
        assert c["holds_in"] == [k, n] and c["verdict"] == f"holds in {k} of {n} seeds"
        assert [r["seed"] for r in c["per_seed"]] == sorted({r["seed"] for r in c["per_seed"]})
    braking = [c["id"] for c in claims if c["id"].startswith("braking_")]
    cycles = [c["id"] for c in claims if c["id"].startswith("cycles_")]  # section "Drive cycles", last
    # after the paper's claims
    assert braking + cycles == [c["id"] for c in claims[-len(braking) - len(cycles):]]
    assert len(cycles) == 5 and json.loads((out / "cycles.json").read_text())["steps"] == 300
    assert {"braking_sc1_no_relaxation", "braking_brake_grid_no_relaxation", "braking_sc2_no_cells_lost",
            "braking_equilibrium_gap_price"} <= set(braking)
    brows = list(csv.DictReader((out / "table_braking.csv").open()))
    assert [(r["method"], r["cav_barrier"]) for r in brows] == [
        ("m4", "paper"), ("m4-braking", "braking"), ("m5", "paper"), ("m5-braking", "braking")]
    assert set(json.loads((out / "cases.json").read_text())["braking"]) >= {"scenario1", "held_out"}
    seeds = json.loads((out / "seeds.json").read_text())
    assert seeds["seeds"] == [r["seed"] for r in claims[0]["per_seed"]]
    t = seeds["table"]["m2"]["avg_time_headway"]
    assert t["n"] == len(seeds["seeds"]) and t["mean"] == pytest.approx(sum(t["values"]) / t["n"])
    assert t["values"][0] == pytest.approx(float(rows[1]["avg_time_headway"]), abs=1e-6)  # seed 0 = table.csv
    # the drive cycles' claims are checked on every shipped seed of M2 and M5 too (their own job)
    for c in claims:
        if c["id"].startswith("cycles_"):
            assert [r["seed"] for r in c["per_seed"]] == seeds["seeds"], c["id"]
    seed_rows = json.loads((out / "cycles.json").read_text())["seed_rows"]
    want = sorted(f"{m}/seed{k}" for m in ("m2", "m5") for k in seeds["seeds"][1:])
    assert sorted(seed_rows["urban"]) == want
    srows = list(csv.DictReader((out / "table_seeds.csv").open()))
    assert [r["method"] for r in srows] == ["m2", "m3", "m4", "m5"]
    extras = json.loads((out / "extras.json").read_text())
    assert {"linear", "linear-noncoop", "linear-coop", "linear-cp"} <= set(extras["table"])
    assert set(extras["areas"]["brake"]) == set(extras["table"])
    # report.md embeds the figures, which exist
    report = (out / "report.md").read_text()
    figs = [ln.split("](")[1].rstrip(")\n") for ln in report.splitlines() if ln.startswith("![")]
    assert len(figs) >= 10
    for f in figs:
        assert (out / f).stat().st_size > 1000, f
    for needle in ("Table I", "Fig. 3", "Fig. 2", "Fig. 7", "2.29", "3.83", "A braking-aware barrier"):
        assert needle in report
    # the clairvoyant reference's 12 x 12 grids, even in --quick (300-step episodes): M1, M5, M5-braking
    refr = json.loads((out / "reference_regions.json").read_text())
    assert refr["steps"] == 300 and "Against a clairvoyant reference" in report
    for scen, total in (("brake", 144), ("hdv-accel", 85)):
        assert list(refr[scen]) == ["m1", "m5", "m5-braking", "m5-jerk"]
        for c in refr[scen].values():
            assert c["cells"] == 144 and c["reference_saved"] == total and c["outside_bound"] == []
            assert c["saved"] + len(c["missed"]) - len(c["beyond"]) == total
    assert (refr["brake"]["m5"]["saved"], refr["hdv-accel"]["m5"]["saved"]) == (65, 70)
    # Table I of the report: the paper's value beside the one measured in table.csv, row by row
    from safeplatoon.evaluation.claims import PAPER_TABLE
    from safeplatoon.methods import REGISTRY

    for r in rows:
        p = PAPER_TABLE[r["method"]]
        line = (f"| {REGISTRY[r['method']].label} | {p['avg_time_headway']:.2f} | "
                f"{float(r['avg_time_headway']):.2f} | {p['aave']:.2f} | {float(r['aave']):.2f} |")
        assert line in report.splitlines(), line


@pytest.mark.slow
def test_reproduce_quick_report_starts_with_a_summary_of_every_claim(quick_results: Path) -> None:
    report = (quick_results / "report.md").read_text()
    claims = json.loads((quick_results / "claims.json").read_text())
    lines = report.splitlines()
    start = lines.index("## Summary")
    headings = [i for i, ln in enumerate(lines) if ln.startswith("## ")]
    assert headings[0] == start  # before any section
    end = headings[headings.index(start) + 1]
    rows = [ln for ln in lines[start:end] if ln.startswith("| ")][2:]  # after the header and its rule
    assert len(rows) == len(claims)
    held = sum(c["reproduced"] for c in claims)
    assert f"{held} of {len(claims)} claims hold" in "\n".join(lines[start:end])
    for c, row in zip(claims, rows, strict=True):
        text, verdict, seeds, key_number = (x.strip() for x in row.strip("|").split(" | "))
        assert text == c["claim"]  # each claim once, in claims.json's order, in words
        expected = "**holds**" if c["reproduced"] else "does not hold" if c["evaluated"] else "not evaluated"
        assert verdict == expected
        k, n = c["holds_in"]
        assert seeds == (f"{k}/{n}" if n > 1 else "-")
        assert key_number
    # the paper's claims were checked on every shipped seed, and their key numbers carry the interval
    region = next(r for c, r in zip(claims, rows, strict=True) if c["id"] == "region_sc1_m5_over_m2")
    assert re.search(r"ratio M5/M2 \d\.\d\d; over \d seeds \d\.\d\d \[\d\.\d\d, \d\.\d\d\]", region)
    # raw values live in the JSON files: no record printed as a dict, no float at full precision
    assert not re.search(r"\{'|\{\"|_ci=|\w=\[", report)
    assert max(len(d) for d in re.findall(r"\d\.(\d+)", report)) <= 6  # C to 4 significant digits
    # a run that collided has its headway up to the collision (positive), and the report says so
    assert "up to the collision" in report
    for row in (ln for ln in lines if ln.startswith(("| 1 | M", "| 2 | M"))):
        if row.count("|") == 9:  # the Figs. 4-5 table: collision, ..., avg time headway, relaxed
            assert float(row.split("|")[7]) > 0, row


def test_reproduce_refuses_a_file_as_output(tmp_path: Path) -> None:
    f = tmp_path / "file"
    f.write_text("x")
    assert_refused(safeplatoon("reproduce", "--quick", "--out", str(f)), "out")


@pytest.mark.slow
def test_reproduce_quick_retrain_uses_its_own_predictor(tmp_path: Path) -> None:
    import torch

    out = tmp_path / "results"
    # --workers 1: the trainings and the jobs in this process (the default's Ray tasks give the
    # same results: test_report_jobs.test_run_jobs_same_results_in_process_and_on_ray)
    res = safeplatoon("reproduce", "--quick", "--retrain", "--workers", "1", "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert json.loads((out / "cases.json").read_text())["timings_s"]["workers"] == 1
    work = out / "retrain"
    assert (work / "predictor.pt").is_file()
    own = hashlib.sha256((work / "predictor.pt").read_bytes()).hexdigest()
    for m in METHODS[1:] + BRAKING + ROBUST:
        pol = torch.load(work / m / "policy.pt", map_location="cpu", weights_only=True)
        assert pol["method"] == m
        assert pol["config"]["safety"]["cav_barrier"] == ("braking" if m in BRAKING else "paper")
        # each trained on its own mix (the robust ones' events inside the quick episodes)
        assert pol["config"]["train_mix"]["name"] == ("robust" if m in ROBUST else "paper")
        # trained in the staging folder that was then published as out (safeplatoon.runtime.io.staged_output)
        pfile = Path(pol["config"]["mappo"]["predictor_file"])
        assert pfile.parts[-2:] == ("retrain", "predictor.pt") and pfile.parent.parent.name.startswith(
            f".{out.name}.staging-")
        if m not in ("m2", "m2-robust"):  # a layer's predictor is the one published beside the policies
            assert pol["predictor"]["sha256"] == own, pol["predictor"]
    assert "Retraining log" in (out / "report.md").read_text()
    assert len(json.loads((out / "claims.json").read_text())) >= 12
