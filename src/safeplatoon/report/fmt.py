"""Every number and every piece of markdown of the report: one module, so that a value reads the
same in every section and no raw record reaches ``report.md`` (raw values live in the JSON files).

Precision (digits after the point) is the caller's choice, stated where the quantity is: the
defaults below are the precision that matters for each kind of quantity in this report.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from pathlib import Path

# [ours] digits after the point of each kind of quantity in report.md
SECONDS = 2  # time headways (s): the paper's Table I has two
METRES = 2  # spacings, h (m)
RATE = 3  # fractions of episodes (1000 episodes: a Wilson half-width of about 0.02-0.03)
AREA = 1  # region areas (m/s^2 x s)
RATIO = 2  # region ratios
RETURN = 3  # episode returns
COVERAGE = 4  # coverage of the conformal bound (target 0.99)


def num(x: float | int | bool | None, nd: int = 2) -> str:
    """``x`` to ``nd`` digits after the point; integers as they are; ``yes``/``no`` for booleans;
    ``n/a`` for ``None`` and NaN; ``inf``/``-inf`` spelt out. ``-0.00`` reads ``0.00``."""
    if x is None:
        return "n/a"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int):
        return str(x)
    if math.isnan(x):
        return "n/a"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    out = f"{x:.{nd}f}"
    return out[1:] if out.startswith("-") and float(out) == 0 else out


def signed(x: float | None, nd: int = 3) -> str:
    """``x`` with its sign (``+0.012``)."""
    if x is None or math.isnan(x):
        return "n/a"
    out = f"{x:+.{nd}f}"
    return "+" + out[1:] if out.startswith("-") and float(out) == 0 else out


def sig(x: float | None, digits: int = 2) -> str:
    """``x`` to ``digits`` significant digits (p-values, thresholds: ``4e-06``, ``0.0015``)."""
    if x is None or math.isnan(x):
        return "n/a"
    return f"{x:.{digits}g}"


def interval(lo: float | None, hi: float | None, nd: int = 2) -> str:
    """``[lo, hi]``."""
    return f"[{num(lo, nd)}, {num(hi, nd)}]"


def estimate(value: float | None, ci: Sequence[float] | None, nd: int = 2) -> str:
    """``value [lo, hi]`` (``value`` alone without an interval)."""
    return num(value, nd) if ci is None else f"{num(value, nd)} {interval(ci[0], ci[1], nd)}"


def with_ci(x: tuple[float, tuple[float, float]], nd: int = RATE) -> str:
    """A value with its interval, ``(value, (lo, hi))``, as :func:`estimate` writes it."""
    return estimate(x[0], x[1], nd)


def yes_no(x: bool) -> str:
    return "yes" if x else "no"


def table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> list[str]:
    """A markdown table, one line per row (every cell already formatted)."""
    out = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
    for r in rows:
        if len(r) != len(header):
            raise ValueError(f"row of {len(r)} cells under a header of {len(header)}")
        out.append("| " + " | ".join(r) + " |")
    return out


def image(path: Path | None, alt: str, root: Path) -> str:
    """A figure embedded relative to ``root`` (the report's folder), or a note that it is missing."""
    return (
        f"![{alt}]({path.relative_to(root).as_posix()})\n"
        if path is not None
        else f"*{alt}: not available*\n"
    )


def heading(text: str, level: int = 2) -> str:
    return f"{'#' * level} {text}\n"
