"""safeplatoon.runtime.io and seeding: output folders checked before work and published whole (staging folder,
atomic swap, stale leftovers cleaned, earlier result kept on failure and on SIGKILL), file modes
that follow the umask, deterministic torch bytes, non-finite tensors refused, big seeds."""

from __future__ import annotations

import hashlib
import io
import os
import signal
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
import torch

import safeplatoon.runtime.io as sio
from safeplatoon.config import ConfigError, build_config
from safeplatoon.methods import get_method
from safeplatoon.runtime.io import (
    OUTPUT_MARKER,
    atomic_open,
    check_output_folder,
    check_staged_output,
    clean_stale,
    find_nonfinite,
    load_torch_file,
    save_torch_file,
    staged_output,
    torch_bytes,
    write_json,
)
from safeplatoon.runtime.seeding import SEED_MAX, stream_seed, torch_generator

SRC = str(Path(sio.__file__).resolve().parents[1])


def _one_line(exc: pytest.ExceptionInfo[ConfigError], *needles: str) -> None:
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith("field 'out': "), msg
    for n in needles:
        assert n in msg, (n, msg)


def _siblings(target: Path) -> list[str]:
    return sorted(p.name for p in target.parent.iterdir() if p.name.startswith(f".{target.name}."))


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


# ------------------------------------------------------------------------ checks before work
@pytest.mark.parametrize("check", [check_output_folder, check_staged_output])
def test_unwritable_or_bad_targets_are_refused_with_one_line(tmp_path: Path, check) -> None:
    afile = tmp_path / "f.txt"
    afile.write_text("x")
    cases = [
        ("", ("empty path",)),
        ("/proc/x", ("cannot write into '/proc'",)),
        (str(afile / "sub"), ("is not a folder", str(afile))),  # NotADirectoryError before
        (str(afile / "a" / "b"), ("is not a folder",)),
        (str(afile), ("exists and is not a folder",)),
    ]
    for path, needles in cases:
        with pytest.raises(ConfigError) as exc:
            check(path)
        _one_line(exc, *needles)
    assert sorted(os.listdir(tmp_path)) == ["f.txt"]  # the probes left nothing


def test_check_creates_nothing_for_missing_parents(tmp_path: Path) -> None:
    target = tmp_path / "a" / "b" / "c"
    assert check_output_folder(target) == target
    assert check_staged_output(target) == target
    assert os.listdir(tmp_path) == []


def test_read_only_folder_is_refused(tmp_path: Path) -> None:
    """A folder nobody may write into: mode 0555 for a normal user; root ignores modes, so there
    the folder is made immutable (``chattr +i``; skipped where the file system refuses)."""
    ro = tmp_path / "ro"
    ro.mkdir()
    root = os.geteuid() == 0
    if root:
        if subprocess.run(["chattr", "+i", str(ro)], capture_output=True, check=False).returncode:
            pytest.skip("running as root and chattr +i is not available")
    else:
        ro.chmod(0o555)
    try:
        for check in (check_output_folder, check_staged_output):
            for target in (ro / "out", ro / "a" / "b"):
                with pytest.raises(ConfigError) as exc:
                    check(target)
                _one_line(exc, f"cannot write into {str(ro)!r}")
                assert ("Operation not permitted" if root else "Permission denied") in str(exc.value)
    finally:
        if root:
            subprocess.run(["chattr", "-i", str(ro)], check=True)
        else:
            ro.chmod(0o755)
    assert os.listdir(ro) == []


def test_current_folder_and_foreign_folders_are_never_replaced(tmp_path: Path, monkeypatch) -> None:
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("precious")
    with pytest.raises(ConfigError) as exc:
        with staged_output(mine):
            raise AssertionError("not reached")
    _one_line(exc, "non-empty folder that safeplatoon did not write")
    assert (mine / "thesis.tex").read_text() == "precious" and _siblings(mine) == []
    monkeypatch.chdir(mine)
    with pytest.raises(ConfigError) as exc:
        check_staged_output(".")
    _one_line(exc, "current folder")
    with pytest.raises(ConfigError) as exc:
        check_staged_output(str(tmp_path))
    _one_line(exc, "current folder")


