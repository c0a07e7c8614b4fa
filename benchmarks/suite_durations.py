"""Where the test suite's time goes: per-file and per-test seconds from pytest's JUnit XML.

    .venv/bin/python -m pytest -q -n auto --dist loadgroup --junitxml=junit.xml
    .venv/bin/python benchmarks/suite_durations.py junit.xml [--top 30]

Prints the sum of the tests' seconds, the files by their share of it, and the slowest tests. On a
busy machine the seconds are inflated; their ranking is what to read.
"""

from __future__ import annotations

import argparse
import xml.etree.ElementTree as ET
from collections import defaultdict


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("junit", help="pytest --junitxml file")
    ap.add_argument("--top", type=int, default=30, help="how many files and tests to list")
    a = ap.parse_args()
    files: dict[str, float] = defaultdict(float)
    tests = []
    for tc in ET.parse(a.junit).getroot().iter("testcase"):
        f = tc.get("classname", "").replace(".", "/") + ".py"
        d = float(tc.get("time", 0.0))
        files[f] += d
        tests.append((d, f"{f.rsplit('/', 1)[-1]}::{tc.get('name')}"))
    total = sum(files.values()) or 1.0
    print(f"{total:.0f} s in {len(tests)} tests")
    for f, d in sorted(files.items(), key=lambda x: -x[1])[: a.top]:
        print(f"{d:8.1f} s {100 * d / total:5.1f} %  {f}")
    print("slowest tests")
    for d, name in sorted(tests, reverse=True)[: a.top]:
        print(f"{d:8.1f} s  {name}")


if __name__ == "__main__":
    main()
