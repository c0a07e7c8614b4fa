"""Section "Drive cycles": the M1-M5 rows on every head-velocity profile (cruise-speed steps up and
down, a stop-and-go, the normalised ECE-15 urban and EUDC highway cycles;
:mod:`safeplatoon.evaluation.cycles`), one batched run of :func:`~safeplatoon.evaluation.cycles.run_cycles`.
Its claims are the expectations of a controller deployed beyond the paper's one cruise speed,
declared over :class:`CyclesEvidence` and checked, not assumed (``paper``: not in the paper); its
numbers go to ``cycles.json``."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from ...config import PROFILES, SCENARIO_DEFAULTS, RewardConfig
from ...evaluation.claims import H_TOL, Claim
from ...evaluation.cycles import CycleRow, run_cycles
from ...platoon.scenarios import CYCLES
from .. import fmt
from ..files import write_json
from ..plan import Plan
from ..runner import Job
from ..section import ClaimRecord, Context, Section

NOT_IN_PAPER = "not in the paper (our expectation)"
# [ours] steps of each profile in the full report: 130 s covers both cruise steps and the
# stop-and-go (their tables end by 40 s), the urban cycle's first 130 s (two of its standstills,
# at 5 m/s, and the climbs after them) and the highway cycle's climbs to 120 km/h and its
# deceleration to the final standstill (at 129 s); sized so the section's one batched run stays
# near 4 CPU-s on the idle 2-core machine. --quick: the plan's 300 steps.
CYCLE_STEPS = 1300
# the reward's efficiency threshold (paper Sec. III-A: r_eff = -1 when TH >= 2.5 s)
TH_LIMIT = RewardConfig().th_threshold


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
        return [Job("cycles", job_cycles)]

    def key_number(self, claim: ClaimRecord) -> str:
        return cycles_key(claim)

    def finish(self, ctx: Context) -> list[str]:
        res = ctx.result("cycles", CyclesResult)
        rows, steps = res.rows, res.steps
        ev = CyclesEvidence(rows)
        ctx.claims += [ClaimRecord.of(c.check(ev), "cycles") for c in CLAIMS if c.applies(ev)]
        write_json(
            ctx.out_dir / "cycles.json",
            {
                "steps": steps,
                "dt": ctx.cfg.platoon.dt,
                "profiles": {p: dict(SCENARIO_DEFAULTS[p]) for p in PROFILES},
                "rows": {p: {m: r.to_json() for m, r in rs.items()} for p, rs in rows.items()},
                "seconds": ctx.seconds.get("cycles"),
            },
        )
        return self.render(ctx, rows, steps)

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
