"""The report's files: JSON values (the raw numbers live here, never in ``report.md``) and CSV
tables, each written atomically into the staging folder (:mod:`safeplatoon.runtime.io`)."""

from __future__ import annotations

import csv
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import TypeAlias

from ..runtime.io import atomic_open, write_json

# a value of a JSON file as the sections hand it over (``write_json`` cleans tuples and NaN)
JSON: TypeAlias = "bool | int | float | str | Sequence[JSON] | Mapping[str, JSON] | None"
JSONObject: TypeAlias = "Mapping[str, JSON]"

__all__ = ["JSON", "JSONObject", "write_csv", "write_json"]


def write_csv(path: Path, header: Sequence[str], rows: Iterable[Sequence[object]]) -> None:
    """A CSV table (every cell already formatted as it is to be read)."""
    with atomic_open(path) as fh:
        w = csv.writer(fh)
        w.writerow(header)
        for r in rows:
            w.writerow(r)


def value_ci(r: Mapping[str, JSON], value_key: str, ci_key: str) -> tuple[float, tuple[float, float]]:
    """``(value, (lo, hi))`` from a JSON record's ``value_key`` and its ``[lo, hi]`` ``ci_key``."""
    lo, hi = r[ci_key]  # type: ignore[misc]
    return float(r[value_key]), (float(lo), float(hi))  # type: ignore[arg-type]
