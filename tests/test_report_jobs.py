"""The jobs of ``reproduce`` (:mod:`safeplatoon.report`): every experiment is in exactly one job of
one section, a plan survives pickling (it crosses to Ray workers) and names the rows' methods
(``--cav-barrier``), and :func:`run_jobs` gives the same results in this process and on Ray
workers, errors included."""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import pytest
import torch

from safeplatoon.config import REGION_SCENARIOS as SCENARIOS
from safeplatoon.config import ConfigError
from safeplatoon.evaluation.sumo_drivers import SETTINGS
from safeplatoon.report.plan import Plan
from safeplatoon.report.reproduction import JOB_SECONDS, jobs
from safeplatoon.report.runner import Job, run_jobs


def test_every_experiment_is_one_job_started_longest_first() -> None:
    names = [j.name for j in jobs()]
    assert len(names) == len(set(names))
    assert set(names) == {"paper", "braking", "uncertainty", "extra_controllers", "robust", "seeds_cases",
                          "cycles", "cycles_seeds", *(f"sumo:{s}" for s in SETTINGS),
                          *(f"seeds_regions:{s}" for s in SCENARIOS), "reference"}
    secs = [JOB_SECONDS.get(n, 0.0) for n in names]
    assert secs == sorted(secs, reverse=True)
    assert set(JOB_SECONDS) == set(names)  # measured for each job: the start order is not a guess


def test_plan_pickles_and_builds_the_region_grids(tmp_path: Path) -> None:
    plan = Plan(True, tmp_path, {"m2": str(tmp_path / "m2.pt")}, tmp_path / "p.pt",
                {"m2": tmp_path / "l.csv"})
    back = pickle.loads(pickle.dumps(plan))
    assert back == plan and back.retrain and back.fig_dir == tmp_path / "figures"
    full = Plan(False, tmp_path)
    assert (back.steps, back.grid, full.steps, full.grid) == (300, 4, 1000, 25)
    mags, durs = back.grids()["brake"]
    assert mags.shape == durs.shape == (4,) and mags.dtype == torch.float64


def _square(plan: Plan, x: int) -> tuple[int, bool]:
    return x * x, plan.quick


def _refuse(plan: Plan) -> None:
    raise ConfigError("field 'demo': refused in a job")


# Real jobs of the quick plan that touch each kind of state a process could carry from one job to
# the next: libsumo (a SUMO run), the learned policies with the QP layer and its compiled kernels
# (the seeds' regions, the clairvoyant reference with the braking barrier), the drive cycles.
SAME_ON_RAY = ("sumo:sumo-idm", "sumo:native-fvd", "seeds_regions:brake", "reference", "cycles")


@pytest.mark.slow
def test_run_jobs_same_results_in_process_and_on_ray(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``--workers 1`` runs every job in the command's own process, one after the other; the
    default runs them as Ray tasks side by side. Toy jobs and real jobs of the quick plan give equal
    typed results (hence every file and report line built from them) either way, for jobs that run
    after other jobs in the same process as much as for the first; a job's error is itself."""
    from safeplatoon.runtime.distributed import ray_session

    # the Ray workers import this test module to unpickle its functions: put tests/ on their path
    here = str(Path(__file__).resolve().parent)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(p for p in (here, os.environ.get("PYTHONPATH")) if p))
    plan = Plan(True, tmp_path)
    plan.fig_dir.mkdir()
    todo = [Job(f"sq{k}", _square, (k,)) for k in range(3)]
    pick = [j for j in jobs() if j.name in SAME_ON_RAY]
    assert sorted(j.name for j in pick) == sorted(SAME_ON_RAY)
    serial, real_one = run_jobs(plan, 1, todo), run_jobs(plan, 1, pick)
    with ray_session(num_cpus=2):  # one session (its workers started once) for every call below
        parallel, real_ray = run_jobs(plan, 2, todo), run_jobs(plan, 2, pick)
        with pytest.raises(ConfigError, match="field 'demo'"):  # a job's own error, not Ray's wrapper
            run_jobs(plan, 2, [Job("ok", _square, (1,)), Job("bad", _refuse)])
    with pytest.raises(ConfigError, match="field 'demo'"):
        run_jobs(plan, 1, [Job("ok", _square, (1,)), Job("bad", _refuse)])
    assert list(serial) == list(parallel) == ["sq0", "sq1", "sq2"]
    expected = [(0, True), (1, True), (4, True)]
    assert [r for r, _ in serial.values()] == [r for r, _ in parallel.values()] == expected
    assert all(s >= 0 for _, s in parallel.values())
    assert list(real_one) == list(real_ray) == [j.name for j in pick]
    for name in real_one:
        assert real_one[name][0] == real_ray[name][0], name


def test_reproduce_rows_with_the_flag(tmp_path: Path) -> None:
    """``reproduce --cav-barrier braking``: the M4/M5 rows are their braking variants, the others
    (no variant) stay; without the flag every row is the paper method; --retrain trains the variants."""
    from safeplatoon.commands.reproduce import BRAKING, RETRAINED
    from safeplatoon.report.plan import Plan

    assert Plan(False, tmp_path, cav_barrier="braking").row_ids() == {
        "m1": "m1", "m2": "m2", "m3": "m3", "m4": "m4-braking", "m5": "m5-braking"}
    for flag in (None, "paper"):
        ids = Plan(False, tmp_path, cav_barrier=flag).row_ids()
        assert ids == {m: m for m in ("m1", "m2", "m3", "m4", "m5")}
    assert BRAKING == ("m4-braking", "m5-braking") and set(BRAKING) <= set(RETRAINED)


def test_a_variant_row_runs_the_retrained_policy_it_borrows(tmp_path: Path) -> None:
    """``reproduce --retrain --cav-barrier jerk``: the M5 row is m5-jerk, which runs m5's policy;
    with m5 retrained it runs the retrained weights, not the shipped m5.pt."""
    import torch

    from safeplatoon.config import build_config
    from safeplatoon.report.plan import Plan

    other = Path(__file__).resolve().parents[1] / "src/safeplatoon/data/policies/seeds/m5/seed1.pt"
    cfg = build_config({})
    shipped = Plan(False, tmp_path, cav_barrier="jerk").controller("m5-jerk", cfg)
    plan = Plan(False, tmp_path, checkpoints={"m5": str(other)}, cav_barrier="jerk")
    retrained = plan.controller("m5-jerk", cfg)
    want = torch.load(other, map_location="cpu", weights_only=True)
    got = dict(retrained.actor.state_dict())  # type: ignore[attr-defined]
    assert all(torch.equal(got[k], want["actor"][k]) for k in want["actor"])
    base = shipped.actor.state_dict()  # type: ignore[attr-defined]
    assert any(not torch.equal(base[k], got[k]) for k in got)
    assert retrained.method.id == "m5-jerk"  # type: ignore[attr-defined]
