"""safeplatoon sweep: run folders byte-identical to `safeplatoon train`, resume and skip, the
summary, and refusals before Ray starts."""

from __future__ import annotations

import csv
import hashlib
import json
import os
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from cli_helpers import assert_refused, safeplatoon, safeplatoon_inprocess
from safeplatoon.config import ConfigError
from safeplatoon.evaluation.sweep import (
    MAX_SWEEP_RUNS,
    METRICS,
    RUN_EVAL_S,
    RUN_STEP_S,
    Cell,
    aggregate,
    cell_config,
    estimate_seconds,
    parse_methods,
    parse_seeds,
    plan_cells,
    t_interval,
)
from safeplatoon.methods import get_method


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


# Episodes of SWEEP_STEPS steps (the paper's are 1000): the sweep's runs, their evaluation and the
# resume are the same code at any length, and a fifth of the steps is a fifth of their rollouts.
SWEEP_STEPS = 200


@pytest.mark.slow
def test_sweep_cell_equals_train_and_resumes(tmp_path: Path) -> None:
    sw, tr = tmp_path / "sw", tmp_path / "tr"
    cfg = tmp_path / "short.yaml"
    cfg.write_text(f"platoon:\n  steps: {SWEEP_STEPS}\n")
    r = safeplatoon("sweep", "--methods", "m2", "--seeds", "1-2", "--episodes", "2", "--num-cpus", "2",
                    "--config", str(cfg), "--out", str(sw))
    assert r.returncode == 0, r.stderr
    assert "2 runs (0 already finished, 0 resumed, 2 new)" in r.stdout
    # the estimate, before Ray starts: 2 x (2 episodes x SWEEP_STEPS steps x RUN_STEP_S + RUN_EVAL_S)
    est = 2 * (2 * SWEEP_STEPS * RUN_STEP_S["none"] + RUN_EVAL_S) / 60
    assert r.stdout.splitlines()[0] == (
        "sweep: 2 runs (1 method(s) x 2 seed(s), 2 episodes each; 0 finished): "
        f"estimated {est:.1f} CPU-min, about {est / 2:.1f} min on 2 CPUs")
    r = safeplatoon("train", "--method", "m2", "--seed", "2", "--episodes", "2", "--config", str(cfg),
                    "--out", str(tr))
    assert r.returncode == 0, r.stderr
    cell = sw / "m2" / "seed2"
    for f in ("policy.pt", "checkpoint.pt"):
        assert _sha(cell / f) == _sha(tr / f)
    assert {p.name for p in cell.iterdir()} == {p.name for p in tr.iterdir()}  # what train writes
    assert _sha(cell / "policy.pt") != _sha(sw / "m2" / "seed1" / "policy.pt")
    # interrupted after its checkpoint (no policy.pt, no marker): resumed, same bytes
    ref = _sha(cell / "policy.pt")
    (cell / "policy.pt").unlink()
    (cell / "complete.json").unlink()
    r = safeplatoon("sweep", "--methods", "m2", "--seeds", "1-2", "--episodes", "2", "--num-cpus", "2",
                    "--config", str(cfg), "--out", str(sw))
    assert r.returncode == 0, r.stderr
    assert "(1 already finished, 1 resumed, 0 new)" in r.stdout
    assert _sha(cell / "policy.pt") == ref
    # everything finished and evaluated: nothing runs (no Ray), same summary
    before = (sw / "summary.csv").read_text()
    r = safeplatoon("sweep", "--methods", "m2", "--seeds", "1-2", "--episodes", "2", "--config", str(cfg),
                    "--out", str(sw))
    assert r.returncode == 0 and "(2 already finished, 0 resumed, 0 new)" in r.stdout
    assert (sw / "summary.csv").read_text() == before
    summary = json.loads((sw / "summary.json").read_text())
    assert summary["complete"] and summary["skipped"] == 2 and summary["trained"] == 0
    runs = {r["seed"]: r for r in summary["runs"]}
    assert set(runs) == {1, 2} and runs[2]["policy_sha256"] == ref
    assert runs[1]["unseen_return"] < 0 and 0 < runs[1]["sine_cos_time_headway"] < 20
    mean, lo, hi = t_interval([runs[1]["unseen_return"], runs[2]["unseen_return"]])
    agg = summary["aggregate"]["m2"]
    assert agg["n"] == 2 and agg["unseen_return"]["mean"] == pytest.approx(mean)
    assert agg["unseen_return"]["ci95"] == pytest.approx([lo, hi])
    with (sw / "summary.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [r["seed"] for r in rows] == ["1", "2", "mean", "ci95_lo", "ci95_hi"]
    assert float(rows[2]["unseen_return"]) == pytest.approx(mean)


@pytest.mark.parametrize(("args", "needle"), [
    (("--methods", "m9", "--seeds", "0"), "field 'methods'"),
    (("--methods", "m1", "--seeds", "0"), "field 'methods'"),  # not trainable
    (("--methods", "m2,m2", "--seeds", "0"), "field 'methods'"),
    (("--methods", "m2", "--seeds", "3-1"), "field 'seeds'"),
    (("--methods", "m2", "--seeds", "a-b"), "field 'seeds'"),
    (("--methods", "m2", "--seeds", "1,1"), "field 'seeds'"),
    (("--methods", "m2", "--seeds", "0", "--address", "nohost"), "field 'address'"),
    (("--methods", "m2", "--seeds", "0", "--address", "h:1", "--num-cpus", "2"), "field 'num_cpus'"),
    (("--methods", "m2", "--seeds", "0", "--envs", "3"), "envs"),
    (("--methods", "m2-robust", "--seeds", "0", "--train-mix", "paper"), "field 'train_mix'"),
    (("--methods", "m2", "--seeds", "0", "--train-mix", "wild"), "train-mix"),
    (("--methods", "m2", "--seeds", "0", "--config", "/nonexistent.yaml"), "field 'config'"),
    # at most MAX_SWEEP_RUNS runs (methods x seeds), refused before any config is built
    (("--methods", "m2", "--seeds", "0-100000000"), "at most 1000 runs per sweep"),
    (("--methods", "m2,m5", "--seeds", "0-500"), "= 1002 runs; allowed: at most 1000"),
    # what `train` refuses for one run, the sweep refuses for its runs before Ray starts
    (("--methods", "m2", "--seeds", "0", "--episodes", "20481"), "field 'mappo.episodes'"),
    (("--methods", "m2", "--seeds", "0", "--episodes", str(2**170)), "field 'mappo.episodes'"),
])
def test_bad_input_refused_before_ray(tmp_path: Path, args: tuple[str, ...], needle: str) -> None:
    import ray

    out = tmp_path / "out"
    res = safeplatoon_inprocess("sweep", *args, "--out", str(out))
    assert_refused(res, needle)
    assert not out.exists()
    assert not ray.is_initialized()


def test_folder_of_other_settings_refused(tmp_path: Path) -> None:
    """A run folder trained with other settings (here: 2 episodes, the sweep asks 3) is refused
    before Ray starts, and left as it was."""
    cell = tmp_path / "sw" / "m2" / "seed0"
    res = safeplatoon_inprocess("train", "--method", "m2", "--episodes", "2", "--out", str(cell))
    assert res.returncode == 0, res.stderr
    before = _sha(cell / "checkpoint.pt")
    res = safeplatoon_inprocess("sweep", "--methods", "m2", "--seeds", "0", "--episodes", "3",
                                "--out", str(tmp_path / "sw"))
    assert_refused(res, "field 'out'", "other settings")
    assert _sha(cell / "checkpoint.pt") == before and not (tmp_path / "sw" / "summary.json").exists()


def test_aggregate_per_method() -> None:
    rows = [{"method": m, "seed": k, **{x: float(k + (10 if m == "m5" else 0)) for x in METRICS}}
            for m in ("m2", "m5") for k in range(3)]
    agg = aggregate(rows)
    assert agg["m2"]["n"] == 3 and agg["m2"]["unseen_return"]["mean"] == 1.0
    assert agg["m5"]["train_return"]["mean"] == 11.0


@given(st.integers(0, 1000), st.integers(0, 50))
def test_parse_seeds_range(a: int, n: int) -> None:
    assert parse_seeds(f"{a}-{a + n}") == list(range(a, a + n + 1))
    assert parse_seeds(str(a)) == [a]


def test_parse_methods() -> None:
    assert parse_methods("m2, m5,m5-robust") == [get_method("m2"), get_method("m5"), get_method("m5-robust")]
    with pytest.raises(ConfigError, match="field 'methods'"):
        parse_methods("")


def test_cells_carry_the_resolved_method_across_ray(tmp_path: Path) -> None:
    """``--methods`` is resolved once (parse_methods); each cell holds its Method, which pickles
    into the Ray task unchanged, while folders and rows keep the id."""
    import pickle

    methods = parse_methods("m2,m5-braking")
    configs = {(m, 0): cell_config(None, m, 0) for m in methods}
    cells = plan_cells(tmp_path, methods, [0], configs)
    assert [c.method for c in cells] == [get_method("m2"), get_method("m5-braking")]
    assert [Path(c.out).relative_to(tmp_path).as_posix() for c in cells] == ["m2/seed0", "m5-braking/seed0"]
    again = pickle.loads(pickle.dumps(cells))
    assert again == cells and again[1].method.cav_barrier == "braking" and again[1].method.layer == "coop-cp"
    assert not any(tmp_path.iterdir())  # planning creates nothing


def test_robust_mix_resume_is_bitwise(tmp_path: Path) -> None:
    """A robust-mix run resumed from its checkpoint ends byte-identical to an uninterrupted one:
    the mix's per-episode draws (PlatoonVecEnv.extra_state) are part of the checkpoint. Episodes of
    100 steps end inside the first update (128 steps per env), so the draws have changed by then."""
    from safeplatoon.config import build_config
    from safeplatoon.marl.checkpoint import save_checkpoint
    from safeplatoon.marl.mappo import MAPPOTrainer, reproducible, train

    cfg = build_config({"train_mix": {"name": "robust", "onset": [0.0, 5.0]}, "platoon": {"steps": 100},
                        "mappo": {"episodes": 41, "tensorboard": False}})  # 2 updates
    mc = cfg.mappo
    train(cfg, mc, get_method("m2"), 0, tmp_path / "a", progress=False)
    with reproducible(mc.threads):
        tr = MAPPOTrainer(cfg, mc, get_method("m2"), 0)
        tr.iterate()
        (tmp_path / "b").mkdir()
        save_checkpoint(tmp_path / "b" / "checkpoint.pt", tr.state_dict(), kind="train")
    train(cfg, mc, get_method("m2"), 0, tmp_path / "b", resume=True, progress=False)
    for f in ("policy.pt", "checkpoint.pt"):
        assert _sha(tmp_path / "a" / f) == _sha(tmp_path / "b" / f)


def test_a_sweep_run_is_configured_as_train_configures_it() -> None:
    """A sweep run's config is ``train``'s (one function, ``run_config``): with ``--drivers`` M3-M5
    get the population's shipped predictor, and a braking variant records its barrier. (Before,
    the sweep set only ``drivers.population`` and left ``safety.cav_barrier`` at ``paper``.)"""
    from safeplatoon.evaluation.sweep import cell_config, run_config

    noisy = cell_config(None, get_method("m5"), 3, drivers="noisy")
    assert noisy.drivers.population == "noisy" and noisy.seed == 3
    assert noisy.mappo.predictor_file is not None and noisy.mappo.predictor_file.endswith("noisy.pt")
    assert cell_config(None, get_method("m5-braking"), 0).safety.cav_barrier == "braking"
    assert cell_config(None, get_method("m2-robust"), 0).train_mix.name == "robust"
    for method, kw in (("m5", {"drivers": "noisy"}), ("m4-braking", {}), ("m2", {"episodes": 9})):
        assert cell_config(None, get_method(method), 1, **kw) == run_config(None, get_method(method), 1, **kw)
    with pytest.raises(ConfigError, match="field 'train_mix'"):
        cell_config(None, get_method("m2-robust"), 0, train_mix="paper")


def test_run_count_limit_and_estimate(tmp_path: Path) -> None:
    assert MAX_SWEEP_RUNS == 1000
    assert len(parse_seeds(f"0-{MAX_SWEEP_RUNS - 1}")) == MAX_SWEEP_RUNS
    for text in (f"0-{MAX_SWEEP_RUNS}", "5-100000000", ",".join(str(k) for k in range(MAX_SWEEP_RUNS + 1))):
        with pytest.raises(ConfigError, match=r"field 'seeds'.*at most 1000 runs per sweep"):
            parse_seeds(text)
    # the per-run cost: paper budget (450 episodes of 1000 steps), M2 without a layer, M5 with one
    cells = [Cell(get_method(m), 0, "unused", state,
                  cell_config(None, get_method(m), 0).model_dump(mode="json"))
             for m, state in (("m2", "fresh"), ("m5", "resume"), ("m5", "done"))]
    assert estimate_seconds(cells[:1]) == pytest.approx(56 + RUN_EVAL_S)
    assert estimate_seconds(cells[1:2]) == pytest.approx(90 + RUN_EVAL_S)
    assert estimate_seconds(cells[2:]) == pytest.approx(RUN_EVAL_S)  # finished: evaluation only
    # the candidate preset's 320 gradient steps per update (8x the paper's 40): the measured ~3x
    (tmp_path / "c.yaml").write_text("mappo:\n  preset: candidate\n")
    cand = [Cell(get_method(m), 0, "unused", "fresh",
                 cell_config(str(tmp_path / "c.yaml"), get_method(m), 0).model_dump(mode="json"))
            for m in ("m2", "m5")]
    assert estimate_seconds(cand[:1]) == pytest.approx(56 * 3 + RUN_EVAL_S)
    assert estimate_seconds(cand[1:]) == pytest.approx(90 * 3 + RUN_EVAL_S)


@pytest.mark.slow
def test_address_where_nothing_listens_refused_fast(tmp_path: Path) -> None:
    """`--address` of a port where nothing listens: one line naming --address, exit 2, no --out,
    within seconds (Ray alone retries such an address without end, with warnings only)."""
    import socket
    import time

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with socket.socket() as s, pytest.raises(ConnectionRefusedError):
        s.connect(("127.0.0.1", port))  # verified free
    out = tmp_path / "out"
    t0 = time.monotonic()
    res = safeplatoon("sweep", "--methods", "m2", "--seeds", "0", "--address", f"127.0.0.1:{port}",
                      "--out", str(out), timeout=90)
    assert_refused(res, "field 'address'", f"no Ray head at 127.0.0.1:{port}", "Connection refused")
    assert not out.exists()
    assert time.monotonic() - t0 < 90


def test_a_local_sweep_starts_no_more_cpus_than_runs_to_do(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Each CPU of a local Ray starts a worker process: one run to do gets one, whatever
    ``--num-cpus``; a cluster (``address``) gets none from the sweep (its machines declare theirs)."""
    import contextlib

    import safeplatoon.evaluation.sweep as sw

    seen: list[tuple[str | None, int | None]] = []

    @contextlib.contextmanager
    def fake_session(address: str | None = None, num_cpus: int | None = None):  # type: ignore[no-untyped-def]
        seen.append((address, num_cpus))
        yield None

    monkeypatch.setattr(sw, "ray_session", fake_session)
    monkeypatch.setattr(sw, "map_tasks", lambda fn, args, **kw: [RuntimeError("not run")] * len(args))
    cells = [Cell(get_method("m2"), s, str(tmp_path / f"s{s}"), "fresh",
                  cell_config(None, get_method("m2"), s).model_dump(mode="json")) for s in (1, 2, 3)]
    for todo, kw, want in ((cells[:1], {"num_cpus": 2}, (None, 1)), (cells, {"num_cpus": 2}, (None, 2)),
                           (cells[:2], {}, (None, min(2, os.cpu_count() or 1))),
                           (cells, {"address": "h:1"}, ("h:1", None))):
        sw.sweep(todo, tmp_path / "root", {}, progress=False, **kw)
        assert seen[-1] == want, (len(todo), kw)
