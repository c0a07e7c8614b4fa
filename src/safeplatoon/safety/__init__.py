"""Cooperative CBF safety layer (paper Sec. III-B, III-D; SPEC.md section 6).

- :class:`SafetyConfig`: the ``safety`` config section (defined in :mod:`safeplatoon.config`);
- :class:`CBFLayer`: batched differentiable safety QPs of every CAV (modes noncoop, coop,
  coop-cp), returning a :class:`SafetyOutput`;
- :class:`SafeController` / :func:`with_safety`: a nominal controller behind the layer;
- :mod:`.cbf`: the CBF maths, written once (``h``, ``h_suf``, Lie derivatives, row right-hand
  sides, exact relaxation, :func:`e_con` of paper Eq. represent error bound) and the pluggable CAV
  barrier (:class:`CAVBarrier`, :class:`CAVRows`, :class:`PaperBarrier`; :data:`CAV_BARRIERS`).

The layer modules (which load the numba QP solver) are imported on first use, so importing the
package for :class:`SafetyConfig` stays cheap.
"""

from __future__ import annotations

import importlib
from typing import Any

from .config import SAFETY_MODES, SafetyConfig, SafetyMode

_LAZY = {
    "CBFLayer": "layer", "CBFTerms": "layer", "SafetyOutput": "layer", "CAV_BARRIERS": "layer",
    "e_con": "cbf", "CAVBarrier": "cbf", "CAVRows": "cbf", "PaperBarrier": "cbf",
    "SafeController": "controller", "share_nominal_actions": "controller", "with_safety": "controller",
    "QPStructure": "structure", "build_structure": "structure", "linear_form": "structure",
}

__all__ = [
    "CAV_BARRIERS",
    "SAFETY_MODES",
    "CAVBarrier",
    "CAVRows",
    "CBFLayer",
    "CBFTerms",
    "PaperBarrier",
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