# ------------------------------------------------------------------------ staging and publish
def test_publish_creates_parents_and_marks_the_folder(tmp_path: Path) -> None:
    target = tmp_path / "p" / "q" / "out"
    with staged_output(target) as st:
        assert st.parent == target.parent and st.name.startswith(".out.staging-")
        assert not target.exists()  # nothing visible under the name while it runs
        write_json(st / "metrics.json", {"a": 1})
        (st / "sub").mkdir()
        (st / "sub" / "x.csv").write_text("1\n")
    assert sorted(_tree(target)) == [OUTPUT_MARKER, "metrics.json", "sub/x.csv"]
    assert _siblings(target) == []


@pytest.mark.parametrize("exchange", [True, False], ids=["renameat2-exchange", "two-renames"])
def test_overwrite_replaces_the_whole_folder(tmp_path: Path, monkeypatch, exchange: bool) -> None:
    if not exchange:
        monkeypatch.setattr(sio, "_exchange", lambda a, b: False)
    target = tmp_path / "out"
    with staged_output(target) as st:
        (st / "trajectory.csv").write_text("old\n")
        (st / "metrics.json").write_text("{}\n")
    with staged_output(target) as st:
        (st / "trajectory.csv").write_text("new\n")
    assert _tree(target) == {OUTPUT_MARKER: (target / OUTPUT_MARKER).read_bytes(), "trajectory.csv": b"new\n"}
    assert _siblings(target) == []
    # an existing empty folder is accepted too
    empty = tmp_path / "empty"
    empty.mkdir()
    with staged_output(empty) as st:
        (st / "a").write_text("1")
    assert (empty / "a").read_text() == "1"


@pytest.mark.parametrize("error", [KeyboardInterrupt, RuntimeError, ConfigError])
def test_failure_keeps_the_earlier_result_and_leaves_nothing(tmp_path: Path, error: type) -> None:
    target = tmp_path / "out"
    with staged_output(target) as st:
        (st / "metrics.json").write_text("old")
    before = _tree(target)
    with pytest.raises(error):
        with staged_output(target) as st:
            (st / "trajectory.csv").write_text("half")
            raise error("stop")
    assert _tree(target) == before and _siblings(target) == []
    fresh = tmp_path / "fresh"
    with pytest.raises(KeyboardInterrupt):
        with staged_output(fresh) as st:
            (st / "trajectory.csv").write_text("half")
            raise KeyboardInterrupt
    assert not fresh.exists() and _siblings(fresh) == []


_KILLED = """
import os, signal, sys
from safeplatoon.runtime.io import staged_output
with staged_output(sys.argv[1]) as st:
    (st / "trajectory.csv").write_text("half")
    if sys.argv[2] == "aside":  # die between the two renames of the fallback publication
        os.rename(sys.argv[1], st.with_name(st.name.replace(".staging-", ".old-")))
    os.kill(os.getpid(), signal.SIGKILL)
"""


@pytest.mark.parametrize("moment", ["while-writing", "aside"])
def test_sigkill_leaves_the_earlier_result_and_the_next_run_cleans_up(tmp_path: Path, moment: str) -> None:
    target = tmp_path / "out"
    with staged_output(target) as st:
        (st / "metrics.json").write_text("old")
    before = _tree(target)
    res = subprocess.run([sys.executable, "-c", _KILLED, str(target), moment], capture_output=True,
                         env={**os.environ, "PYTHONPATH": SRC}, check=False)
    assert res.returncode == -signal.SIGKILL, res.stderr
    assert len(_siblings(target)) == (1 if moment == "while-writing" else 2)
    if moment == "aside":
        assert not target.exists()  # the documented window of the fallback path
    cleaned = clean_stale(target)
    assert len(cleaned) == len(set(cleaned)) >= 1
    assert _tree(target) == before and _siblings(target) == []


def test_live_runs_staging_folders_are_left_alone(tmp_path: Path) -> None:
    target = tmp_path / "out"
    alive = tmp_path / f".out.staging-{os.getppid()}-00000000"  # our parent process is alive
    alive.mkdir()
    with staged_output(target) as st:
        (st / "a").write_text("1")
    assert alive.is_dir() and (target / "a").is_file()


