"""Policy checkpoints: atomic save, validated load, export of the small shipped policy file.

Two kinds share one format tag (``format = "safeplatoon.mappo/1"``):

- ``train``: everything :meth:`~safeplatoon.marl.mappo.MAPPOTrainer.state_dict` holds (weights,
  optimisers, normalisers, schedule position, simulator state and generators, log rows);
- ``policy``: what acting needs (actor weights, observation normaliser, safety-layer gains) plus
  metadata (method, seed, config, predictor file, training progress). This is what ships in
  ``safeplatoon/data/policies/`` (a few tens of KB).

Both load with ``torch.load(weights_only=True)`` (plain tensors and containers only); a file
holding a NaN or an infinity in any tensor is refused on load, and never written.

Bytes are deterministic: the data holds no wall-clock value (the update timings live in
``log.csv`` only) and it is serialised in memory under a fixed archive name
(:func:`safeplatoon.runtime.io.save_torch_file`), so the same seed, settings and code give byte-identical
``checkpoint.pt`` and ``policy.pt``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..config import ConfigError
from ..runtime.io import find_nonfinite, load_torch_file, save_torch_file

FORMAT = "safeplatoon.mappo/1"
_REQUIRED = {
    "policy": ("method", "config", "mappo", "dims", "actor", "obs_rms", "safety", "predictor"),
    "train": ("method", "config", "mappo", "dims", "actor", "critic", "obs_rms", "state_rms",
              "value_norm", "actor_opt", "critic_opt", "progress", "env", "sample_generator", "log"),
}
_POLICY_KEYS = ("method", "seed", "config", "mappo", "predictor", "dims", "actor", "safety", "obs_rms",
                "progress", "torch_version", "layouts")  # layouts: only a layout-mix run holds it


def save_checkpoint(path: str | Path, state: dict[str, Any], kind: str) -> None:
    """Write ``state`` tagged with the format and ``kind`` atomically, with deterministic bytes
    (:func:`safeplatoon.runtime.io.save_torch_file`). A state holding a non-finite tensor is refused
    (ValueError naming the tensor) and nothing is written."""
    data = {"format": FORMAT, "kind": kind, **state}
    save_torch_file(path, data)


def validate_checkpoint(ck: Any, where: str, kind: str | None = None) -> dict[str, Any]:
    """Refuse anything that is not a complete, finite MAPPO checkpoint (of ``kind`` if given)."""
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        raise ConfigError(f"field 'checkpoint': {where} is not a safeplatoon MAPPO checkpoint ({FORMAT})")
    got = ck.get("kind")
    if got not in _REQUIRED or (kind is not None and got != kind):
        want = kind or "train or policy"
        raise ConfigError(f"field 'checkpoint': {where} is a {got!r} checkpoint; expected {want}")
    missing = [k for k in _REQUIRED[got] if k not in ck]
    if missing:
        raise ConfigError(f"field 'checkpoint': {where} is incomplete (missing {', '.join(missing)})")
    bad = find_nonfinite(ck)
    if bad is not None:
        raise ConfigError(f"field 'checkpoint': {where} holds a non-finite tensor (NaN or inf) at {bad!r}")
    return ck


def load_checkpoint(path: str | Path, kind: str | None = None) -> dict[str, Any]:
    """Load and validate a checkpoint file; one clear :class:`ConfigError` line otherwise."""
    return validate_checkpoint(load_torch_file(path), repr(str(path)), kind)


def export_policy(state: dict[str, Any]) -> dict[str, Any]:
    """The acting subset of a trainer state (no critic, optimisers, env state or log)."""
    return {k: state[k] for k in _POLICY_KEYS if k in state}
