"""How a residual M2 (``mappo.action: residual``) splits its command on a head-velocity profile:
the prior ``u_nom`` (the CTH-ACC law) against the actor's residual ``u_res``, per CAV, the
largest normalised input the actor saw (how far out of its training range the profile is), and
each CAV's smallest spacing and time headway and its last spacing and velocity.

    PYTHONPATH=src python experiments/residual_split.py --policy runs/r_s0/policy.pt \\
        --scenario cruise-down --scenario urban
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import torch

from safeplatoon.config import build_config
from safeplatoon.loop.rollout import run
from safeplatoon.loop.view import CAVView
from safeplatoon.marl import PolicyController, load_policy
from safeplatoon.methods import M2
from safeplatoon.rl.env import observation


def split(path: str, scenario: str) -> dict[str, Any]:
    ck = load_policy(M2, path)
    obs_kind = ck["mappo"].get("observation", "paper")
    cfg = build_config({"scenario": {"name": scenario}, "mappo": {"observation": obs_kind}})
    ctrl = PolicyController(ck, cfg, M2)
    if ctrl.residual is None:
        raise SystemExit(f"{path}: not a residual policy")
    rec: dict[str, list[torch.Tensor]] = {"u_nom": [], "u_res": [], "z": [], "s": [], "v": []}
    act = ctrl.act

    def recording(view: CAVView) -> torch.Tensor:
        pc = cfg.platoon
        with torch.no_grad():
            obs = observation(ctrl.layout, view, pc.s_star, pc.v_star, ctrl.obs_kind, ctrl.headway)
            z = ctrl.obs_rms.normalize(obs)
            rec["u_res"].append(ctrl.residual.residual(ctrl.actor(z))[0])
            s, v, _ = view.ego
            rec["s"].append(s[0].float())
            rec["v"].append(v[0].float())
            rec["u_nom"].append(ctrl.residual.law.feedback(view)[0].float())
            rec["z"].append(z[0].abs().amax(-1))
        return act(view)

    ctrl.act = recording  # type: ignore[method-assign]
    res = run(cfg, ctrl)
    u_nom, u_res, z, s, v = (torch.stack(rec[k]) for k in ("u_nom", "u_res", "z", "s", "v"))  # (T, m)
    return {"scenario": scenario, "collision": bool(res.metrics["collision"][0]),
            "max_abs_u_nom": u_nom.abs().amax(0).tolist(), "max_abs_u_res": u_res.abs().amax(0).tolist(),
            "min_u_nom": u_nom.amin(0).tolist(), "u_res_at_min_u_nom":
            u_res.gather(0, u_nom.argmin(0, keepdim=True))[0].tolist(),
            "max_normalised_input": z.amax(0).tolist(), "min_spacing": s.amin(0).tolist(),
            "min_time_headway": (s / v.clamp_min(0.1)).amin(0).tolist(), "last_spacing": s[-1].tolist(),
            "last_velocity": v[-1].tolist()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", required=True)
    ap.add_argument("--scenario", action="append", default=[])
    args = ap.parse_args()
    for s in args.scenario or ["cruise-down"]:
        print(json.dumps({k: [round(x, 3) for x in v] if isinstance(v, list) else v
                          for k, v in split(args.policy, s).items()}), flush=True)


if __name__ == "__main__":
    main()
