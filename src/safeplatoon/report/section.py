"""The shape of every report section (:class:`Section`) and what the sections share while
``reproduce`` assembles them (:class:`Context`), with the typed claim record (:class:`ClaimRecord`)
and the summary's key numbers (:func:`key`).

A section declares its jobs (module-level functions of the :class:`~.plan.Plan` returning typed
results), and :meth:`Section.finish` turns their results into its claims, its files and its part
of ``report.md``. :mod:`.reproduction` runs every section's jobs together, then finishes the
sections in order over one :class:`Context`.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

from ..config import Config
from ..evaluation.claims import ClaimResult
from ..evaluation.sweep import t_interval
from . import fmt
from .files import JSON, JSONObject
from .plan import Plan
from .runner import Job

T = TypeVar("T")


@dataclass(frozen=True)
class SeedVerdict:
    """A claim checked on one seed's evidence."""

    seed: int
    measured: JSONObject
    reproduced: bool


@dataclass(frozen=True)
class ClaimRecord:
    """A checked claim as ``claims.json`` holds it (:meth:`to_json`): its words (``claim``), the
    paper's value, the measured numbers (seed 0), the test and its verdict, and ``per_seed`` once
    the seeds section has checked it on every seed (seed 0 first). ``section``: the report section
    it belongs to (not written)."""

    id: str
    claim: str
    paper: JSON
    measured: JSONObject
    test: str
    reproduced: bool
    evaluated: bool
    section: str
    per_seed: tuple[SeedVerdict, ...] = ()

    @classmethod
    def of(cls, res: ClaimResult, section: str) -> ClaimRecord:
        return cls(
            res.id, res.claim, res.paper, res.measured, res.test, res.reproduced, res.evaluated, section
        )

    @property
    def holds_in(self) -> tuple[int, int]:
        """``(k, n)``: the seeds the claim holds in, of those it was checked on."""
        rows = self.per_seed or (SeedVerdict(0, self.measured, self.reproduced),)
        return sum(r.reproduced for r in rows), len(rows)

    def to_json(self) -> JSONObject:
        out: dict[str, JSON] = {
            "id": self.id,
            "claim": self.claim,
            "paper": self.paper,
            "measured": self.measured,
            "test": self.test,
            "reproduced": self.reproduced,
            "evaluated": self.evaluated,
        }
        if self.per_seed:
            k, n = self.holds_in
            out |= {
                "per_seed": [
                    {"seed": r.seed, "measured": r.measured, "reproduced": r.reproduced}
                    for r in self.per_seed
                ],
                "holds_in": [k, n],
                "verdict": f"holds in {k} of {n} seeds",
            }
        return out

    def with_seeds(self, rec: Mapping[str, JSON]) -> ClaimRecord:
        """This claim with the ``per_seed`` rows of its ``claims.json`` record ``rec``
        (:func:`safeplatoon.evaluation.seeds.across_seeds`)."""
        rows = rec["per_seed"]
        assert isinstance(rows, list)
        per = tuple(
            SeedVerdict(int(r["seed"]), r["measured"], bool(r["reproduced"]))  # type: ignore[index,arg-type]
            for r in rows
        )
        return ClaimRecord(
            self.id,
            self.claim,
            self.paper,
            self.measured,
            self.test,
            self.reproduced,
            self.evaluated,
            self.section,
            per,
        )


@dataclass
class Context:
    """What the sections share while they are finished in order: the plan and config, every job's
    typed result and seconds, the output folder, the claims so far, and the shared files'
    contributions (``regions.json``: ``regions[scenario][controller]``; ``cases.json``: ``cases``);
    ``timings`` (seconds of each job and part) and the retraining ``log``."""

    plan: Plan
    cfg: Config
    results: Mapping[str, object]
    seconds: Mapping[str, float]
    out_dir: Path
    retrain: bool
    log: Sequence[str] = ()
    claims: list[ClaimRecord] = field(default_factory=list)
    regions: dict[str, dict[str, JSONObject]] = field(default_factory=dict)
    cases: dict[str, JSON] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)

    def result(self, name: str, kind: type[T]) -> T:
        """Job ``name``'s result, checked to be a ``kind``."""
        r = self.results[name]
        if not isinstance(r, kind):
            raise TypeError(f"job {name!r} returned {type(r).__name__}, not {kind.__name__}")
        return r

    def image(self, path: Path | None, alt: str) -> str:
        return fmt.image(path, alt, self.out_dir)


class Section(ABC):
    """One section of the report: :attr:`title` (its heading), :meth:`jobs` (what it runs),
    :meth:`finish` (from the jobs' results in ``ctx``: its claims appended to ``ctx.claims``, its
    files written, its contributions to the shared files; returns its markdown lines) and
    :meth:`key_number` (the summary's key number of each of its claims)."""

    title: str = ""

    @abstractmethod
    def jobs(self) -> list[Job[Plan]]: ...

    @abstractmethod
    def finish(self, ctx: Context) -> list[str]: ...

    def key_number(self, claim: ClaimRecord) -> str:
        return ""


# ---- the summary's key numbers, declared per claim -------------------------------------------------

Key = Callable[[ClaimRecord], str]


def _get(measured: Mapping[str, JSON], path: str) -> JSON:
    x: JSON = measured
    for p in path.split("."):
        if not isinstance(x, Mapping) or p not in x:
            return None
        x = x[p]
    return x


def _number(x: JSON) -> float | None:
    if isinstance(x, bool) or not isinstance(x, int | float):
        return None
    return float(x)


def key(
    label: str, *paths: str, nd: int | tuple[int, ...] = 2, unit: str = "", ci: str | None = None,
    sep: str = " vs ",
) -> Key:
    """A key number: ``label`` then the measured values at ``paths`` (dotted, into ``measured``)
    joined by ``sep``, to ``nd`` digits (one for all, or one per path), ``unit`` after them. The
    first value's interval: the one measured at ``ci`` (e.g. a Wilson interval), else, where the
    claim was checked on several seeds, the mean and 95 % Student-t interval of that value over the
    seeds."""
    digits = nd if isinstance(nd, tuple) else (nd,) * len(paths)
    if len(digits) != len(paths):
        raise ValueError(f"{len(digits)} precisions for {len(paths)} values")

    def show(c: ClaimRecord) -> str:
        vals = [_get(c.measured, p) for p in paths]
        text = sep.join(fmt.num(v, d) if isinstance(v, bool | int | float) or v is None else str(v)
                        for v, d in zip(vals, digits, strict=True))
        extra = ""
        if ci is not None:
            lo_hi = _get(c.measured, ci)
            if isinstance(lo_hi, list) and len(lo_hi) == 2:
                extra = " " + fmt.interval(_number(lo_hi[0]), _number(lo_hi[1]), digits[0])
        elif len(c.per_seed) > 1:
            per = [_number(_get(r.measured, paths[0])) for r in c.per_seed]
            if all(p is not None and math.isfinite(p) for p in per):
                mean, lo, hi = t_interval([p for p in per if p is not None])
                extra = f"; over {len(per)} seeds {fmt.estimate(mean, (lo, hi), digits[0])}"
        return f"{label} {text}{(' ' + unit) if unit else ''}{extra}"

    return show


def converged_key(c: ClaimRecord) -> str:
    """Training claims: how many of the logs converged."""
    logs = [v for v in c.measured.values() if isinstance(v, Mapping)]
    k = sum(bool(v.get("converged")) for v in logs)
    return f"{k} of {len(logs)} runs converged"
