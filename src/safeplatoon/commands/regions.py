"""``safeplatoon regions``: safety-guaranteed regions (paper Fig. 3) over a magnitude x duration grid."""

from __future__ import annotations

import time
from pathlib import Path

import torch

from ..backends.dispatch import with_backend
from ..config import Config, ConfigError, split_list
from ..evaluation.controllers import make_controller
from ..evaluation.reference_regions import (
    REFERENCE_POINTS,
    check_reference_setting,
    compare,
    load_reference,
    plot_over_reference,
)
from ..evaluation.regions import DEFAULT_RANGES, parse_range, plot_regions, safety_regions
from ..loop.controllers import Controller
from ..methods import METHOD_IDS, Method, resolve_method
from ..presets import with_drivers
from ..runtime.io import check_staged_output, staged_output, write_json
from .common import check_barrier_applies, check_escape_applies, check_regions_size, resolve, under_config

DEFAULT_GRID = 25  # [ours] points per axis of --grid (25 x 25: about 25 s for five controllers)
GRID_OF = ("reference",)  # --grid-of: the shipped reference's grid (data/oracle-regions)


def parse_controllers(text: str) -> list[str]:
    """``--controllers`` of ``regions`` and ``stress``: distinct registered method ids, no empty item."""
    allowed = f"comma-separated names from {', '.join(METHOD_IDS)}"
    names = split_list(text, "controllers", allowed)
    if any(x not in METHOD_IDS for x in names):
        raise ConfigError(f"field 'controllers': got {text!r}; allowed: {allowed}")
    if len(set(names)) != len(names):
        raise ConfigError(f"field 'controllers': got {text!r}; names must be distinct")
    return names


def build_controllers(methods: list[Method], cfg: Config) -> dict[str, Controller]:
    """The controllers of ``regions`` and ``stress``, keyed by the id each method was resolved to
    (with ``--cav-barrier``), each its variant under the config's barrier
    (:func:`~safeplatoon.commands.common.under_config`)."""
    return {m.id: make_controller(under_config(m, cfg), cfg, None) for m in methods}


def regions_command(
    *,
    scenario: str,
    controllers: str,
    grid: int | None,
    magnitudes: str | None,
    durations: str | None,
    steps: int | None,
    config_file: str | None,
    out: str,
    backend: str | None = None,
    drivers: str | None = None,
    cav_barrier: str | None = None,
    escape_tau: float | None = None,
    grid_of: str | None = None,
) -> None:
    """``--grid-of reference``: exactly the reference's 12 x 12 grid (magnitudes and durations
    1-8, :mod:`safeplatoon.evaluation.reference_regions`), each controller's region set against
    the reference in ``regions.json`` (key ``reference``) and drawn over it in ``regions.png``;
    it sets the grid, so ``--grid``, ``--magnitudes`` and ``--durations`` are refused with it, and
    the physics must be the reference's (paper platoon and drivers, 1000 steps, native)."""
    if grid_of is not None and grid_of not in GRID_OF:
        raise ConfigError(f"field 'grid_of': got {grid_of!r}; allowed: {', '.join(GRID_OF)}")
    if grid_of is not None:
        given = [f"--{k}" for k, v in (("grid", grid), ("magnitudes", magnitudes), ("durations", durations))
                 if v is not None]
        if given:
            raise ConfigError(f"field 'grid_of': --grid-of {grid_of} sets the grid ({REFERENCE_POINTS} x "
                              f"{REFERENCE_POINTS}, 1-8 on both axes); allowed: without {', '.join(given)}")
    cfg = resolve(config_file, **{"platoon.steps": steps, "safety.cav_barrier": cav_barrier,
                                  "safety.escape_tau": escape_tau})
    cfg = with_backend(with_drivers(cfg, drivers), backend)
    # --cav-barrier: m4/m5 run their variant trained with it (m5 -> m5-braking, the regions' keys)
    # the one lookup of each --controllers name (with --cav-barrier)
    methods = [resolve_method(n, cav_barrier, "controllers") for n in parse_controllers(controllers)]
    if len({m.id for m in methods}) != len(methods):
        raise ConfigError(f"field 'controllers': got {controllers!r}; names must be distinct")
    check_barrier_applies(cav_barrier, methods)  # none of them has a layer: the flag would do nothing
    check_escape_applies(cfg, [m.cav_barrier for m in (under_config(x, cfg) for x in methods) if m.layer])
    ref = None
    if grid_of is not None:
        check_reference_setting(cfg)
        ref = load_reference()  # the shipped file, validated (a damaged one: one line)
        grid, mags, durs = REFERENCE_POINTS, ref.magnitudes, ref.durations
    else:
        grid = DEFAULT_GRID if grid is None else grid
        (m_def, d_def) = DEFAULT_RANGES[scenario]
        m_lo, m_hi = parse_range(magnitudes, "magnitudes", m_def)
        d_lo, d_hi = parse_range(durations, "durations", d_def)
        mags = torch.linspace(m_lo, m_hi, grid, dtype=torch.float64)
        durs = torch.linspace(d_lo, d_hi, grid, dtype=torch.float64)
    check_regions_size(cfg, grid, len(methods))
    ctrls = build_controllers(methods, cfg)  # refuses unavailable controllers before work
    check_staged_output(out)  # the raw string: "" is refused, not read as "."
    t0 = time.perf_counter()
    regs = safety_regions(cfg, ctrls, scenario, mags, durs)
    wall = time.perf_counter() - t0
    against = {} if ref is None else {n: compare(r, ref, scenario) for n, r in regs.items()}
    with staged_output(out) as out_dir:  # published as a whole at the end (safeplatoon.runtime.io)
        write_json(out_dir / "regions.json", {
            n: r.to_json() | ({"reference": against[n].to_json()} if n in against else {})
            for n, r in regs.items()
        })
        if ref is None:
            plot_regions(regs, scenario, out_dir / "regions.png")
        else:
            plot_over_reference(regs, ref, scenario, out_dir / "regions.png")
    if ref is None:
        summary = ", ".join(
            f"{n}: {r.safe.sum().item()}/{r.safe.numel()} safe, area {r.area:.2f}" for n, r in regs.items()
        )
    else:
        summary = ", ".join(
            f"{n}: {c.saved}/{c.cells} saved (reference {c.reference_saved}), {len(c.missed)} missed, "
            f"{len(c.beyond)} beyond the reference, {len(c.outside_bound)} outside the necessary bound"
            for n, c in against.items()
        )
    print(f"{scenario} {grid}x{grid} in {wall:.1f} s -> {summary} -> {Path(out)}")
