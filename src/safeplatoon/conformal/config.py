"""The ``conformal`` config section: :class:`~safeplatoon.config.ConformalConfig`, defined with every
other section in :mod:`safeplatoon.config` and re-exported here, and the ``--quick`` budget."""

from __future__ import annotations

from typing import Any

from ..config import ConformalConfig

__all__ = ["QUICK", "ConformalConfig"]

# ``--quick``: seconds instead of minutes (tests, smoke runs) [ours].
QUICK: dict[str, Any] = {"envs": 8, "steps": 200, "max_epochs": 15, "patience": 5, "hidden": [32, 32]}
