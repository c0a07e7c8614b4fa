"""Type-shared against role-keyed HDV nets for a predictor of any layout (README "Any layout").

An HDV's acceleration is a function of its own ``(s, v, v_prev)`` (FVD), wherever it sits; its
state distribution is not (an HDV right behind a CAV follows a controlled vehicle). This fits, on
the pooled rollouts (M1 CAVs, noisy HDVs) of the layouts of ``--layouts`` (drawn like
``mappo.layouts``), (a) one HDV net for every HDV (``conformal.share: type``) and (b) one net per
relative role (``behind-cav``: the predecessor is a CAV; ``behind-hdv``: it is an HDV or the head),
the same architecture and budget each, and reports on held-out rollouts of the training layouts
and of unseen ones (the paper's n = 7 with CAVs 2, 4; 20 vehicles at 20 %) the error of each HDV
prediction: MAE, the 0.99 quantile and the maximum, per role.

    PYTHONPATH=src python experiments/predictor_roles.py --json roles.json
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import torch
from torch import Tensor

from safeplatoon.config import build_config
from safeplatoon.config.layouts import LayoutsConfig
from safeplatoon.conformal.data import HDV_INPUTS, VehicleSet, collect_rollouts
from safeplatoon.conformal.nets import EnsembleMLP, TrainData, train_ensemble
from safeplatoon.loop.controllers import CarFollowingController
from safeplatoon.loop.view import Layout
from safeplatoon.rl.layouts import draw_layouts

UNSEEN = [(7, [2, 4]), (20, [3, 8, 13, 18])]


def hdv_rows(cfg: Any, n: int, cavs: list[int], envs: int, steps: int, seed: int) -> tuple[Tensor, ...]:
    """Inputs ``(N, 3)``, targets ``(N,)`` and role ``(N,)`` (1: behind a CAV) of every HDV step."""
    pc = cfg.platoon.model_copy(update={"n": n, "cavs": cavs, "hdv_params": {}})
    c = cfg.model_copy(update={"platoon": pc})
    d = collect_rollouts(c, CarFollowingController(pc), c.conformal, envs=envs, steps=steps, seed=seed)
    lay = Layout.from_config(pc)
    vs = VehicleSet.from_layout(lay)
    cols = vs.hdv_cols
    allenv = torch.arange(d.E)
    valid = d.flat_valid(allenv)
    x = vs.features(d.flat_view(lay, allenv))[valid][:, cols, :HDV_INPUTS]
    y = d.flat_target(allenv)[valid][:, vs.vehicles[cols]]
    role = torch.tensor([int(int(v) - 1 in cavs) for v in vs.vehicles[cols]])
    return (x.reshape(-1, HDV_INPUTS).float(), y.reshape(-1).float(),
            role.expand(x.shape[0], -1).reshape(-1))


def fit(x: Tensor, y: Tensor, xv: Tensor, yv: Tensor, seed: int, epochs: int) -> EnsembleMLP:
    g = torch.Generator().manual_seed(seed)
    net = EnsembleMLP(1, HDV_INPUTS, [64, 64], generator=g)
    train_ensemble(net, TrainData(x[:, None], y[:, None], xv[:, None], yv[:, None]), lr=1e-3,
                   batch_size=512, max_epochs=epochs, patience=5, generator=g)
    return net


def errors(net_of: dict[int, EnsembleMLP], x: Tensor, y: Tensor, role: Tensor) -> dict[str, Any]:
    out: dict[str, Any] = {}
    with torch.no_grad():
        pred = torch.zeros_like(y)
        for r, net in net_of.items():
            sel = role == r if len(net_of) > 1 else torch.ones_like(role, dtype=torch.bool)
            if sel.any():
                pred[sel] = net(x[sel][None])[0]
        e = (pred.clamp(-5, 5) - y).abs()
    for name, sel in (("all", torch.ones_like(role, dtype=torch.bool)), ("behind-cav", role == 1),
                      ("behind-hdv", role == 0)):
        if sel.any():
            es = e[sel].double()
            out[name] = {"n": int(sel.sum()), "mae": float(es.mean()), "q99": float(es.quantile(0.99)),
                         "max": float(es.max())}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", type=int, default=8, help="rollouts per layout")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--epochs", type=int, default=20)
    ap.add_argument("--noise", type=float, default=0.05, help="platoon.hdv_noise_std")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    cfg = build_config({"platoon": {"hdv_noise_std": a.noise}})
    train_l = draw_layouts(LayoutsConfig(n=5, n_max=12, cavs=1, cavs_max=3, groups=8), 0)
    tr = [hdv_rows(cfg, n, c, a.envs, a.steps, 100 + i) for i, (n, c) in enumerate(train_l)]
    held = [hdv_rows(cfg, n, c, a.envs // 2, a.steps, 200 + i) for i, (n, c) in enumerate(train_l)]
    x, y, role = (torch.cat([t[k] for t in tr]) for k in range(3))
    perm = torch.randperm(x.shape[0], generator=torch.Generator().manual_seed(0))
    cut = int(0.9 * len(perm))
    ti, vi = perm[:cut], perm[cut:]
    nets = {"type": {0: fit(x[ti], y[ti], x[vi], y[vi], 0, a.epochs)}}
    nets["role"] = {r: fit(x[ti][role[ti] == r], y[ti][role[ti] == r], x[vi][role[vi] == r],
                           y[vi][role[vi] == r], 0, a.epochs) for r in (0, 1)}
    rows: list[dict[str, Any]] = []
    hx, hy, hr = (torch.cat([t[k] for t in held]) for k in range(3))
    sets = [("training layouts (held-out rollouts)", hx, hy, hr)]
    for i, (n, c) in enumerate(UNSEEN):
        ux, uy, ur = hdv_rows(cfg, n, c, a.envs // 2, a.steps, 300 + i)
        sets.append((f"n={n} cavs={c}", ux, uy, ur))
    for name, sx, sy, sr in sets:
        for kind, net_of in nets.items():
            row = {"set": name, "key": kind, **errors(net_of, sx, sy, sr)}
            rows.append(row)
            print(json.dumps(row), flush=True)
    if a.json:
        with open(a.json, "w", encoding="utf-8") as fh:
            json.dump(rows, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
