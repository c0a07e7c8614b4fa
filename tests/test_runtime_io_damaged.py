"""Damaged torch files are refused before use: a flipped byte inside a weight tensor of a shipped
policy or predictor (caught by the zip container's per-record CRC-32, which ``torch.load`` itself
ignores), and damage outside every record of a finished run's file (caught by the sha256 its
``complete.json`` records). Intact files still load."""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import struct
import zipfile
from pathlib import Path

import pytest
import torch

from cli_helpers import assert_refused, safeplatoon
from safeplatoon.config import ConfigError
from safeplatoon.conformal.predictor import default_predictor_path, load_predictor
from safeplatoon.marl.checkpoint import load_checkpoint
from safeplatoon.marl.policy import load_policy, shipped_policy_path
from safeplatoon.methods import get_method
from safeplatoon.runtime.io import RUN_COMPLETE, load_torch_file


def _record_span(raw: bytes, info: zipfile.ZipInfo) -> tuple[int, int]:
    """``(start, end)`` of the stored bytes of ``info``'s record, from its local file header
    (30 fixed bytes, then the name and the extra field, whose lengths sit at offsets 26 and 28)."""
    h = info.header_offset
    assert raw[h : h + 4] == b"PK\x03\x04"
    name_len, extra_len = struct.unpack("<HH", raw[h + 26 : h + 30])
    start = h + 30 + name_len + extra_len
    return start, start + info.compress_size


def _largest_tensor_record(path: Path) -> zipfile.ZipInfo:
    with zipfile.ZipFile(path) as zf:
        tensors = [i for i in zf.infolist() if re.search(r"/data/\d+$", i.filename)]
    assert tensors and all(i.compress_type == zipfile.ZIP_STORED for i in tensors)
    return max(tensors, key=lambda i: i.file_size)


def _flip_tensor_byte(src: Path, dst: Path) -> str:
    """Copy ``src`` to ``dst`` with one byte in the middle of its largest tensor's data inverted;
    returns that record's name."""
    raw = bytearray(src.read_bytes())
    info = _largest_tensor_record(src)
    start, end = _record_span(bytes(raw), info)
    assert end - start >= 64  # a weight matrix, not a scalar
    raw[(start + end) // 2] ^= 0xFF
    dst.write_bytes(bytes(raw))
    return info.filename


def _tensors(obj: object, prefix: str = "") -> dict[str, torch.Tensor]:
    if isinstance(obj, torch.Tensor):
        return {prefix: obj}
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, list | tuple) else []
    out: dict[str, torch.Tensor] = {}
    for k, v in items:
        out.update(_tensors(v, f"{prefix}.{k}" if prefix else str(k)))
    return out


def _changed_tensors(good: Path, bad: Path) -> list[str]:
    """Keys of the tensors that differ when both files are read by plain ``torch.load``."""
    a = _tensors(torch.load(good, map_location="cpu", weights_only=True))
    b = _tensors(torch.load(bad, map_location="cpu", weights_only=True))
    assert a.keys() == b.keys()
    return [k for k in a if not torch.equal(a[k], b[k])]


@pytest.fixture
def damaged(tmp_path: Path) -> dict[str, Path | str]:
    """A shipped policy (m5) and the shipped predictor, each copied intact and with one flipped
    byte inside a weight tensor."""
    pol, pred = shipped_policy_path(get_method("m5")), default_predictor_path()
    out: dict[str, Path | str] = {}
    for key, src in (("policy", pol), ("predictor", pred)):
        good, bad = tmp_path / f"good-{key}.pt", tmp_path / f"bad-{key}.pt"
        shutil.copyfile(src, good)
        out[f"{key}_record"] = _flip_tensor_byte(good, bad)
        out[f"good_{key}"], out[f"bad_{key}"] = good, bad
        assert good.read_bytes() == src.read_bytes()
    return out


