"""The clairvoyant reference regions (evaluation data, ``data/oracle-regions/``) and every
controller's region set against them.

``data/oracle-regions/regions.json`` and its ``README.md`` are shipped verbatim as they were
given to the project (``../shared/data/oracle-regions/``; sha256 of ``regions.json``
``08236130...8063e``, checked by the tests). The README says how they were computed: for the
paper's platoon and the two scenarios of Fig. 3, on a 12 x 12 grid of magnitudes (rows, m/s^2)
x durations (cols, s), both ``linspace(1, 8, 12)``, a cell is 1 where a clairvoyant optimal
control search found a sequence of the two CAVs' accelerations that keeps every spacing at or
behind the first CAV positive for the whole 1000-step episode, and exact simulation of that
sequence confirmed it. For ``hdv-accel``, ``necessary_bound`` is an independent analytic
necessary condition: where it is 0 *no* controller can save the cell. It is a bound to compare
controllers with, not a controller.

:func:`load_reference` reads and validates the file (one :class:`~safeplatoon.config.ConfigError`
line per damage); :func:`reference_regions` runs controllers on exactly its grid (through
:func:`~.regions.safety_regions`, i.e. :func:`~.experiment.run_experiment`) and :func:`compare`
sets a controller's region against it: the cells it saves, those the reference saves and it does
not (``missed``), those it saves and the reference does not (``beyond``: none is possible for
``brake``, where the reference saves every cell) and those it saves outside the necessary bound
(``outside_bound``: always none, unless something is wrong in the simulator, the controller's
metrics or the reference).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from ..config import Config, ConfigError, PlatoonConfig
from ..config.drivers import DriversConfig
from ..loop.controllers import Controller
from ..plotting import draw_over_reference
from .regions import REGION_SCENARIOS, Region, safety_regions

REFERENCE_FILE = Path(__file__).resolve().parent.parent / "data" / "oracle-regions" / "regions.json"

# The reference's grid and totals, as its README states them (data/oracle-regions/README.md).
REFERENCE_POINTS = 12  # points per axis
REFERENCE_RANGE = (1.0, 8.0)  # magnitudes (m/s^2) and durations (s): linspace(1, 8, 12)
REFERENCE_TOTALS: dict[str, int] = {"brake": 144, "hdv-accel": 85}  # cells the search saved
NECESSARY_TOTAL = 95  # hdv-accel cells the analytic necessary condition allows
GRID_TOL = 1e-12  # |stored grid - linspace(1, 8, 12)|: the file holds numpy's float64 linspace
# The platoon the reference was computed for (README): n = 7, CAVs at 2 and 4, FVD HDVs, v* = 15,
# s* = 20, Euler at dt = 0.1 s, accelerations in [-5, 5], 1000 steps: the defaults of these fields.
REFERENCE_PLATOON_FIELDS = (
    "n", "cavs", "dt", "integrator", "steps", "s_star", "v_star", "a_min", "a_max", "hdv_model",
    "hdv_params", "hdv_noise_std",
)


@dataclass(frozen=True, eq=False)
class ReferenceRegions:
    """The reference: ``magnitudes`` / ``durations`` ``(12,)`` float64 (the file's own values),
    ``saved[scenario]`` ``(12, 12)`` bool (``[magnitude, duration]``, the file's ``oracle``) and
    ``necessary[scenario]`` (the analytic necessary bound; ``None`` where the file gives none,
    i.e. ``brake``, where every cell is saved)."""

    magnitudes: Tensor
    durations: Tensor
    cell_area: float
    saved: Mapping[str, Tensor]
    necessary: Mapping[str, Tensor | None]

    @property
    def scenarios(self) -> tuple[str, ...]:
        return tuple(self.saved)


def _fail(path: Path, msg: str) -> ConfigError:
    return ConfigError(f"reference regions {str(path)!r}: {msg}")


def _matrix(path: Path, x: Any, where: str) -> Tensor:
    n = REFERENCE_POINTS
    if not (isinstance(x, list) and len(x) == n and all(isinstance(r, list) and len(r) == n for r in x)):
        raise _fail(path, f"{where} must be a {n} x {n} list of lists")
    if not all(type(c) is int and c in (0, 1) for r in x for c in r):
        raise _fail(path, f"{where} must hold only the integers 0 and 1")
    return torch.tensor(x, dtype=torch.bool)


def load_reference(path: str | Path | None = None) -> ReferenceRegions:
    """Read and validate the reference file (``None``: the shipped :data:`REFERENCE_FILE`; module
    docstring); a missing, unreadable or damaged file, or one whose grid, cells or totals are not
    the README's, is refused with one line."""
    p = Path(REFERENCE_FILE if path is None else path)
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as e:
        raise _fail(p, f"cannot be read ({e.__class__.__name__})") from None
    except json.JSONDecodeError as e:
        raise _fail(p, f"is not valid JSON ({e.msg} at line {e.lineno})") from None
    if not isinstance(d, dict):
        raise _fail(p, "must hold a JSON object")
    missing = [k for k in ("grid", "rows", "cols", "cell_area", *REGION_SCENARIOS) if k not in d]
    if missing:
        raise _fail(p, f"missing key(s) {', '.join(missing)}")
    if (d["rows"], d["cols"]) != ("magnitude", "duration"):
        raise _fail(p, f"rows/cols must be 'magnitude'/'duration', got {d['rows']!r}/{d['cols']!r}")
    g = d["grid"]
    lo, hi = REFERENCE_RANGE
    want = torch.linspace(lo, hi, REFERENCE_POINTS, dtype=torch.float64)
    ok = (isinstance(g, list) and len(g) == REFERENCE_POINTS
          and all(type(x) in (int, float) and math.isfinite(x) for x in g))
    if not ok or (torch.tensor(g, dtype=torch.float64) - want).abs().max().item() > GRID_TOL:
        raise _fail(p, f"grid must be linspace({lo:g}, {hi:g}, {REFERENCE_POINTS}), got {str(g)[:80]}")
    step = (hi - lo) / (REFERENCE_POINTS - 1)
    area = d["cell_area"]
    if type(area) not in (int, float) or not abs(area - step * step) <= GRID_TOL:
        raise _fail(p, f"cell_area must be {step * step!r} (grid step squared), got {area!r}")
    saved: dict[str, Tensor] = {}
    necessary: dict[str, Tensor | None] = {}
    for scen in REGION_SCENARIOS:
        sec = d[scen]
        if not isinstance(sec, dict) or "oracle" not in sec:
            raise _fail(p, f"{scen} must be an object with an 'oracle' matrix")
        saved[scen] = _matrix(p, sec["oracle"], f"{scen}.oracle")
        if int(saved[scen].sum()) != REFERENCE_TOTALS[scen]:
            raise _fail(p, f"{scen}.oracle saves {int(saved[scen].sum())} cells; the reference saves "
                           f"{REFERENCE_TOTALS[scen]}")
        necessary[scen] = None
    if "necessary_bound" not in d["hdv-accel"]:
        raise _fail(p, "hdv-accel must have a 'necessary_bound' matrix")
    bound = _matrix(p, d["hdv-accel"]["necessary_bound"], "hdv-accel.necessary_bound")
    if int(bound.sum()) != NECESSARY_TOTAL:
        raise _fail(p, f"hdv-accel.necessary_bound allows {int(bound.sum())} cells; the reference's "
                       f"allows {NECESSARY_TOTAL}")
    if bool((saved["hdv-accel"] & ~bound).any()):
        raise _fail(p, "hdv-accel.oracle saves a cell outside hdv-accel.necessary_bound")
    necessary["hdv-accel"] = bound
    grid = torch.tensor(g, dtype=torch.float64)
    return ReferenceRegions(grid, grid.clone(), float(area), saved, necessary)


def check_reference_setting(cfg: Config) -> None:
    """Refuse (one line naming the field) a run whose physics is not the reference's (its README):
    another platoon, episode length, driver population, scenario onset or backend. What the CAVs
    observe (``v2v``) and how they act may differ: the reference bounds every controller."""
    default = PlatoonConfig()
    for f in REFERENCE_PLATOON_FIELDS:
        got, want = getattr(cfg.platoon, f), getattr(default, f)
        if got != want:
            raise ConfigError(f"field 'platoon.{f}': got {got!r}; the reference grid is for {want!r} only")
    if cfg.drivers != DriversConfig():
        raise ConfigError(f"field 'drivers.population': got {cfg.drivers.population!r} (or changed driver "
                          "ranges); the reference grid is for the paper drivers only")
    for f in ("start", "vehicle", "magnitude", "duration"):
        if getattr(cfg.scenario, f) is not None:
            raise ConfigError(f"field 'scenario.{f}': got {getattr(cfg.scenario, f)!r}; the reference grid "
                              "sets the scenarios' own defaults only")
    if cfg.backend != "native":
        raise ConfigError(f"field 'backend': got {cfg.backend!r}; the reference grid is for native only")


def reference_regions(
    cfg: Config, controllers: Mapping[str, Controller], ref: ReferenceRegions,
    scenarios: tuple[str, ...] = REGION_SCENARIOS,
) -> dict[str, dict[str, Region]]:
    """Every controller's region on exactly the reference's grid, one batched run per scenario."""
    return {s: safety_regions(cfg, dict(controllers), s, ref.magnitudes, ref.durations) for s in scenarios}


Cell = tuple[int, int]  # (magnitude index, duration index)


def _cells(mask: Tensor) -> tuple[Cell, ...]:
    return tuple((int(i), int(j)) for i, j in mask.nonzero().tolist())


@dataclass(frozen=True)
class Comparison:
    """One controller's region against the reference in one scenario (cells as
    ``(magnitude index, duration index)``)."""

    scenario: str
    saved: int
    cells: int
    reference_saved: int
    necessary_allowed: int | None
    missed: tuple[Cell, ...]  # the reference saves it, the controller does not
    beyond: tuple[Cell, ...]  # the controller saves it, the reference does not
    outside_bound: tuple[Cell, ...]  # the controller saves it where no controller can

    def to_json(self) -> dict[str, Any]:
        return {
            "saved": self.saved, "cells": self.cells, "reference_saved": self.reference_saved,
            "necessary_allowed": self.necessary_allowed,
            "missed": [list(c) for c in self.missed], "beyond": [list(c) for c in self.beyond],
            "outside_bound": [list(c) for c in self.outside_bound],
        }


def compare(region: Region, ref: ReferenceRegions, scenario: str) -> Comparison:
    """``region`` (on the reference's grid) against the reference of ``scenario``."""
    if not (torch.equal(region.magnitudes, ref.magnitudes) and torch.equal(region.durations, ref.durations)):
        raise ValueError("the region is not on the reference's grid")
    safe, oracle, bound = region.safe.bool(), ref.saved[scenario], ref.necessary[scenario]
    return Comparison(
        scenario, int(safe.sum()), int(safe.numel()), int(oracle.sum()),
        None if bound is None else int(bound.sum()),
        _cells(oracle & ~safe), _cells(safe & ~oracle),
        () if bound is None else _cells(safe & ~bound),
    )


def reference_region(ref: ReferenceRegions, scenario: str) -> Region:
    """The reference's saved cells as a :class:`~.regions.Region` (to draw under the controllers'
    regions; no ``min_h`` or relaxed steps of its own: zeros)."""
    safe = ref.saved[scenario]
    z = torch.zeros(safe.shape, dtype=torch.float64)
    return Region(ref.magnitudes.clone(), ref.durations.clone(), safe.clone(), z, z.clone())


def plot_over_reference(
    regions: Mapping[str, Region], ref: ReferenceRegions, scenario: str, path: str | Path
) -> Path:
    """Each controller's saved cells over the reference's (one panel each;
    :func:`~safeplatoon.plotting.draw_over_reference`)."""
    b = ref.necessary[scenario]
    bound = None if b is None else b.to(torch.float64).numpy()
    sets = {n: r.safe_set() for n, r in regions.items()}
    return draw_over_reference(reference_region(ref, scenario).safe_set(), bound, sets, scenario, path)
