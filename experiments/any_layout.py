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
headway, collided episodes, relaxed steps (the layer's QP relaxed for some CAV) and, for a
controller whose layer applies a conformal bound (``m5-any``, ``m5``), the coverage of that bound
on these episodes (``R <= C`` per scored step and CAV, :class:`~safeplatoon.conformal.coverage.
CoverageProbe`).

``--method m3-any|m4-any|m5-any`` evaluates a layered any-layout policy instead (``--predictor``:
its type-shared predictor file, ``mappo.predictor_file``), ``--specialist-method`` the
specialist's method (default ``m2``; ``m5`` runs behind the shipped predictor). ``--controllers``
picks which of ``any``, ``m1``, ``specialist`` run (the baselines do not depend on the
any-layout policy, so they can run while it trains).

    PYTHONPATH=src OMP_NUM_THREADS=1 python experiments/any_layout.py --any runs/m2-any/policy.pt \\
        --specialist runs/m2/policy.pt --seeds 3 --json any_layout.json
    PYTHONPATH=src python experiments/any_layout.py --method m5-any --any runs/m5-any/policy.pt \\
        --predictor runs/cal/predictor.pt --specialist src/safeplatoon/data/policies/m5.pt \\
        --specialist-method m5 --layouts n7x2,n7x1,n7x3,n20,n100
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
from safeplatoon.conformal.coverage import CoverageProbe, conformal_predictor_of
from safeplatoon.evaluation.controllers import check_checkpoint, make_controller
from safeplatoon.evaluation.experiment import run_experiment
from safeplatoon.evaluation.robustness import UNSEEN_SEEDS, _episode_metrics, summarise, unseen_episodes
from safeplatoon.loop.controllers import Controller
from safeplatoon.loop.view import Layout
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


def evaluate(cfg: Any, ctrls: dict[str, Controller], seeds: list[int]) -> dict[str, dict[str, Any]]:
    """Every controller on the unseen training-disturbance episodes of ``seeds`` (one batched run
    per seed, the same episodes for each): summarised metrics, relaxed steps, and the coverage of
    a conformal layer's own bound on these episodes."""

    def probe(ctrl: Controller, layout: Layout) -> CoverageProbe | None:
        pred = conformal_predictor_of(ctrl)
        return None if pred is None else CoverageProbe(ctrl, pred, layout)

    parts: dict[str, list[dict[str, Any]]] = {n: [] for n in ctrls}
    extra: dict[str, dict[str, int]] = {n: {"relaxed_steps": 0, "covered": 0, "scored": 0} for n in ctrls}
    for s in seeds:
        for n, r in run_experiment(cfg, ctrls, unseen_episodes(cfg, s, tiled=True), probe).items():
            parts[n].append(_episode_metrics(cfg, r))
            extra[n]["relaxed_steps"] += int(r.stat("relaxed_steps").sum())
            if isinstance(r.probe, CoverageProbe):
                extra[n]["covered"] += int(r.probe.covered.sum())
                extra[n]["scored"] += int(r.probe.scored.sum())
    out = {}
    for n, p in parts.items():
        m = {k: torch.cat([x[k] for x in p]) for k in p[0]}
        e = extra[n]
        cov = e["covered"] / e["scored"] if e["scored"] else None
        out[n] = {**summarise(m), "relaxed_steps": e["relaxed_steps"], "coverage": cov, "scored": e["scored"]}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--any", help="policy.pt of an any-layout run (--method)")
    ap.add_argument("--method", default="m2-any", choices=["m2-any", "m3-any", "m4-any", "m5-any"])
    ap.add_argument("--predictor", help="type-shared predictor of a layered --method (mappo.predictor_file)")
    ap.add_argument("--specialist", help="policy.pt of a specialist run (evaluated on its own layout)")
    ap.add_argument("--specialist-method", default="m2", help="the specialist's method (default m2)")
    ap.add_argument("--controllers", default="any,m1,specialist", help="which of any, m1, specialist run")
    ap.add_argument("--seeds", type=int, default=3, help="unseen seeds (x 10 environments)")
    ap.add_argument("--layouts", default="n7x2,n20")
    ap.add_argument("--json", help="write the rows here")
    a = ap.parse_args(argv)
    which = set(a.controllers.split(","))
    if not which <= {"any", "m1", "specialist"}:
        raise SystemExit(f"--controllers: got {a.controllers!r}; allowed: any, m1, specialist")
    if "any" in which and a.any is None:
        raise SystemExit("--any: the any-layout policy file is needed unless --controllers leaves out any")
    method = get_method(a.method)
    if "any" in which and method.layer is not None and a.predictor is None:
        raise SystemExit(f"--predictor: {a.method} needs its type-shared predictor file")
    any_ck = check_checkpoint(a.any) if "any" in which else None
    spec_ck = check_checkpoint(a.specialist) if a.specialist and "specialist" in which else None
    spec_cavs = spec_ck["config"]["platoon"]["cavs"] if spec_ck else None
    seeds = UNSEEN_SEEDS[: a.seeds]
    rows: list[dict[str, Any]] = []
    torch.set_num_threads(1)
    for n, cavs in layouts(a.layouts.split(",")):
        cfg = build_config({"platoon": {"n": n, "cavs": cavs}})
        ctrls: dict[str, Controller] = {}
        if "any" in which:
            acfg = build_config({"platoon": {"n": n, "cavs": cavs}, "mappo": {"predictor_file": a.predictor}})
            ctrls[a.method] = make_controller(method, acfg, any_ck)
        if "m1" in which:
            ctrls["m1"] = make_controller(M1, cfg)
        if spec_ck is not None and n == 7 and cavs == spec_cavs:
            ctrls["specialist"] = make_controller(get_method(a.specialist_method), cfg, spec_ck)
        if not ctrls:
            continue
        t0 = time.process_time()
        res = evaluate(cfg, ctrls, seeds)
        for name, m in res.items():
            row = {"n": n, "cavs": cavs, "controller": name, **m}
            rows.append(row)
            print(json.dumps(row), flush=True)
        print(f"# layout {n} {cavs}: {time.process_time() - t0:.1f} s CPU", file=sys.stderr, flush=True)
    if a.json:
        with open(a.json, "w", encoding="utf-8") as fh:
            json.dump(rows, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
