"""Simulation backends other than the native batched simulator (:mod:`safeplatoon.platoon.simulator`).

- :mod:`safeplatoon.backends.sumo`: Eclipse SUMO through ``libsumo`` (optional extra ``sumo``);
  HDVs driven by SUMO's own car-following models, CAVs and the head commanded each step.
- :mod:`safeplatoon.config.sumo`: its config section ``sumo`` (imports no SUMO code).

Nothing here imports ``libsumo`` at import time, so the package works without the extra.
"""

BACKENDS: tuple[str, ...] = ("native", "sumo")
