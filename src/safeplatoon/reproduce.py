"""``safeplatoon reproduce``: the paper's Section IV from the shipped checkpoints.

Until the trained policies, the safety layer and the conformal predictor are in, this runs a
*demo*: the car-following benchmark M1 on the paper's scenarios, and says so in the report.
"""

from __future__ import annotations

from pathlib import Path

from .config import build_config
from .controllers import CarFollowingController
from .io import atomic_open, write_json
from .rollout import run
from .simulate import metrics_to_json


def reproduce_command(*, out: str, quick: bool) -> None:
    out_dir = Path(out)
    steps = 200 if quick else 1000
    rows = []
    results = {}
    for scen in ("brake", "hdv-accel", "sine"):
        cfg = build_config({"scenario": {"name": scen}, "platoon": {"steps": steps}})
        res = run(cfg, CarFollowingController(cfg.platoon))
        m = metrics_to_json(res)
        results[scen] = m
        cells = [str(m["collision"])] + [f"{m[k]:.3f}" for k in ("min_h", "avg_time_headway", "aave")]
        rows.append(f"| {scen} | " + " | ".join(cells) + " |")
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(out_dir / "demo_metrics.json", results)
    with atomic_open(out_dir / "report.md") as fh:
        fh.write(
            "# safeplatoon reproduction report\n\n"
            "**Demo only.** The MAPPO policies (M2-M5), the safety layer and the conformal predictor\n"
            "are not in this version yet, so nothing of the paper's Section IV is reproduced here.\n"
            "This runs the car-following benchmark M1 on the paper's scenarios.\n\n"
            "| scenario | collision | min h (m) | avg time headway (s) | AAVE (m/s) |\n"
            "| --- | --- | --- | --- | --- |\n" + "\n".join(rows) + "\n"
        )
    print(f"demo written to {out_dir / 'report.md'} (the paper's reproduction is not in this version yet)")