# ------------------------------------------------------------------------ file-system limits
def test_long_target_names_get_bounded_unique_staging_names(tmp_path: Path) -> None:
    name_max = os.pathconf(tmp_path, "PC_NAME_MAX")
    long_a, long_b = "a" * name_max, "a" * (name_max - 1) + "b"  # the same head, different names
    stems = {sio._stem(n) for n in (long_a, long_b)}
    assert len(stems) == 2 and all(len(s) == sio.STAGING_STEM_MAX for s in stems)
    assert sio._stem(long_a) == sio._stem(long_a) and sio._stem("out") == "out"
    for name in (long_a, long_b, "é" * (name_max // 2)):  # two bytes a character: cut between them
        st = sio._sibling(tmp_path / name, "staging")
        assert len(os.fsencode(st.name)) <= name_max - 29, st.name
    target = tmp_path / long_a
    with staged_output(target) as st:
        assert st.parent == tmp_path and st.name.startswith(f".{sio._stem(long_a)}.staging-")
        (st / "a.json").write_text("1")
    assert (target / "a.json").read_text() == "1" and (target / OUTPUT_MARKER).is_file()
    assert sorted(os.listdir(tmp_path)) == [long_a]


def _dead_pid() -> int:
    p = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                       text=True, check=True)
    return int(p.stdout)


def test_stale_siblings_of_long_or_glob_names_are_found_and_only_theirs(tmp_path: Path) -> None:
    """A killed run's staging folder is removed by the next run on its target, whatever its name
    (a shortened long name, glob characters), and never another target's."""
    pid = _dead_pid()
    name_max = os.pathconf(tmp_path, "PC_NAME_MAX")
    targets = [tmp_path / ("x" * name_max), tmp_path / "res[1]", tmp_path / "*", tmp_path / "other"]
    stale = {t.name: tmp_path / f".{sio._stem(t.name)}.staging-{pid}-0123abcd" for t in targets}
    for p in stale.values():
        p.mkdir()
    assert clean_stale(targets[0]) == [stale[targets[0].name]]
    assert clean_stale(targets[1]) == [stale["res[1]"]]
    assert clean_stale(targets[2]) == [stale["*"]]  # "*" is a name, not a pattern
    assert stale["other"].is_dir()
    with staged_output(targets[3]) as st:
        (st / "a").write_text("1")
    assert sorted(os.listdir(tmp_path)) == ["other"]


@pytest.mark.parametrize("check", [check_output_folder, check_staged_output])
def test_paths_beyond_the_limits_are_refused_before_a_stat(tmp_path: Path, check) -> None:
    name_max = os.pathconf(tmp_path, "PC_NAME_MAX")
    path_max = os.pathconf(tmp_path, "PC_PATH_MAX")
    for path, needle in [
        (tmp_path / ("n" * (name_max + 1)), f"at most {name_max} bytes per name"),
        (tmp_path / ("n" * (name_max + 1)) / "x", "NAME_MAX"),
        (tmp_path / "/".join(["d" * 100] * (path_max // 101 + 1)), f"PATH_MAX {path_max}"),
    ]:
        with pytest.raises(ConfigError) as exc:
            check(path)
        _one_line(exc, needle)
    # the largest path the message allows is accepted (and creates nothing)
    with pytest.raises(ConfigError) as exc:
        check(tmp_path / "/".join(["d" * 100] * (path_max // 101 + 1)))
    most = int(str(exc.value).split("at most ")[1].split(" ")[0])
    text = str(tmp_path)
    while len(text) < most:
        room = most - len(text) - 1  # bytes after a "/"
        text += "/" + "e" * min(100, room) if room >= 1 else "e"  # (else: lengthen the last name)
    ok = Path(text)
    assert len(os.fsencode(str(ok))) == most
    check(ok)
    with pytest.raises(ConfigError):
        check(str(ok) + "e")
    assert os.listdir(tmp_path) == []


def test_a_small_name_max_leaves_room_for_the_staging_name(tmp_path: Path, monkeypatch) -> None:
    """On a file system with a smaller NAME_MAX (eCryptfs: 143), a name that fits but leaves no
    room for its staging folder's name is refused for staged outputs only."""
    real = os.pathconf
    monkeypatch.setattr(sio.os, "pathconf", lambda p, n: 143 if n == "PC_NAME_MAX" else real(p, n))
    name = tmp_path / ("m" * 130)
    assert check_output_folder(name) == name  # a train run folder needs no sibling
    with pytest.raises(ConfigError) as exc:
        check_staged_output(name)
    _one_line(exc, "no room for its staging folder", "at most 117 bytes", "NAME_MAX 143")
    check_staged_output(tmp_path / ("m" * 117))
    assert os.listdir(tmp_path) == []


def test_the_package_folder_is_refused(tmp_path: Path) -> None:
    pkg = Path(sio.__file__).resolve().parent
    for path in (pkg, pkg / "data", pkg / "data" / "policies", pkg / "data" / "new" / "x"):
        for check in (check_output_folder, check_staged_output):
            with pytest.raises(ConfigError) as exc:
                check(path)
            _one_line(exc, "inside the installed package")
    assert not (pkg / "data" / "new").exists()


def test_files_and_folders_follow_the_umask(tmp_path: Path) -> None:
    old = os.umask(0o027)
    try:
        with atomic_open(tmp_path / "a.txt") as fh:
            fh.write("x")
        save_torch_file(tmp_path / "t.pt", {"x": torch.zeros(2)})
        with staged_output(tmp_path / "out") as st:
            (st / "b").write_text("y")
        os.umask(0o002)
        write_json(tmp_path / "c.json", {})
    finally:
        os.umask(old)
    mode = {n: (tmp_path / n).stat().st_mode & 0o777 for n in ("a.txt", "t.pt", "out", "c.json")}
    assert mode == {"a.txt": 0o640, "t.pt": 0o640, "out": 0o750, "c.json": 0o664}


# ------------------------------------------------------------------------ torch files
def test_torch_bytes_are_deterministic_and_name_no_temporary_file(tmp_path: Path) -> None:
    g = torch.Generator().manual_seed(0)
    data = {"w": torch.randn(4, 3, generator=g), "meta": {"k": [1, 2.5, "s"], "b": torch.arange(3)}}
    save_torch_file(tmp_path / "a.pt", data)
    save_torch_file(tmp_path / "sub" / "b.pt", data)
    a, b = (tmp_path / "a.pt").read_bytes(), (tmp_path / "sub" / "b.pt").read_bytes()
    assert hashlib.sha256(a).digest() == hashlib.sha256(b).digest() and a == torch_bytes(data)
    names = zipfile.ZipFile(io.BytesIO(a)).namelist()
    assert names and all(n.startswith("archive/") for n in names), names
    back = load_torch_file(tmp_path / "a.pt")
    assert torch.equal(back["w"], data["w"]) and back["meta"]["k"] == [1, 2.5, "s"]


def test_torch_bytes_do_not_depend_on_object_identity() -> None:
    """Equal data built from shared objects or from separate copies (as after a resume) pickles
    to the same bytes."""
    key, betas = "ep_return", (0.9, 0.999)
    shared = {"log": [{key: 1.0}, {key: 2.0}], "groups": [{"betas": betas}, {"betas": betas}]}
    copies = {"log": [{"".join(["ep_", "return"]): 1.0}, {"".join(["ep", "_return"]): 2.0}],
              "groups": [{"betas": tuple([0.9, 0.999])}, {"betas": tuple([0.9, 0.999])}]}
    assert shared == copies
    raw = [io.BytesIO(), io.BytesIO()]
    torch.save(shared, raw[0])
    torch.save(copies, raw[1])
    assert raw[0].getvalue() != raw[1].getvalue()  # plain torch.save depends on identity
    assert torch_bytes(shared) == torch_bytes(copies)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_tensors_are_refused_on_save_and_on_load(tmp_path: Path, bad: float) -> None:
    data = {"actor": {"net.0.weight": torch.ones(2, 2), "log_std": torch.tensor([0.0, bad])},
            "steps": torch.tensor([1, 2]), "log": [{"ep_return": float("nan")}]}
    assert find_nonfinite(data) == "actor.log_std"
    assert find_nonfinite({"log": [{"ep_return": float("nan")}], "i": torch.tensor([3])}) is None
    with pytest.raises(ValueError, match=r"actor\.log_std"):
        save_torch_file(tmp_path / "x.pt", data)
    assert not (tmp_path / "x.pt").exists() and os.listdir(tmp_path) == []
    torch.save(data, tmp_path / "x.pt")
    with pytest.raises(ConfigError) as exc:
        load_torch_file(tmp_path / "x.pt", field="checkpoint")
    msg = str(exc.value)
    assert "\n" not in msg and "field 'checkpoint'" in msg and str(tmp_path / "x.pt") in msg
    assert "'actor.log_std'" in msg and "non-finite" in msg


def test_predictor_file_non_finite_refused_and_bytes_deterministic(tmp_path: Path) -> None:
    from safeplatoon.conformal.predictor import default_predictor_path, load_predictor

    pred = load_predictor(default_predictor_path())
    pred.save(tmp_path / "a.pt")
    pred.save(tmp_path / "b.pt")
    assert (tmp_path / "a.pt").read_bytes() == (tmp_path / "b.pt").read_bytes()
    assert load_predictor(tmp_path / "a.pt").threshold == pred.threshold
    ck = pred.to_checkpoint()
    ck["cal_scores"] = ck["cal_scores"].clone()
    ck["cal_scores"][3] = float("nan")
    torch.save(ck, tmp_path / "nan.pt")
    with pytest.raises(ConfigError) as exc:
        load_predictor(tmp_path / "nan.pt")
    msg = str(exc.value)
    assert msg.startswith("field 'predictor': ") and "'cal_scores'" in msg and "\n" not in msg
    with pytest.raises(ValueError, match="cal_scores"):
        save_torch_file(tmp_path / "c.pt", ck)


def test_policy_checkpoint_with_nan_weights_refused(tmp_path: Path) -> None:
    from safeplatoon.marl import load_policy
    from safeplatoon.marl.checkpoint import load_checkpoint, save_checkpoint, validate_checkpoint

    ck = load_policy(get_method("m2"))
    name = next(iter(ck["actor"]))
    ck["actor"][name] = torch.full_like(ck["actor"][name], float("nan"))
    with pytest.raises(ConfigError, match=f"non-finite tensor .* at 'actor.{name}'"):
        validate_checkpoint(ck, "'x'")
    torch.save(ck, tmp_path / "p.pt")
    with pytest.raises(ConfigError, match=f"at 'actor.{name}'"):
        load_checkpoint(tmp_path / "p.pt")
    state = {k: v for k, v in ck.items() if k not in ("format", "kind")}
    with pytest.raises(ValueError, match=name):
        save_checkpoint(tmp_path / "q.pt", state, kind="policy")
    assert not (tmp_path / "q.pt").exists()


# ------------------------------------------------------------------------ seeds
def test_stream_seeds_keep_small_values_and_stay_valid_at_the_top() -> None:
    for s in (0, 1, 7, 12345, 777_001):
        for off in (0, 1, 2):
            assert stream_seed(s, off) == s + off
            a = torch.randn(5, generator=torch_generator(s, off))
            b = torch.randn(5, generator=torch.Generator().manual_seed(s + off))
            assert torch.equal(a, b)
    assert stream_seed(SEED_MAX, 2) == 2**32 + 1
    assert stream_seed(2**64 - 1, 2) == 1 and stream_seed(2**64) == 0
    import numpy as np

    assert stream_seed(np.int64(5), 1) == 6
    with pytest.raises(TypeError):
        stream_seed(True)
    with pytest.raises(TypeError):
        stream_seed(1.5)  # type: ignore[arg-type]


def test_seed_at_the_top_of_the_range_runs_everything() -> None:
    from safeplatoon.loop.controllers import CarFollowingController
    from safeplatoon.loop.rollout import run
    from safeplatoon.marl import MAPPOTrainer

    cfg = build_config({"platoon": {"steps": 5}, "mappo": {"envs": 2, "batch_size": 4, "hidden": [4]}})
    res = run(cfg, CarFollowingController(cfg.platoon), batch_size=2, seed=SEED_MAX)
    assert bool(torch.isfinite(res.metrics["episode_return"]).all())
    tr = MAPPOTrainer(cfg, cfg.mappo, get_method("m2"), 2**64 - 1)  # offsets wrap instead of overflowing
    assert tr.sample_gen.initial_seed() == 1
