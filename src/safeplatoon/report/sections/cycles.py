"""Section "Drive cycles": the M1-M5 rows on every head-velocity profile (cruise-speed steps up and
down, a stop-and-go, the normalised ECE-15 urban and EUDC highway cycles;
:mod:`safeplatoon.evaluation.cycles`), one batched run of :func:`~safeplatoon.evaluation.cycles.run_cycles`.
Its claims are the expectations of a controller deployed beyond the paper's one cruise speed,
declared over :class:`CyclesEvidence` and checked, not assumed (``paper``: not in the paper); its
numbers go to ``cycles.json``. Every claim is also checked on each shipped extra seed of the
learned rows it reads (M2, M5: :data:`SEED_ROWS`; a job of their own, ``cycles_seeds``), so it
carries ``per_seed`` and ``holds_in`` over the seeds like the paper's claims."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

from ...config import PROFILES, SCENARIO_DEFAULTS, RewardConfig
from ...evaluation.claims import H_TOL, Claim
from ...evaluation.cycles import CycleRow, run_cycles
from ...evaluation.seeds import seed_controllers, shipped_seeds
from ...methods import get_method
from ...platoon.scenarios import CYCLES
from .. import fmt
from ..files import write_json
from ..plan import Plan
from ..runner import Job
from ..section import ClaimRecord, Context, Section, SeedVerdict

NOT_IN_PAPER = "not in the paper (our expectation)"
# [ours] steps of each profile in the full report: 130 s covers both cruise steps and the
# stop-and-go (their tables end by 40 s), the urban cycle's first 130 s (two of its standstills,
# at 5 m/s, and the climbs after them) and the highway cycle's climbs to 120 km/h and its
# deceleration to the final standstill (at 129 s); sized so the section's one batched run stays
# near 4 CPU-s on the idle 2-core machine. --quick: the plan's 300 steps.
CYCLE_STEPS = 1300
# the reward's efficiency threshold (paper Sec. III-A: r_eff = -1 when TH >= 2.5 s)
TH_LIMIT = RewardConfig().th_threshold
# [ours] the learned rows the claims read, run per shipped extra seed (M3/M4 are in the table only)
SEED_ROWS: tuple[str, ...] = ("m2", "m5")


def cycle_steps(plan: Plan) -> int:
    return plan.steps if plan.quick else CYCLE_STEPS


@dataclass(frozen=True)
class CyclesEvidence:
    """What the claims are checked on: ``rows[profile][controller]`` (keyed by row name m1-m5)."""

    rows: Mapping[str, Mapping[str, CycleRow]]

    def of(self, m: str) -> dict[str, CycleRow]:
        return {p: r[m] for p, r in self.rows.items() if m in r}


@dataclass(frozen=True)
class CyclesResult:
    """The job's result: ``rows[profile][row name]`` and the steps each profile ran."""

    rows: Mapping[str, Mapping[str, CycleRow]]
    steps: int


def job_cycles(plan: Plan) -> CyclesResult:
    """Every M1-M5 row on every profile."""
    cfg = plan.config()
    steps = cycle_steps(plan)
    return CyclesResult(run_cycles(cfg, plan.benchmark_rows(cfg), PROFILES, steps), steps)


@dataclass(frozen=True)
class CyclesSeedsResult:
    """The ``cycles_seeds`` job's result: ``rows[profile][seed name]`` (``m5/seed1``,
    :func:`~safeplatoon.evaluation.seeds.seed_name`)."""

    rows: Mapping[str, Mapping[str, CycleRow]]


def seed_methods(plan: Plan) -> tuple[str, ...]:
    """The :data:`SEED_ROWS` whose row runs that method's own shipped seeds: none with
    ``--retrain`` (the extra seeds are shipped files, seed 0 retrained), and none whose
    ``--cav-barrier`` variant runs another policy (``m5-braking``)."""
    if plan.retrain:
        return ()
    ids = plan.row_ids()
    return tuple(m for m in SEED_ROWS if (get_method(ids[m]).policy or ids[m]) == m)


def job_cycles_seeds(plan: Plan) -> CyclesSeedsResult | None:
    """Every shipped extra seed of the :func:`seed_methods` on every profile, one batched run
    (``None``: no seed to run)."""
    methods = seed_methods(plan)
    seeds = shipped_seeds() if methods else {}
    if not seeds:
        return None
    cfg = plan.config()
    ctrls = seed_controllers(cfg, seeds, methods, plan.row_ids())
    return CyclesSeedsResult(run_cycles(cfg, ctrls, PROFILES, cycle_steps(plan)))


