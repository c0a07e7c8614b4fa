"""``safeplatoon reproduce``: every experiment of the paper's Section IV in one command.

With the shipped checkpoints (default), or retraining the predictor and M2-M5 from scratch
(``--retrain``), or on a tiny budget for tests (``--quick``), it runs

- the case studies of scenario 1 (M1, M2, M5) and scenario 2 (M1-M5): ``h`` and spacing over
  time (Figs. 4, 5) and the relative positions of all vehicles under M5 and M3 (Fig. 6);
- the safety-guaranteed regions of both scenarios for M1-M5 with the M5/M2 area ratio (Fig. 3);
- the sine-disturbance table (Table I);
- the conformal figure (Fig. 2) and the training curves (Fig. 7);

and writes ``report.md`` (figures embedded, every table beside the paper's values),
``table.csv``, ``regions.json`` and ``claims.json`` (each claim with the measured numbers and
``reproduced: true/false``). Every file is written atomically.
"""

from __future__ import annotations

import csv
import time
from pathlib import Path
from typing import Any

import torch

from ..config import Config, build_config
from ..conformal import fit_predictor
from ..conformal.config import QUICK
from ..controllers import CarFollowingController, Controller
from ..evaluation.case_studies import animate_case, plot_case, plot_positions, run_case, sine_table
from ..evaluation.claims import PAPER_REGION_RATIO, PAPER_TABLE, Evidence, check_claims
from ..evaluation.controllers import check_checkpoint, make_controller
from ..evaluation.figures import conformal_figure, training_figure, training_summary
from ..evaluation.regions import DEFAULT_RANGES, plot_regions, safety_regions
from ..io import atomic_open, check_output_folder, write_json
from ..marl.mappo import train
from ..marl.policy import shipped_log_path
from ..methods import BENCHMARK, REGISTRY
from ..progress import progress_bar
from .reproduce_extra import extra_stage

METHODS = BENCHMARK  # M1-M5, the rows of every table
LEARNED = tuple(m for m in METHODS if REGISTRY[m].learned)  # M2-M5: retrained by --retrain
QUICK_NOTE = " (quick budget: tiny grids and short runs, not the paper setting)"


def retrain_all(cfg: Config, work: Path, *, quick: bool, log: list[str]) -> dict[str, Path]:
    """Retrain from scratch: the conformal predictor (CAVs driven by M1, the shipped recipe), then
    M2-M5 with it (seed 0; the paper's 450 episodes, or a tiny budget with ``quick``)."""
    t0 = time.perf_counter()
    ccfg = cfg.conformal.model_validate({**cfg.conformal.model_dump(), **QUICK}) if quick else cfg.conformal
    res = fit_predictor(cfg, CarFollowingController(cfg.platoon), ccfg)
    pfile = work / "predictor.pt"
    res.predictor.save(pfile)
    log.append(
        f"predictor: C = {res.predictor.threshold:.4g} (eps {res.predictor.eps}) in "
        f"{time.perf_counter() - t0:.0f} s -> {pfile}"
    )
    tcfg = cfg.model_copy(update={"mappo": cfg.mappo.model_copy(update={"predictor_file": str(pfile)})})
    mcfg = tcfg.mappo.model_copy(update={"tensorboard": False, **({"episodes": 7} if quick else {})})
    paths = {}
    for m in LEARNED:
        t0 = time.perf_counter()
        paths[m] = train(tcfg, mcfg, m, 0, work / m, progress=False)
        log.append(f"{m}: {mcfg.episodes} episodes, seed 0, {time.perf_counter() - t0:.0f} s -> {paths[m]}")
    return paths


def _controllers(
    cfg: Config, retrain: bool, quick: bool, work: Path, log: list[str]
) -> dict[str, Controller]:
    if not retrain:
        return {m: make_controller(m, cfg, None) for m in METHODS}
    paths = retrain_all(cfg, work, quick=quick, log=log)
    return {
        m: make_controller(m, cfg, check_checkpoint(str(paths[m])) if m in paths else None) for m in METHODS
    }


def _shipped_logs() -> dict[str, Path]:
    return {m: shipped_log_path(m) for m in LEARNED}


