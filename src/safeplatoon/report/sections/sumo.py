"""Section "Under SUMO drivers": the case studies and randomized episodes with the HDVs driven by
SUMO, one job per driver setting (:mod:`safeplatoon.evaluation.sumo_drivers`); the paper's
case-study claims re-checked there and the safety layer's effect
(:data:`~safeplatoon.evaluation.claims.SUMO_CLAIMS`); ``sumo.json``. Skipped, with a note and
without its claims, where libsumo is not installed."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass

from ...config import build_config
from ...evaluation.case_studies import CaseMetrics
from ...evaluation.claims import SUMO_CLAIMS, DriverEvidence, Evidence
from ...evaluation.sumo_drivers import (
    QUICK_EVAL,
    SETTINGS,
    SumoEvalConfig,
    sumo_setting_or_none,
)
from .. import fmt
from ..files import JSON, JSONObject, value_ci, write_json
from ..plan import Plan
from ..runner import Job
from ..section import ClaimRecord, Context, Section, key
from .paper import PaperResult, paper_key

# the section's text where libsumo is missing (its claims are then left out)
NO_SUMO_NOTE = ("*Skipped: libsumo is not installed (`pip install 'safeplatoon[sumo]'`); the SUMO claims are "
                "not in claims.json.*")


@dataclass(frozen=True)
class Rates:
    """Randomized episodes of one controller: collision and violation rates with Wilson intervals."""

    episodes: int
    collision: tuple[float, tuple[float, float]]
    violation: tuple[float, tuple[float, float]]

    @classmethod
    def of(cls, r: Mapping[str, JSON]) -> Rates:
        rates = (value_ci(r, f"{k}_rate", f"{k}_ci") for k in ("collision", "violation"))
        return cls(int(r["episodes"]), *rates)  # type: ignore[arg-type]


@dataclass(frozen=True)
class SumoSetting:
    """One driver setting of :func:`~safeplatoon.evaluation.sumo_drivers.sumo_setting`, converted
    from its dict: the predictor, the case metrics (``None`` for ``native-fvd``) and the rates
    (``randomized``: the records as ``sumo.json`` and the claims read them)."""

    predictor: str
    case1: Mapping[str, CaseMetrics] | None
    case2: Mapping[str, CaseMetrics] | None
    rates: Mapping[str, Rates]
    randomized: Mapping[str, JSONObject]

    @classmethod
    def of(cls, d: Mapping[str, JSON]) -> SumoSetting:
        """From the dict of :func:`~safeplatoon.evaluation.sumo_drivers.sumo_setting`."""
        randomized: JSONObject = d["randomized"]  # type: ignore[assignment]
        return cls(
            str(d["predictor"]), d.get("case1"), d.get("case2"),  # type: ignore[arg-type]
            {m: Rates.of(r) for m, r in randomized.items()},  # type: ignore[arg-type]
            randomized,
        )

    def to_json(self) -> JSONObject:
        cases = {
            k: {m: v.to_json() for m, v in c.items()}
            for k, c in (("case1", self.case1), ("case2", self.case2))
            if c is not None
        }
        return {"predictor": self.predictor, **cases, "randomized": self.randomized}


def _eval_config(plan: Plan) -> SumoEvalConfig:
    """In a job the SUMO batches run in the job's own process (``workers = 1``): the jobs already
    share the cores."""
    return QUICK_EVAL if plan.quick else SumoEvalConfig(workers=1)


def job_sumo(plan: Plan, setting: str) -> SumoSetting | None:
    """One driver setting (``None`` without libsumo)."""
    d = sumo_setting_or_none(build_config(), _eval_config(plan), setting)
    return None if d is None else SumoSetting.of(d)


def _cell(m: CaseMetrics | None) -> str:
    return (
        "-" if m is None else f"{'collides' if m.collision else 'safe'}, min h {fmt.num(m.min_h, fmt.METRES)}"
    )


class SumoSection(Section):
    title = "Under SUMO drivers"

    def jobs(self) -> list[Job[Plan]]:
        return [Job(f"sumo:{s}", job_sumo, (s,)) for s in SETTINGS]

    def key_number(self, claim: ClaimRecord) -> str:
        if claim.id.endswith("_randomized_m5_fewer_collisions"):
            return (
                key("collisions M5", "m5.collision_rate", nd=fmt.RATE, ci="m5.collision_ci")(claim)
                + " vs "
                + key("M2", "m2.collision_rate", nd=fmt.RATE, ci="m2.collision_ci")(claim)
            )
        return paper_key(claim, claim.id.split("_", 2)[-1])

    def settings(self, ctx: Context) -> dict[str, SumoSetting] | None:
        got = {s: ctx.results[f"sumo:{s}"] for s in SETTINGS}
        if any(v is None for v in got.values()):
            return None
        return {s: ctx.result(f"sumo:{s}", SumoSetting) for s in SETTINGS}

    def finish(self, ctx: Context) -> list[str]:
        st = self.settings(ctx)
        if st is None:
            return [fmt.heading(self.title), NO_SUMO_NOTE, ""]
        ev_cfg = _eval_config(ctx.plan)
        seconds = sum(ctx.seconds[f"sumo:{s}"] for s in SETTINGS)
        write_json(
            ctx.out_dir / "sumo.json",
            {
                "config": asdict(ev_cfg),
                "seconds": round(seconds, 2),
                **{s: d.to_json() for s, d in st.items()},
            },
        )
        drivers = {
            s: DriverEvidence(d.case1, d.case2, d.randomized)
            for s, d in st.items()
            if d.case1 is not None and d.case2 is not None
        }
        ev = Evidence({}, {}, {}, {}, sumo=drivers)
        ctx.claims += [ClaimRecord.of(c.check(ev), "sumo") for c in SUMO_CLAIMS if c.applies(ev)]
        return self.render(ctx, st, ev_cfg, seconds)

    def render(
        self, ctx: Context, st: Mapping[str, SumoSetting], ev: SumoEvalConfig, seconds: float
    ) -> list[str]:
        paper = ctx.result("paper", PaperResult)
        case_sets = [s for s in ("sumo-idm", "sumo-krauss", "native-idm") if st[s].case1 is not None]
        L = [
            fmt.heading(self.title),
            "HDVs driven by Eclipse SUMO (libsumo) with its IDM, and with Krauss at its default driver "
            "imperfection sigma = 0.5 (seeded per episode); CAVs and the head commanded by safeplatoon each "
            f"step. {ev.steps} steps of 0.1 s; M3-M5 predict with the predictor calibrated on the drivers "
            "they meet (sumo-idm.pt, sumo-krauss.pt; FVD: default.pt); the policies are the shipped ones "
            "(trained on FVD drivers). native-idm: the same IDM drivers in the native simulator "
            f"(semi-implicit, as SUMO). native-fvd case studies: the ones above ({ctx.plan.steps} steps). "
            f"Wall time {seconds:.0f} s.\n",
        ]
        rows = []
        for label, key_, nat in (("1", "case1", paper.case1), ("2", "case2", paper.case2)):
            cases = {s: getattr(st[s], key_) for s in case_sets}
            for m in cases[case_sets[0]] if case_sets else []:
                rows.append(
                    [label, m.upper(), _cell(nat.get(m)), *(_cell(cases[s].get(m)) for s in case_sets)]
                )
        L += fmt.table(["scenario", "method", "native FVD", *case_sets], rows)
        rand = [s for s in SETTINGS if s in st]
        L += [
            "",
            f"Randomized episodes: {ev.episodes} of scenario 1 and {ev.episodes} of scenario 2 per method "
            "and "
            f"setting (magnitude and duration uniform over the region ranges, seed {ev.seed}, the same draws "
            "everywhere); rate [Wilson 95 % interval] of collisions / of h < 0 at or behind the first CAV.\n",
        ]
        L += fmt.table(
            ["method", *(f"{s} {what}" for s in rand for what in ("collisions", "h < 0"))],
            (
                [
                    m.upper(),
                    *(
                        c
                        for s in rand
                        for c in (fmt.with_ci(st[s].rates[m].collision, 2),
                                  fmt.with_ci(st[s].rates[m].violation, 2))
                    ),
                ]
                for m in st[rand[0]].rates
            ),
        )
        return [*L, ""]