def per_seed_evidence(rows: Mapping[str, Mapping[str, CycleRow]]) -> dict[int, CyclesEvidence]:
    """One :class:`CyclesEvidence` per extra seed, its rows keyed by method (``m5``), from rows
    keyed by seed name (``m5/seed1``)."""
    out: dict[int, dict[str, dict[str, CycleRow]]] = {}
    for p, rs in rows.items():
        for name, r in rs.items():
            m, seed = name.split("/")
            out.setdefault(int(seed.removeprefix("seed")), {}).setdefault(p, {})[m] = r
    return {k: CyclesEvidence(v) for k, v in sorted(out.items())}


def _collisions(m: str) -> Claim[CyclesEvidence]:
    return Claim(
        f"cycles_{m}_no_collision",
        f"{m.upper()} never collides on the head-velocity profiles and drive cycles.",
        NOT_IN_PAPER,
        lambda ev: {p: {"collision": r.collision, "first_collision_time": r.first_collision_time}
                    for p, r in ev.of(m).items()},
        lambda ev: not any(r.collision for r in ev.of(m).values()) if ev.of(m) else None,
        "no collision at or behind the first CAV on any profile",
    )


def _headway(m: str) -> Claim[CyclesEvidence]:
    return Claim(
        f"cycles_{m}_headway_below_{TH_LIMIT:g}",
        f"{m.upper()} keeps every CAV's time headway below the reward's {TH_LIMIT:g} s on the "
        "head-velocity profiles and drive cycles.",
        NOT_IN_PAPER,
        lambda ev: {p: {"th_max": r.th_max, "th_mean": r.th_mean} for p, r in ev.of(m).items()},
        lambda ev: all(r.th_max < TH_LIMIT for r in ev.of(m).values()) if ev.of(m) else None,
        f"largest CAV time headway s / v < {TH_LIMIT:g} s on every profile (states before any collision)",
    )


CLAIMS: tuple[Claim[CyclesEvidence], ...] = (
    _collisions("m5"),
    _collisions("m2"),
    _headway("m5"),
    _headway("m2"),
    Claim(
        "cycles_m5_h_nonnegative",
        "M5 keeps h = s - tau v >= 0 at and behind the first CAV on the head-velocity profiles and "
        "drive cycles.",
        NOT_IN_PAPER,
        lambda ev: {p: {"min_h": r.min_h, "relaxed_steps": r.relaxed_steps} for p, r in ev.of("m5").items()},
        lambda ev: all(r.min_h >= -H_TOL for r in ev.of("m5").values()) if ev.of("m5") else None,
        "min h >= -1e-9 m on every profile",
    ),
)


def cycles_key(claim: ClaimRecord) -> str:
    """The summary's key number: profiles with a collision, else the worst value over the profiles."""
    m = claim.id.split("_")[1].upper()
    rows = [v for v in claim.measured.values() if isinstance(v, Mapping)]
    if claim.id.endswith("no_collision"):
        return f"{m} collides on {sum(bool(r.get('collision')) for r in rows)} of {len(rows)} profiles"
    th = "headway" in claim.id
    path, label, worst, nd, unit = (("th_max", "largest CAV TH", max, fmt.SECONDS, "s") if th
                                    else ("min_h", "smallest h", min, fmt.METRES, "m"))
    vals = [float(x) for r in rows if isinstance(x := r.get(path), int | float)]
    return f"{m} {label} {fmt.num(worst(vals) if vals else None, nd)} {unit}"


