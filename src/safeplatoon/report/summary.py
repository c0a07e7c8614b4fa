"""The report's first screen: every claim in words with its verdict, the seeds it holds in where
it was checked on several, and its key number with its interval (:meth:`Section.key_number`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from . import fmt
from .section import ClaimRecord, Section


def verdict(c: ClaimRecord) -> str:
    """``holds``, ``does not hold`` or ``not evaluated`` (the seed-0 verdict)."""
    if not c.evaluated:
        return "not evaluated"
    return "**holds**" if c.reproduced else "does not hold"


def seeds(c: ClaimRecord) -> str:
    """``k/n`` where the claim was checked on more than one seed, else ``-``."""
    k, n = c.holds_in
    return f"{k}/{n}" if n > 1 else "-"


def summary(claims: Sequence[ClaimRecord], sections: Mapping[str, Section]) -> list[str]:
    """The summary's lines: a count and one row per claim, in ``claims.json`` order."""
    held = sum(c.reproduced for c in claims)
    rows = [[c.claim, verdict(c), seeds(c), sections[c.section].key_number(c) or "-"] for c in claims]
    return [
        fmt.heading("Summary"),
        f"{held} of {len(claims)} claims hold (seed 0). Seeds: the seeds a claim holds in, of those it "
        "was checked on (`-`: one seed only). Key number: seed 0, with its interval (Wilson 95 % for "
        "rates; for claims checked on several seeds, mean and 95 % Student-t interval over them). "
        "The raw values of every claim are in `claims.json`; metrics of a run that collided (time "
        "headway, AAVE) are means up to its collision.\n",
        *fmt.table(["claim", "verdict", "seeds", "key number"], rows),
        "",
    ]
