"""The report of ``safeplatoon reproduce`` (``report.md``): its paper sections, from the results
(:func:`report`), and the "Under uncertainty" section (:func:`uncertainty_section`). Pure text:
it runs nothing."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..config import Config
from ..evaluation.claims import PAPER_REGION_RATIO, PAPER_TABLE
from ..evaluation.uncertainty import ABLATION, CONTROLLERS, REPRODUCE_EPISODES
from ..methods import REGISTRY
from .reproduce_jobs import METHODS

QUICK_NOTE = " (quick budget: tiny grids and short runs, not the paper setting)"


def _ci(s: dict, key: str, nd: int = 3) -> str:
    lo, hi = s[f"{key}_ci"]
    return f"{s[f'{key}_rate' if f'{key}_rate' in s else key]:.{nd}f} [{lo:.{nd}f}, {hi:.{nd}f}]"


def uncertainty_section(unc: dict, out_dir: Path, fig_dir: Path, img: Any) -> list[str]:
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


def report(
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
    L += uncertainty_section(unc, out_dir, fig_dir, img)
    if log:
        L += ["## Retraining log\n", *[f"- {x}" for x in log], ""]
    jobs = {k: v for k, v in timings.items() if k not in ("total", "workers")}
    L += [*(extra or []), "## Timings (s)\n",
          f"Total {timings['total']} s with {timings.get('workers', 1)} worker process(es). Seconds of "
          "each job (with more than one worker the jobs run side by side, so they add up to more than "
          "the total):\n",
          ", ".join(f"{k}: {v}" for k, v in jobs.items()), ""]
    return "\n".join(L) + "\n"