class CyclesSection(Section):
    title = "Drive cycles"

    def jobs(self) -> list[Job[Plan]]:
        return [Job("cycles", job_cycles), Job("cycles_seeds", job_cycles_seeds)]

    def key_number(self, claim: ClaimRecord) -> str:
        return cycles_key(claim)

    def finish(self, ctx: Context) -> list[str]:
        res = ctx.result("cycles", CyclesResult)
        rows, steps = res.rows, res.steps
        ev = CyclesEvidence(rows)
        seeds = ctx.results.get("cycles_seeds")
        seed_rows_ = seeds.rows if isinstance(seeds, CyclesSeedsResult) else {}
        seed_ev = per_seed_evidence(seed_rows_)
        for c in CLAIMS:
            if not c.applies(ev):
                continue
            rec = ClaimRecord.of(c.check(ev), "cycles")
            more = [(k, c.check(e)) for k, e in seed_ev.items() if c.applies(e)]
            if more:
                rec = replace(rec, per_seed=(SeedVerdict(0, rec.measured, rec.reproduced),
                                             *(SeedVerdict(k, r.measured, r.reproduced) for k, r in more)))
            ctx.claims.append(rec)
        write_json(
            ctx.out_dir / "cycles.json",
            {
                "steps": steps,
                "dt": ctx.cfg.platoon.dt,
                "profiles": {p: dict(SCENARIO_DEFAULTS[p]) for p in PROFILES},
                "rows": {p: {m: r.to_json() for m, r in rs.items()} for p, rs in rows.items()},
                "seed_rows": {p: {n: r.to_json() for n, r in rs.items()} for p, rs in seed_rows_.items()},
                "seconds": ctx.seconds.get("cycles"),
            },
        )
        return self.render(ctx, rows, steps) + self.render_seeds(rows, seed_rows_)

    def render(self, ctx: Context, rows: Mapping[str, Mapping[str, CycleRow]], steps: int) -> list[str]:
        pc = ctx.cfg.platoon
        d = SCENARIO_DEFAULTS
        sg = d["stop-and-go"]
        u, h = CYCLES["urban"], CYCLES["highway"]
        L = [
            fmt.heading(self.title),
            "Not in the paper. The head tracks a piecewise-linear velocity table at a bounded "
            "acceleration (`platoon/scenarios.py`), from the equilibrium v* = "
            f"{pc.v_star:g} m/s: **cruise-up / cruise-down** ramps at {d['cruise-up']['magnitude']:g} m/s^2 "
            f"to v* +/- {d['cruise-up']['speed']:g} m/s from t = {d['cruise-up']['start']:g} s; "
            f"**stop-and-go** slows at {sg['magnitude']:g} m/s^2 to {sg['speed']:g} m/s, "
            f"holds it {sg['duration']:g} s and returns to v*; **urban** and **highway** are the "
            f"{u.label} and {h.label} tables of the NEDC (UNECE Regulation 83) from their "
            f"{u.v_ref * 3.6:g} and {h.v_ref * 3.6:g} km/h cruises (t = {u.t_c0:g} s and {h.t_c0:g} s), the "
            f"speed mapped affinely so that cruise is v* and a standstill {d['urban']['speed']:g} m/s. "
            f"Every profile {steps} steps of {pc.dt:g} s, one batched run of the M1-M5 rows. Fuel: the "
            "instantaneous model of Bowyer, Akcelik & Biggs (1985) with DeeP-LCC's coefficients, mean "
            "rate per vehicle behind the head (`loop/metrics.py`). Time headway, spacing, AAVE and fuel "
            "are over the states before a run's first collision.\n",
        ]
        head = ["profile", "method", "collision (s)", "relaxed steps", "CAV TH mean / max (s)",
                "CAV spacing min / max (m)", "min h (m)", "AAVE (m/s)", "fuel (mL/s)"]
        body: list[Sequence[str]] = []
        for p, rs in rows.items():
            for m, r in rs.items():
                body.append([
                    p, m.upper(),
                    "no" if not r.collision else f"at {fmt.num(r.first_collision_time, 1)}",
                    fmt.num(r.relaxed_steps),
                    f"{fmt.num(r.th_mean, fmt.SECONDS)} / {fmt.num(r.th_max, fmt.SECONDS)}",
                    f"{fmt.num(r.cav_min_spacing, 1)} / {fmt.num(r.cav_max_spacing, 1)}",
                    fmt.num(r.min_h, fmt.METRES),
                    fmt.num(r.aave, 3),
                    fmt.num(r.fuel_rate, 3),
                ])
        L += fmt.table(head, body)
        return [*L, ""]

    def render_seeds(self, rows: Mapping[str, Mapping[str, CycleRow]],
                     seed_rows_: Mapping[str, Mapping[str, CycleRow]]) -> list[str]:
        """Per profile and seeded row: collisions and the largest CAV time headway over the seeds."""
        if not seed_rows_:
            return []
        head = ["profile", "method", "seeds colliding", "largest CAV TH per seed (s)"]
        body: list[Sequence[str]] = []
        for p, rs in rows.items():
            for m in SEED_ROWS:
                if m not in rs:
                    continue
                per = [rs[m], *(r for n, r in seed_rows_.get(p, {}).items() if n.split("/")[0] == m)]
                body.append([p, m.upper(), f"{sum(r.collision for r in per)} of {len(per)}",
                             ", ".join(fmt.num(r.th_max, fmt.SECONDS) for r in per)])
        return [
            "Every shipped seed of the rows the claims read (seed 0 first; the claims' `holds_in`):\n",
            *fmt.table(head, body),
            "",
        ]