def reproduce_command(*, out: str, quick: bool, retrain: bool = False) -> None:
    out_dir = Path(out)
    check_output_folder(out_dir)
    t_start = time.perf_counter()
    steps = 300 if quick else 1000
    grid = 4 if quick else 25
    cfg = build_config({"platoon": {"steps": steps}})
    log: list[str] = []
    work = out_dir / "retrain"
    ctrls = _controllers(cfg, retrain, quick, work, log)
    out_dir.mkdir(parents=True, exist_ok=True)
    fig_dir = out_dir / "figures"
    timings: dict[str, float] = {}
    stages = progress_bar(5, "reproduce", unit="stage")  # cases, regions, sine table, Figs. 2/7, extras

    def lap(name: str, t0: float) -> None:
        timings[name] = round(time.perf_counter() - t0, 2)
        stages.set_postfix_str(f"{name} done", refresh=False)
        stages.update()

    # ---- case studies (Figs. 4-6)
    t0 = time.perf_counter()
    first = min(cfg.platoon.cavs)
    sc2_vehicle = int(cfg.scenario.vehicle or 5)
    case1 = run_case(cfg, "brake", {m: ctrls[m] for m in ("m1", "m2", "m5")}, focus=first)
    case2 = run_case(cfg, "hdv-accel", dict(ctrls), focus=sc2_vehicle)
    figs = plot_case(case1, cfg, fig_dir, "fig4a5a_scenario1")
    figs += plot_case(case2, cfg, fig_dir, "fig4b5b_scenario2")
    figs.append(plot_positions(case2, cfg, ["m5", "m3"], fig_dir / "fig6_positions.png"))
    for k, case in ((1, case1), (2, case2)):  # one animated GIF per case study (quick: fewer frames)
        figs.append(animate_case(case, cfg, fig_dir / f"anim_scenario{k}.gif", stride=10 if quick else None))
    c1 = {m: case1.metrics(m) for m in case1.names}
    c2 = {m: case2.metrics(m) for m in case2.names}
    lap("case_studies", t0)

    # ---- safety-guaranteed regions (Fig. 3)
    t0 = time.perf_counter()
    regions_json: dict[str, Any] = {}
    areas: dict[str, dict[str, float]] = {}
    grids: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
    for scen in ("brake", "hdv-accel"):
        (mlo, mhi), (dlo, dhi) = DEFAULT_RANGES[scen]
        mags = torch.linspace(mlo, mhi, grid, dtype=torch.float64)
        durs = torch.linspace(dlo, dhi, grid, dtype=torch.float64)
        grids[scen] = (mags, durs)
        regs = safety_regions(cfg, dict(ctrls), scen, mags, durs)
        regions_json[scen] = {m: r.to_json() for m, r in regs.items()}
        areas[scen] = {m: r.area for m, r in regs.items()}
        figs.append(
            plot_regions({m: regs[m] for m in ("m2", "m5")}, scen, fig_dir / f"fig3_regions_{scen}.png")
        )
        figs.append(plot_regions(regs, scen, fig_dir / f"regions_all_{scen}.png"))
    lap("regions", t0)

    # ---- sine table (Table I)
    t0 = time.perf_counter()
    table = sine_table(cfg, dict(ctrls))
    lap("sine_table", t0)

    # ---- Figs. 2 and 7
    t0 = time.perf_counter()
    pfile = work / "predictor.pt" if retrain else None
    fig2, coverage = conformal_figure(cfg, fig_dir / "fig2_conformal.png", pfile, quick=quick)
    logs = {m: work / m / "log.csv" for m in LEARNED} if retrain else _shipped_logs()
    fig7 = training_figure(logs, fig_dir / "fig7_training.png")
    training = training_summary(logs)
    lap("figures_2_7", t0)

    claims = check_claims(c1, c2, areas, table, training)
    # ---- every shipped seed, the extra controllers, the robust-mix table (issue 13)
    t0 = time.perf_counter()
    claims, extra_lines, _ = extra_stage(cfg, ctrls, Evidence(c1, c2, areas, table, training), claims, grids,
                                         (first, sc2_vehicle), fig_dir, out_dir, quick=quick, retrain=retrain)
    lap("extras", t0)
    stages.close()
    write_json(out_dir / "claims.json", claims)
    write_json(out_dir / "regions.json", regions_json)
    with atomic_open(out_dir / "table.csv") as fh:
        w = csv.writer(fh)
        w.writerow(["method", "avg_time_headway", "aave"])
        for m in METHODS:
            w.writerow([m, f"{table[m]['avg_time_headway']:.6f}", f"{table[m]['aave']:.6f}"])
    timings["total"] = round(time.perf_counter() - t_start, 2)
    cases = {f"scenario{k}": {m: v.to_json() for m, v in c.items()} for k, c in ((1, c1), (2, c2))}
    write_json(out_dir / "cases.json", {**cases, "timings_s": timings})
    report = _report(
        cfg,
        c1,
        c2,
        areas,
        table,
        claims,
        out_dir,
        fig_dir,
        fig2,
        fig7,
        coverage,
        timings,
        retrain=retrain,
        quick=quick,
        grid=grid,
        log=log,
        extra=extra_lines,
    )
    with atomic_open(out_dir / "report.md") as fh:
        fh.write(report)
    n_ok = sum(c["reproduced"] for c in claims)
    print(
        f"{n_ok}/{len(claims)} claims reproduced; report: {out_dir / 'report.md'} ({timings['total']:.0f} s)"
    )


def _fmt(x: Any, nd: int = 3) -> str:
    if x is None:
        return "n/a"
    if isinstance(x, dict):
        return "{" + ", ".join(f"{k}: {_fmt(v, nd)}" for k, v in x.items()) + "}"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        return f"{x:.{nd}f}"
    return str(x)


