"""``safeplatoon reproduce``: every experiment of the paper's Section IV in one command.

With the shipped checkpoints (default), or retraining the predictor and M2-M5 from scratch
(``--retrain``), or on a tiny budget for tests (``--quick``), it runs

- the case studies of scenario 1 (M1, M2, M5) and scenario 2 (M1-M5): ``h`` and spacing over
  time (Figs. 4, 5) and the relative positions of all vehicles under M5 and M3 (Fig. 6);
- the safety-guaranteed regions of both scenarios for M1-M5 with the M5/M2 area ratio (Fig. 3);
- the sine-disturbance table (Table I);
- the conformal figure (Fig. 2) and the training curves (Fig. 7);
- "Under uncertainty" (issue 11): stress runs of M3, M4, M5 and the E_con ablation for the
  driver populations paper, noisy, heterogeneous and holdout, each population's coverage and a
  computed verdict on "conformal prediction improves safety"
  (:mod:`safeplatoon.evaluation.uncertainty`; shipped policies and predictors);

and writes ``report.md`` (figures embedded, every table beside the paper's values),
``table.csv``, ``regions.json`` and ``claims.json`` (each claim with the measured numbers and
``reproduced: true/false``). Everything is written into a staging folder beside ``--out`` and
published as a whole at the end (:func:`safeplatoon.io.staged_output`): an interrupted run leaves
the earlier result or nothing.

Beyond the paper (issue 12), section "A braking-aware barrier" evaluates M4/M5 trained with the
braking-aware CAV barrier beside the paper-barrier M4/M5 (:mod:`safeplatoon.evaluation.braking`):
its claims are appended to ``claims.json``, its regions join ``regions.json`` (keys
``m4-braking``, ``m5-braking``), its sine rows go to ``table_braking.csv`` and its case numbers to
``cases.json`` (key ``braking``); the paper's entries stay as they are. ``--cav-barrier braking``
makes the M4/M5 rows of the paper's tables those variants.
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
from ..evaluation.braking import braking_section
from ..evaluation.case_studies import animate_case, plot_case, plot_positions, run_case, sine_table
from ..evaluation.claims import PAPER_REGION_RATIO, PAPER_TABLE, Evidence, check_claims
from ..evaluation.controllers import check_checkpoint, make_controller
from ..evaluation.figures import conformal_figure, training_figure, training_summary
from ..evaluation.regions import DEFAULT_RANGES, plot_regions, safety_regions
from ..evaluation.stress import plot_stress_summary
from ..evaluation.sumo_drivers import QUICK_EVAL, SumoEvalConfig, sumo_markdown, sumo_section_or_none
from ..evaluation.uncertainty import ABLATION, CONTROLLERS, REPRODUCE_EPISODES, under_uncertainty
from ..io import atomic_open, check_staged_output, staged_output, write_json
from ..marl.mappo import TrainingDivergedError, train
from ..marl.policy import shipped_log_path
from ..methods import BARRIER_VARIANTS, BENCHMARK, REGISTRY, TRAINABLE
from ..progress import progress_bar
from .exits import EXIT_DIVERGED, CommandError
from .reproduce_extra import extra_stage

METHODS = BENCHMARK  # M1-M5, the rows of every table
LEARNED = tuple(m for m in METHODS if REGISTRY[m].learned)  # M2-M5: the paper's learned methods
RETRAINED = TRAINABLE  # retrained by --retrain: M2-M5 and the registry's trainable variants (m4/m5-braking)
# the variants of section "A braking-aware barrier" (m4-braking, m5-braking)
BRAKING = tuple(v for (_, b), v in BARRIER_VARIANTS.items() if b == "braking")
QUICK_NOTE = " (quick budget: tiny grids and short runs, not the paper setting)"


def retrain_all(cfg: Config, work: Path, *, quick: bool, log: list[str]) -> dict[str, Path]:
    """Retrain from scratch: the conformal predictor (CAVs driven by M1, the shipped recipe), then
    every trainable method of the registry (:data:`RETRAINED`: M2-M5, M4/M5-braking) with it (seed 0;
    the paper's 450 episodes, or a tiny budget with ``quick``)."""
    t0 = time.perf_counter()
    ccfg = cfg.conformal.model_validate({**cfg.conformal.model_dump(), **QUICK}) if quick else cfg.conformal
    res = fit_predictor(cfg, CarFollowingController(cfg.platoon), ccfg)
    pfile = work / "predictor.pt"
    res.predictor.save(pfile)
    log.append(
        f"predictor: C = {res.predictor.threshold:.4g} (eps {res.predictor.eps}) in "
        f"{time.perf_counter() - t0:.0f} s -> {pfile.relative_to(work.parent)}"
    )
    tcfg = cfg.model_copy(update={"mappo": cfg.mappo.model_copy(update={"predictor_file": str(pfile)})})
    mcfg = tcfg.mappo.model_copy(update={"tensorboard": False, **({"episodes": 7} if quick else {})})
    paths = {}
    for m in RETRAINED:
        t0 = time.perf_counter()
        paths[m] = train(_trained_config(tcfg, m), mcfg, m, 0, work / m, progress=False)
        rel = paths[m].relative_to(work.parent)
        log.append(f"{m}: {mcfg.episodes} episodes, seed 0, {time.perf_counter() - t0:.0f} s -> {rel}")
    return paths


def _trained_config(cfg: Config, method: str) -> Config:
    """``cfg`` with the method's CAV barrier recorded (as ``safeplatoon train`` does)."""
    m = REGISTRY[method]
    if m.layer is None or cfg.safety.cav_barrier == m.cav_barrier:
        return cfg
    safety = cfg.safety.model_copy(update={"cav_barrier": m.cav_barrier})
    return cfg.model_copy(update={"safety": safety})


def _controllers(
    cfg: Config, retrain: bool, quick: bool, work: Path, log: list[str]
) -> dict[str, Controller]:
    """Controllers of M1-M5 and of the braking variants, by registry id."""
    names = (*METHODS, *BRAKING)
    if not retrain:
        return {m: make_controller(m, cfg, None) for m in names}
    paths = retrain_all(cfg, work, quick=quick, log=log)
    return {
        m: make_controller(m, cfg, check_checkpoint(str(paths[m])) if m in paths else None) for m in names
    }


def _benchmark_rows(every: dict[str, Controller], cav_barrier: str | None) -> dict[str, Controller]:
    """The M1-M5 rows: with ``--cav-barrier`` a method's registered variant with that barrier
    (m4 -> m4-braking) where one exists."""
    pick = {m: BARRIER_VARIANTS.get((m, cav_barrier), m) if cav_barrier else m for m in METHODS}
    return {m: every[pick[m]] for m in METHODS}


def _shipped_logs() -> dict[str, Path]:
    return {m: shipped_log_path(m) for m in LEARNED}


def reproduce_command(
    *, out: str, quick: bool, retrain: bool = False, cav_barrier: str | None = None
) -> None:
    """Validate ``out`` (the raw string: ``""`` is refused), then run everything into a staging
    folder that is published as ``out`` at the end."""
    check_staged_output(out)
    try:
        with staged_output(out) as stage:
            n_ok, n_claims, total = _reproduce(stage, quick=quick, retrain=retrain, cav_barrier=cav_barrier)
    except TrainingDivergedError as exc:
        raise CommandError(str(exc), EXIT_DIVERGED) from None
    print(f"{n_ok}/{n_claims} claims reproduced; report: {Path(out) / 'report.md'} ({total:.0f} s)")


def _reproduce(
    out_dir: Path, *, quick: bool, retrain: bool, cav_barrier: str | None
) -> tuple[int, int, float]:
    """Every experiment, written into ``out_dir``; returns (claims reproduced, claims, seconds)."""
    t_start = time.perf_counter()
    steps = 300 if quick else 1000
    grid = 4 if quick else 25
    cfg = build_config({"platoon": {"steps": steps}})
    log: list[str] = []
    work = out_dir / "retrain"
    every = _controllers(cfg, retrain, quick, work, log)
    ctrls = _benchmark_rows(every, cav_barrier)
    fig_dir = out_dir / "figures"
    timings: dict[str, float] = {}
    # case studies, regions, sine table, Figs. 2/7, braking, under uncertainty, seeds and extras
    stages = progress_bar(7, "reproduce", unit="stage")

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

    # ---- the braking-aware barrier beside the paper's (not in the paper; issue 12)
    t0 = time.perf_counter()
    blogs = {m: (work / m / "log.csv") if retrain else shipped_log_path(m) for m in BRAKING}
    brk = braking_section(cfg, every, regions_json, grid, fig_dir, blogs)
    for scen, regs in brk.regions.items():
        regions_json[scen].update(regs)
    lap("braking", t0)

    # ---- under uncertainty (issue 11): after every number above, which it does not touch
    t0 = time.perf_counter()
    unc = under_uncertainty(build_config({}), quick=quick)
    for pop, u in unc.items():
        figs.append(plot_stress_summary(u["stress"], f"stress ({pop} drivers, N = {u['episodes']})",
                                        fig_dir / f"stress_{pop}.png"))
    lap("under_uncertainty", t0)

    # ---- under SUMO drivers (issue 14; skipped with a note without libsumo)
    t0 = time.perf_counter()
    sumo = sumo_section_or_none(build_config(), QUICK_EVAL if quick else SumoEvalConfig())
    timings["under_sumo"] = round(time.perf_counter() - t0, 2)
    if sumo is not None:
        write_json(out_dir / "sumo.json", sumo.to_json())
    claims = check_claims(c1, c2, areas, table, training, sumo=sumo.evidence if sumo is not None else None,
                          uncertainty=unc) + brk.claims
    # ---- every shipped seed, the extra controllers, the robust-mix table (issue 13)
    t0 = time.perf_counter()
    claims, extra_lines, _ = extra_stage(cfg, ctrls, Evidence(c1, c2, areas, table, training), claims, grids,
                                         (first, sc2_vehicle), fig_dir, out_dir, quick=quick, retrain=retrain)
    lap("extras", t0)
    stages.close()
    write_json(out_dir / "claims.json", claims)
    write_json(out_dir / "regions.json", regions_json)
    write_json(out_dir / "uncertainty.json", unc)
    with atomic_open(out_dir / "table.csv") as fh:
        w = csv.writer(fh)
        w.writerow(["method", "avg_time_headway", "aave"])
        for m in METHODS:
            w.writerow([m, f"{table[m]['avg_time_headway']:.6f}", f"{table[m]['aave']:.6f}"])
    with atomic_open(out_dir / "table_braking.csv") as fh:  # Table I, the paper barrier's M4/M5 beside
        w = csv.writer(fh)
        w.writerow(["method", "cav_barrier", "avg_time_headway", "aave"])
        for m, row in brk.table.items():
            w.writerow([m, REGISTRY[m].cav_barrier, f"{row['avg_time_headway']:.6f}", f"{row['aave']:.6f}"])
    timings["total"] = round(time.perf_counter() - t_start, 2)
    cases = {f"scenario{k}": {m: v.to_json() for m, v in c.items()} for k, c in ((1, c1), (2, c2))}
    write_json(out_dir / "cases.json", {**cases, "braking": brk.cases, "timings_s": timings})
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
        unc,
        retrain=retrain,
        quick=quick,
        grid=grid,
        log=log,
        extra=[*brk.lines, *extra_lines],
        cav_barrier=cav_barrier,
    )
    report += "\n".join(sumo_markdown(sumo, c1, c2, steps)) + "\n"
    with atomic_open(out_dir / "report.md") as fh:
        fh.write(report)
    return sum(c["reproduced"] for c in claims), len(claims), timings["total"]


