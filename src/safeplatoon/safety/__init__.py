"""Cooperative CBF safety layer (paper Sec. III-B, III-D; SPEC.md section 6).

- :class:`SafetyConfig`: the ``safety`` config section (defined in :mod:`safeplatoon.config`);
- :class:`CBFLayer`: batched differentiable safety QPs of every CAV (modes noncoop, coop,
  coop-cp), returning a :class:`SafetyOutput`;
- :class:`SafeController` / :func:`with_safety`: a nominal controller behind the layer;
- :func:`e_con`: the conformal margin of paper Eq. (represent error bound).

The layer modules (which load the numba QP solver) are imported on first use, so importing the
package for :class:`SafetyConfig` stays cheap.
"""

from __future__ import annotations

import importlib
from typing import Any

from .config import SAFETY_MODES, SafetyConfig, SafetyMode

_LAZY = {
    "CBFLayer": "layer", "CBFTerms": "layer", "SafetyOutput": "layer", "e_con": "layer",
    "SafeController": "controller", "share_nominal_actions": "controller", "with_safety": "controller",
    "QPStructure": "structure", "build_structure": "structure", "linear_form": "structure",
}

__all__ = [
    "SAFETY_MODES",
    "CBFLayer",
    "CBFTerms",
    "QPStructure",
    "SafeController",
    "SafetyConfig",
    "SafetyMode",
    "SafetyOutput",
    "build_structure",
    "e_con",
    "linear_form",
    "share_nominal_actions",
    "with_safety",
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