def test_the_flipped_byte_lies_in_a_weight_tensor_that_plain_torch_load_accepts(damaged) -> None:
    """The premise: torch.load alone reads the damaged files, with other weights."""
    changed = _changed_tensors(damaged["good_policy"], damaged["bad_policy"])
    assert len(changed) == 1 and changed[0].startswith("actor."), changed
    assert len(_changed_tensors(damaged["good_predictor"], damaged["bad_predictor"])) == 1


def test_python_loaders_refuse_a_flipped_tensor_byte(damaged) -> None:
    loaders = ((load_checkpoint, "policy", "checkpoint"), (load_torch_file, "policy", "checkpoint"),
               (load_predictor, "predictor", "predictor"))
    for fn, key, field in loaders:
        bad = damaged[f"bad_{key}"]
        with pytest.raises(ConfigError) as exc:
            fn(bad)
        msg = str(exc.value)
        assert msg == (f"field '{field}': {str(bad)!r} is damaged: record "
                       f"{damaged[f'{key}_record']!r} fails its CRC-32 check"), msg
    with pytest.raises(ConfigError, match="fails its CRC-32 check"):
        load_policy(get_method("m5"), damaged["bad_policy"])


def test_intact_copies_load_as_the_shipped_files(damaged) -> None:
    ck = load_checkpoint(damaged["good_policy"], kind="policy")
    ref = load_policy(get_method("m5"))
    assert all(torch.equal(ck["actor"][k], ref["actor"][k]) for k in ref["actor"])
    pred = load_predictor(damaged["good_predictor"])
    assert pred.threshold == load_predictor(default_predictor_path()).threshold


def test_cli_refuses_a_damaged_policy_and_a_damaged_predictor(damaged, tmp_path: Path) -> None:
    out = tmp_path / "out"
    bad_pol, bad_pred = str(damaged["bad_policy"]), str(damaged["bad_predictor"])
    res = safeplatoon("simulate", "--controller", "m5", "--checkpoint", bad_pol, "--scenario", "brake",
                      "--steps", "20", "--out", str(out))
    assert_refused(res, "field 'checkpoint'", repr(bad_pol), "is damaged", "CRC-32")
    res = safeplatoon("stress", "--controllers", "m5", "--predictor", bad_pred, "--episodes", "2",
                      "--out", str(out))
    assert_refused(res, "field 'predictor'", repr(bad_pred), "is damaged", "CRC-32")
    assert not out.exists()


def test_recorded_sha256_catches_damage_outside_every_record(tmp_path: Path) -> None:
    """A run folder's ``policy.pt`` with one byte of a local header's extra field (padding that
    no CRC covers, so the weights are unchanged) inverted: refused through the sha256 that the
    folder's ``complete.json`` records; the intact file with its record loads."""
    run = tmp_path / "run"
    run.mkdir()
    pol = run / "policy.pt"
    shutil.copyfile(shipped_policy_path(get_method("m5")), pol)
    good = pol.read_bytes()
    (run / RUN_COMPLETE).write_text(json.dumps({"policy_sha256": hashlib.sha256(good).hexdigest()}))
    assert load_checkpoint(pol, kind="policy")["method"] == "m5"
    info = _largest_tensor_record(pol)
    start, _ = _record_span(good, info)
    raw = bytearray(good)
    raw[start - 1] ^= 0xFF  # last byte of the extra field, just before the tensor's data
    pol.write_bytes(bytes(raw))
    with zipfile.ZipFile(pol) as zf:
        assert zf.testzip() is None  # every record's CRC-32 still holds
    assert _changed_tensors(tmp_path / "run" / "policy.pt", shipped_policy_path(get_method("m5"))) == []
    with pytest.raises(ConfigError) as exc:
        load_checkpoint(pol)
    assert str(exc.value) == (f"field 'checkpoint': {str(pol)!r} is damaged: its sha256 differs from "
                              f"the one {str(run / RUN_COMPLETE)!r} records")
    # the same bytes without a record beside them: the CRC-32 check alone passes them
    alone = tmp_path / "policy.pt"
    alone.write_bytes(bytes(raw))
    assert load_checkpoint(alone)["method"] == "m5"