def _ci(s: dict, key: str, nd: int = 3) -> str:
    lo, hi = s[f"{key}_ci"]
    return f"{s[f'{key}_rate' if f'{key}_rate' in s else key]:.{nd}f} [{lo:.{nd}f}, {hi:.{nd}f}]"


def _uncertainty_section(unc: dict, out_dir: Path, fig_dir: Path, img: Any) -> list[str]:
    """Report section "Under uncertainty" (issue 11), from :func:`under_uncertainty`'s records."""
    first = next(iter(unc.values()))
    L = [
        "## Under uncertainty: driver populations and the measured value of conformal prediction\n",
        f"Stress episodes (`safeplatoon stress`, scenario `mixed`, {first['episodes']} per controller and "
        f"population, the same episodes for every controller; {REPRODUCE_EPISODES} in a full run). "
        "Shipped policies, and for each population the predictor shipped for it. "
        f"`{ABLATION}` is M5's policy behind the cooperative layer without `E_con`: M5 against it "
        "isolates the margin. Rates are fractions of episodes with 95 % Wilson intervals; headway "
        "and AAVE are episode means with 95 % bootstrap intervals. A violation is `h < -1e-9 m` of a "
        "vehicle at or behind the first CAV at some step.\n",
    ]
    for pop, u in unc.items():
        cov = u["coverage"]
        L += [
            f"### Drivers: {pop} (predictor `{u['predictor']}`, C = {cov['threshold_C']:.4g} m/s^2)\n",
            "| controller | collisions | violations | relaxed | avg time headway (s) | AAVE (m/s) | "
            "coverage under stress |",
            "| --- | --- | --- | --- | --- | --- | --- |",
        ]
        for n in CONTROLLERS:
            s = u["stress"][n]
            c = s.get("coverage")
            L.append(
                f"| {n.upper()} | {_ci(s, 'collision')} | {_ci(s, 'violation')} | {_ci(s, 'relaxed')} | "
                f"{_ci(s, 'avg_time_headway', 2)} | {_ci(s, 'aave', 2)} | "
                f"{'n/a' if c is None else f'{c:.4f}'} |"
            )
        v = u["verdict"]
        p = u["paired"]
        L += [
            "",
            f"Coverage of C on fresh rollouts of M5 under the training disturbance ({cov['rollouts']} x "
            f"{cov['steps']} steps, seed {cov['seed']}): **{cov['coverage']:.4f}** (N = {cov['n']}, target "
            f"{1 - cov['eps']:.2f}, tolerance {cov['tolerance']:.4f}: "
            f"{'within' if cov['within_tolerance'] else 'short'}).",
        ]
        aci = u.get("coverage_aci")
        if aci is not None:
            L.append(
                f"With online adaptive conformal inference (ACI) on the same rollouts: coverage "
                f"**{aci['coverage']:.4f}**, mean bound {aci['mean_bound']:.3f} m/s^2."
            )
        L += [
            "",
            f"Verdict, conformal prediction improves safety: **{v['verdict']}** ({v['test']}; "
            f"violations M5 - ablation {v['violation_diff']:+.3f}, violated only by M5 / only by the "
            f"ablation {p['violation_m5_only']} / {p[f'violation_{ABLATION}_only']}, "
            f"p = {v['p_values'].get('violation', float('nan')):.2g}; collisions "
            f"{v['collision_diff']:+.3f}, {p['collision_m5_only']} / {p[f'collision_{ABLATION}_only']}, "
            f"p = {v['p_values'].get('collision', float('nan')):.2g}; the 95 % intervals "
            f"{'are' if any(v['intervals_separated'].values()) else 'are not'} separated). "
            f"Cost of the margin (M5 - ablation): headway {v['headway_cost_s']:+.3f} s, "
            f"AAVE {v['aave_cost']:+.3f} m/s.\n",
            img(fig_dir / f"stress_{pop}.png", f"stress rates, {pop}"),
        ]
    return L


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
    unc: dict,
    *,
    retrain: bool,
    quick: bool,
    grid: int,
    log: list[str],
    extra: list[str] | None = None,
    cav_barrier: str | None = None,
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
        f"Wall time {timings['total']:.0f} s."
        + (f" M4/M5 rows: their variants with the {cav_barrier} barrier (--cav-barrier)." if cav_barrier
           and cav_barrier != "paper" else "") + "\n",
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
    L += _uncertainty_section(unc, out_dir, fig_dir, img)
    if log:
        L += ["## Retraining log\n", *[f"- {x}" for x in log], ""]
    L += [*(extra or []), "## Timings (s)\n", ", ".join(f"{k}: {v}" for k, v in timings.items()), ""]
    return "\n".join(L) + "\n"
