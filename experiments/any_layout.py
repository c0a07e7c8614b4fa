"""Zero-shot evaluation of an any-layout policy (``m2-any``) against a specialist and M1.

Nothing is trained here (train first: ``safeplatoon train --method m2-any`` and, for the
specialist, ``safeplatoon train --method m2`` at the same ``--episodes``). On every layout of
``--layouts`` (``n7x2``: the 21 placements of 2 CAVs in the 7-vehicle platoon, ``n7x1`` / ``n7x3``
the 7 / 35 of 1 / 3 CAVs; ``n20``: 20
vehicles at 20 % penetration, CAVs at 3, 8, 13, 18; ``n100``: 100 vehicles, CAVs at 3, 8, ..,
98) it runs the unseen training-disturbance
episodes (:func:`safeplatoon.evaluation.robustness.unseen_training_many`: seeds 1001.. x 10
environments, ``--seeds`` of them, deterministic mean) of the any-layout policy and of M1 (CAVs
driving the HDV model), and on the specialist's own layout (platoon.cavs of its checkpoint) the
specialist too. Prints one JSON row per (layout, controller): mean return, mean CAV time
headway, collided episodes.

    PYTHONPATH=src OMP_NUM_THREADS=1 python experiments/any_layout.py --any runs/m2-any/policy.pt \\
        --specialist runs/m2/policy.pt --seeds 3 --json any_layout.json
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from typing import Any

import torch

from safeplatoon.config import build_config
from safeplatoon.evaluation.controllers import check_checkpoint, make_controller
from safeplatoon.evaluation.robustness import UNSEEN_SEEDS, summarise, unseen_training_many
from safeplatoon.methods import M1, get_method

N20_CAVS = [3, 8, 13, 18]  # 20 % of 20, evenly spread, the first behind two HDVs [ours]
N100_CAVS = list(range(3, 101, 5))  # 20 % of 100, the same pattern


def layouts(names: list[str]) -> list[tuple[int, list[int]]]:
    out: list[tuple[int, list[int]]] = []
    for name in names:
        if name in ("n7x1", "n7x2", "n7x3"):
            out += [(7, list(c)) for c in itertools.combinations(range(1, 8), int(name[-1]))]
        elif name == "n20":
            out.append((20, N20_CAVS))
        elif name == "n100":
            out.append((100, N100_CAVS))
        else:
            raise SystemExit(f"--layouts: got {name!r}; allowed: n7x1, n7x2, n7x3, n20, n100")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--any", required=True, help="policy.pt of an m2-any run")
    ap.add_argument("--specialist", help="policy.pt of an m2 run (evaluated on its own layout)")
    ap.add_argument("--seeds", type=int, default=3, help="unseen seeds (x 10 environments)")
    ap.add_argument("--layouts", default="n7x2,n20")
    ap.add_argument("--json", help="write the rows here")
    a = ap.parse_args(argv)
    any_ck = check_checkpoint(a.any)
    spec_ck = check_checkpoint(a.specialist) if a.specialist else None
    spec_cavs = spec_ck["config"]["platoon"]["cavs"] if spec_ck else None
    seeds = UNSEEN_SEEDS[: a.seeds]
    rows: list[dict[str, Any]] = []
    torch.set_num_threads(1)
    for n, cavs in layouts(a.layouts.split(",")):
        cfg = build_config({"platoon": {"n": n, "cavs": cavs}})
        ctrls = {"m2-any": make_controller(get_method("m2-any"), cfg, any_ck), "m1": make_controller(M1, cfg)}
        if spec_ck is not None and n == 7 and cavs == spec_cavs:
            ctrls["specialist"] = make_controller(get_method("m2"), cfg, spec_ck)
        t0 = time.process_time()
        res = unseen_training_many(cfg, ctrls, seeds)
        for name, m in res.items():
            row = {"n": n, "cavs": cavs, "controller": name, **summarise(m)}
            rows.append(row)
            print(json.dumps(row), flush=True)
        print(f"# layout {n} {cavs}: {time.process_time() - t0:.1f} s CPU", file=sys.stderr, flush=True)
    if a.json:
        with open(a.json, "w", encoding="utf-8") as fh:
            json.dump(rows, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
