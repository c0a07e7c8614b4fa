"""``safeplatoon regions``: safety-guaranteed regions (paper Fig. 3) over a magnitude x duration grid."""

from __future__ import annotations

import time
from pathlib import Path

import torch

from ..backends.dispatch import with_backend
from ..config import Config, ConfigError, split_list
from ..evaluation.controllers import make_controller
from ..evaluation.regions import DEFAULT_RANGES, parse_range, plot_regions, safety_regions
from ..loop.controllers import Controller
from ..methods import METHOD_IDS, Method, resolve_method
from ..presets import with_drivers
from ..runtime.io import check_staged_output, staged_output, write_json
from .common import check_barrier_applies, check_regions_size, resolve, under_config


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
    grid: int,
    magnitudes: str | None,
    durations: str | None,
    steps: int | None,
    config_file: str | None,
    out: str,
    backend: str | None = None,
    drivers: str | None = None,
    cav_barrier: str | None = None,
) -> None:
    cfg = resolve(config_file, **{"platoon.steps": steps, "safety.cav_barrier": cav_barrier})
    cfg = with_backend(with_drivers(cfg, drivers), backend)
    # --cav-barrier: m4/m5 run their variant trained with it (m5 -> m5-braking, the regions' keys)
    # the one lookup of each --controllers name (with --cav-barrier)
    methods = [resolve_method(n, cav_barrier, "controllers") for n in parse_controllers(controllers)]
    if len({m.id for m in methods}) != len(methods):
        raise ConfigError(f"field 'controllers': got {controllers!r}; names must be distinct")
    check_barrier_applies(cav_barrier, methods)  # none of them has a layer: the flag would do nothing
    (m_def, d_def) = DEFAULT_RANGES[scenario]
    m_lo, m_hi = parse_range(magnitudes, "magnitudes", m_def)
    d_lo, d_hi = parse_range(durations, "durations", d_def)
    check_regions_size(cfg, grid, len(methods))
    ctrls = build_controllers(methods, cfg)  # refuses unavailable controllers before work
    check_staged_output(out)  # the raw string: "" is refused, not read as "."
    mags = torch.linspace(m_lo, m_hi, grid, dtype=torch.float64)
    durs = torch.linspace(d_lo, d_hi, grid, dtype=torch.float64)
    t0 = time.perf_counter()
    regs = safety_regions(cfg, ctrls, scenario, mags, durs)
    wall = time.perf_counter() - t0
    with staged_output(out) as out_dir:  # published as a whole at the end (safeplatoon.runtime.io)
        write_json(out_dir / "regions.json", {n: r.to_json() for n, r in regs.items()})
        plot_regions(regs, scenario, out_dir / "regions.png")
    summary = ", ".join(
        f"{n}: {r.safe.sum().item()}/{r.safe.numel()} safe, area {r.area:.2f}" for n, r in regs.items()
    )
    print(f"{scenario} {grid}x{grid} in {wall:.1f} s -> {summary} -> {Path(out)}")
