"""Policy checkpoints: atomic save, validated load, export of the small shipped policy file.

Two kinds share one format tag (``format = "safeplatoon.mappo/1"``):

- ``train``: everything :meth:`~safeplatoon.marl.mappo.MAPPOTrainer.state_dict` holds (weights,
  optimisers, normalisers, schedule position, simulator state and generators, log rows);
- ``policy``: what acting needs (actor weights, observation normaliser, safety-layer gains) plus
  metadata (method, seed, config, predictor file, training progress). This is what ships in
  ``safeplatoon/data/policies/`` (a few tens of KB).

Both load with ``torch.load(weights_only=True)`` (plain tensors and containers only).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from ..config import ConfigError
from ..io import load_torch_file, write_with

FORMAT = "safeplatoon.mappo/1"
_REQUIRED = {
    "policy": ("method", "config", "mappo", "dims", "actor", "obs_rms", "safety", "predictor"),
    "train": ("method", "config", "mappo", "dims", "actor", "critic", "obs_rms", "state_rms",
              "value_norm", "actor_opt", "critic_opt", "progress", "env", "sample_generator", "log"),
}
_POLICY_KEYS = ("method", "seed", "config", "mappo", "predictor", "dims", "actor", "safety", "obs_rms",
                "progress", "torch_version")


def save_checkpoint(path: str | Path, state: dict[str, Any], kind: str) -> None:
    """Write ``state`` tagged with the format and ``kind`` atomically (``io.write_with``)."""
    data = {"format": FORMAT, "kind": kind, **state}
    write_with(path, lambda tmp: torch.save(data, tmp))


def validate_checkpoint(ck: Any, where: str, kind: str | None = None) -> dict[str, Any]:
    """Refuse anything that is not a complete MAPPO checkpoint (of ``kind`` if given)."""
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        raise ConfigError(f"field 'checkpoint': {where} is not a safeplatoon MAPPO checkpoint ({FORMAT})")
    got = ck.get("kind")
    if got not in _REQUIRED or (kind is not None and got != kind):
        want = kind or "train or policy"
        raise ConfigError(f"field 'checkpoint': {where} is a {got!r} checkpoint; expected {want}")
    missing = [k for k in _REQUIRED[got] if k not in ck]
    if missing:
        raise ConfigError(f"field 'checkpoint': {where} is incomplete (missing {', '.join(missing)})")
    return ck


def load_checkpoint(path: str | Path, kind: str | None = None) -> dict[str, Any]:
    """Load and validate a checkpoint file; one clear :class:`ConfigError` line otherwise."""
    return validate_checkpoint(load_torch_file(path), repr(str(path)), kind)


def export_policy(state: dict[str, Any]) -> dict[str, Any]:
    """The acting subset of a trainer state (no critic, optimisers, env state or log)."""
    return {k: state[k] for k in _POLICY_KEYS if k in state}