def _report(
    cfg: Config,
    c1: dict,
    c2: dict,
    areas: dict,
    table: dict,
    claims: list,
    out_dir: Path,
    fig_dir: Path,
    fig2: Path | None,
    fig7: Path | None,
    coverage: dict | None,
    timings: dict,
    *,
    retrain: bool,
    quick: bool,
    grid: int,
    log: list[str],
    extra: list[str] | None = None,
) -> str:
    def img(p: Path | None, alt: str) -> str:
        return (
            f"![{alt}]({p.relative_to(out_dir).as_posix()})\n"
            if p is not None
            else f"*{alt}: not available*\n"
        )

    src = "retrained from scratch" if retrain else "shipped checkpoints"
    L = [
        "# Reproduction of Zhou et al., Section IV\n",
        f"Controllers: {src}{QUICK_NOTE if quick else ''}. Platoon n = {cfg.platoon.n}, "
        f"CAVs {cfg.platoon.cavs}, {cfg.platoon.steps} steps of {cfg.platoon.dt} s. "
        f"Wall time {timings['total']:.0f} s.\n",
        "## Claims\n",
        "| claim | paper | measured | reproduced |",
        "| --- | --- | --- | --- |",
    ]
    for c in claims:
        meas = (
            ", ".join(f"{k}={_fmt(v)}" for k, v in c["measured"].items())
            if isinstance(c["measured"], dict)
            else ""
        )
        verdict = "**yes**" if c["reproduced"] else ("no" if c["evaluated"] else "not evaluated")
        L.append(f"| {c['claim']} | {_fmt(c['paper'])} | {meas} | {verdict} |")
    L += [
        "",
        "## Table I: sine disturbance\n",
        "| method | avg time headway (s): paper | ours | AAVE (m/s): paper | ours |",
        "| --- | --- | --- | --- | --- |",
    ]
    for m in METHODS:
        p = PAPER_TABLE[m]
        L.append(
            f"| {REGISTRY[m].label} | {p['avg_time_headway']:.2f} | {table[m]['avg_time_headway']:.2f} "
            f"| {p['aave']:.2f} | {table[m]['aave']:.2f} |"
        )
    L += [
        "",
        f"## Fig. 3: safety-guaranteed regions ({grid} x {grid} grid)\n",
        "| scenario | " + " | ".join(m.upper() for m in METHODS) + " | M5/M2 ours | M5/M2 paper |",
        "| --- " * (len(METHODS) + 3) + "|",
    ]
    for scen in ("brake", "hdv-accel"):
        a = areas[scen]
        ratio = a["m5"] / a["m2"] if a["m2"] > 0 else float("inf")
        L.append(
            f"| {scen} | "
            + " | ".join(f"{a[m]:.1f}" for m in METHODS)
            + f" | {ratio:.2f} | {PAPER_REGION_RATIO[scen]:.1f} |"
        )
    L += ["", "Areas in m/s^2 x s; a cell is safe when no vehicle at or behind the first CAV collides.", ""]
    for scen in ("brake", "hdv-accel"):
        L.append(img(fig_dir / f"fig3_regions_{scen}.png", f"regions {scen}, M2 and M5"))
        L.append(img(fig_dir / f"regions_all_{scen}.png", f"regions {scen}, all methods"))
    L += [
        "## Figs. 4-5: scenario 1 (head brakes) and scenario 2 (HDV 5 accelerates)\n",
        "| scenario | method | collision | first collision (s) | min h (m) | min spacing (m) | relaxed |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for label, cs in (("1", c1), ("2", c2)):
        for m, v in cs.items():
            L.append(
                f"| {label} | {m.upper()} | {_fmt(v.collision)} | {_fmt(v.first_collision_time, 1)} | "
                f"{v.min_h:.2f} | {v.min_spacing:.2f} | {_fmt(v.stats.get('relaxed_steps', 0.0), 0)} |"
            )
    L.append("")
    for stem in ("fig4a5a_scenario1", "fig4b5b_scenario2"):
        L.append(img(fig_dir / f"{stem}_h.png", f"{stem} h"))
        L.append(img(fig_dir / f"{stem}_spacing.png", f"{stem} spacing"))
    L += [
        "## Fig. 6: positions relative to the head in scenario 2 (M5, M3)\n",
        img(fig_dir / "fig6_positions.png", "fig6"),
        "## Animations of the case studies (one lane per method; red outline: spacing <= 0)\n",
        img(fig_dir / "anim_scenario1.gif", "scenario 1 animation"),
        img(fig_dir / "anim_scenario2.gif", "scenario 2 animation"),
    ]
    L += ["## Fig. 2: conformal prediction for HDV 1\n", img(fig2, "fig2")]
    if coverage:
        L.append("Empirical coverage: " + ", ".join(f"{k}={_fmt(v)}" for k, v in coverage.items()) + "\n")
    L += ["## Fig. 7: training curves\n", img(fig7, "fig7")]
    if log:
        L += ["## Retraining log\n", *[f"- {x}" for x in log], ""]
    L += extra or []
    L += ["## Timings (s)\n", ", ".join(f"{k}: {v}" for k, v in timings.items()), ""]
    return "\n".join(L) + "\n"
