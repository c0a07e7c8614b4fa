"""Each claim of the paper's Section IV, checked against measured numbers.

A claim is *reproduced* when the stated test holds on our measurement. The tests check the
qualitative statement (who collides, who keeps ``h >= 0``, which region is larger, which
headway is lower); where the paper gives a number we print it beside ours and, for the
region ratios, require only the direction (the paper's absolute numbers depend on settings it
does not give; SPEC section 9). Nothing here is tuned to make a claim pass.

``h >= 0`` is checked up to :data:`H_TOL` (1e-9 m): a CBF constraint that holds with equality
leaves ``h`` at 0 up to floating-point rounding (measured: -2.7e-15 m).
"""

from __future__ import annotations

from typing import Any

H_TOL = 1e-9  # m, rounding tolerance of "h >= 0"

# Paper Table I (Sec. IV-C)
PAPER_TABLE: dict[str, dict[str, float]] = {
    "m1": {"avg_time_headway": 2.29, "aave": 3.36},
    "m2": {"avg_time_headway": 1.98, "aave": 3.17},
    "m3": {"avg_time_headway": 2.34, "aave": 3.48},
    "m4": {"avg_time_headway": 2.21, "aave": 3.69},
    "m5": {"avg_time_headway": 2.10, "aave": 3.83},
}
# Paper Sec. IV-B: region of M5 over M2, "nearly 100 %" (scenario 1) and "nearly 70 %" (scenario 2)
PAPER_REGION_RATIO = {"brake": 2.0, "hdv-accel": 1.7}


def _claim(cid: str, text: str, paper: Any, measured: dict[str, Any], ok: bool | None, test: str) -> dict:
    return {
        "id": cid,
        "claim": text,
        "paper": paper,
        "measured": measured,
        "test": test,
        "reproduced": bool(ok) if ok is not None else False,
        "evaluated": ok is not None,
    }


def _safe(m: dict[str, Any]) -> bool:
    return not m["collision"]


def check_claims(
    case1: dict[str, dict[str, Any]],
    case2: dict[str, dict[str, Any]],
    areas: dict[str, dict[str, float]],
    table: dict[str, dict[str, float]],
    training: dict[str, dict[str, float]] | None = None,
) -> list[dict[str, Any]]:
    """``case1/case2``: metrics per controller of scenarios 1 and 2; ``areas[scenario][name]``;
    ``table[name]`` of the sine scenario; ``training[name]`` summaries of the training logs."""
    out: list[dict[str, Any]] = []
    c1, c2 = case1, case2
    out.append(
        _claim(
            "sc1_m2_collides",
            "Scenario 1: MARL without a safety layer (M2) fails to prevent collisions.",
            "M2 collides",
            {"m2_collision": c1["m2"]["collision"], "m2_min_spacing": c1["m2"]["min_spacing"]},
            c1["m2"]["collision"],
            "M2 collision == true",
        )
    )
    out.append(
        _claim(
            "sc1_m1_safe",
            "Scenario 1: the pure car-following platoon (M1) maintains safety.",
            "M1 safe",
            {"m1_collision": c1["m1"]["collision"], "m1_min_spacing": c1["m1"]["min_spacing"]},
            _safe(c1["m1"]),
            "M1 collision == false",
        )
    )
    out.append(
        _claim(
            "sc1_m5_safe",
            "Scenario 1: with the proposed method (M5) the CBF values and spacing stay positive.",
            "M5 h > 0 and s > 0",
            {
                "m5_min_h": c1["m5"]["min_h"],
                "m5_min_spacing": c1["m5"]["min_spacing"],
                "m5_relaxed_steps": c1["m5"].get("relaxed_steps", 0),
            },
            c1["m5"]["min_h"] >= -H_TOL and c1["m5"]["min_spacing"] > 0,
            "min h >= -1e-9 m (rounding) and min spacing > 0, vehicles at or behind the first CAV",
        )
    )
    out.append(
        _claim(
            "sc1_m5_headway_below_m1",
            "Scenario 1: M5 also reduces the headway (compared with M1).",
            "TH(M5) < TH(M1)",
            {
                "m5_avg_time_headway": c1["m5"]["avg_time_headway"],
                "m1_avg_time_headway": c1["m1"]["avg_time_headway"],
            },
            c1["m5"]["avg_time_headway"] < c1["m1"]["avg_time_headway"],
            "avg time headway M5 < M1",
        )
    )
    out.append(
        _claim(
            "sc2_m1_m2_collide",
            "Scenario 2: M1 and M2 fail to prevent collisions.",
            "M1 and M2 collide",
            {"m1_collision": c2["m1"]["collision"], "m2_collision": c2["m2"]["collision"]},
            c2["m1"]["collision"] and c2["m2"]["collision"],
            "both collide",
        )
    )
    out.append(
        _claim(
            "sc2_m3_h_negative",
            "Scenario 2: the non-cooperative layer (M3) renders the CBF candidate negative.",
            "min h < 0 (text: no collision; its Fig. 6b shows one)",
            {
                "m3_min_h": c2["m3"]["min_h"],
                "m3_collision": c2["m3"]["collision"],
                "m3_focus_min_h": c2["m3"]["focus_min_h"],
            },
            c2["m3"]["min_h"] < 0,
            "M3 min h < 0",
        )
    )
    out.append(
        _claim(
            "sc2_m4_m5_h_nonnegative",
            "Scenario 2: M4 and M5 ensure positive spacing and CBF values.",
            "h >= 0 for M4 and M5",
            {
                "m4_min_h": c2["m4"]["min_h"],
                "m5_min_h": c2["m5"]["min_h"],
                "m4_collision": c2["m4"]["collision"],
                "m5_collision": c2["m5"]["collision"],
            },
            c2["m4"]["min_h"] >= -H_TOL and c2["m5"]["min_h"] >= -H_TOL,
            "min h >= -1e-9 m (rounding) for both",
        )
    )
    out.append(
        _claim(
            "sc2_cp_improves",
            "Scenario 2: safety is slightly improved by conformal prediction (M5 vs M4).",
            "min h(M5) >= min h(M4)",
            {"m5_focus_min_h": c2["m5"]["focus_min_h"], "m4_focus_min_h": c2["m4"]["focus_min_h"]},
            c2["m5"]["focus_min_h"] >= c2["m4"]["focus_min_h"],
            "irrational HDV's min h, M5 >= M4",
        )
    )
    for scen, label in (("brake", "1"), ("hdv-accel", "2")):
        a = areas.get(scen, {})
        if "m2" in a and "m5" in a:
            ratio = a["m5"] / a["m2"] if a["m2"] > 0 else float("inf")
            ok: bool | None = a["m5"] > a["m2"]
        else:
            ratio, ok = None, None
        out.append(
            _claim(
                f"region_sc{label}_m5_over_m2",
                f"Scenario {label}: the safety layer enlarges the safety-guaranteed region (M5 over M2).",
                f"ratio about {PAPER_REGION_RATIO[scen]:.1f}",
                {"m5_area": a.get("m5"), "m2_area": a.get("m2"), "ratio": ratio},
                ok,
                "area(M5) > area(M2); the ratio is reported beside the paper's",
            )
        )
    t = table
    others = [k for k in ("m1", "m3", "m4") if k in t]
    out.append(
        _claim(
            "table_th_m5_near_m2",
            "Sine: M5's average time headway is within 0.12 s of M2's.",
            {"m5": PAPER_TABLE["m5"]["avg_time_headway"], "m2": PAPER_TABLE["m2"]["avg_time_headway"]},
            {"m5": t["m5"]["avg_time_headway"], "m2": t["m2"]["avg_time_headway"]},
            abs(t["m5"]["avg_time_headway"] - t["m2"]["avg_time_headway"]) <= 0.12,
            "|TH(M5) - TH(M2)| <= 0.12 s",
        )
    )
    out.append(
        _claim(
            "table_th_m5_lowest_of_safe",
            "Sine: M5's average time headway is lower than M1's, M3's and M4's.",
            {k: PAPER_TABLE[k]["avg_time_headway"] for k in ["m5", *others]},
            {k: t[k]["avg_time_headway"] for k in ["m5", *others]},
            all(t["m5"]["avg_time_headway"] < t[k]["avg_time_headway"] for k in others),
            "TH(M5) < TH(k) for k in M1, M3, M4",
        )
    )
    out.append(
        _claim(
            "table_aave_m5_small_cost",
            "Sine: M5's AAVE is slightly worse than M1-M4's, within 0.7 m/s.",
            {k: PAPER_TABLE[k]["aave"] for k in ("m1", "m2", "m3", "m4", "m5")},
            {k: t[k]["aave"] for k in ("m1", "m2", "m3", "m4", "m5") if k in t},
            all(0 <= t["m5"]["aave"] - t[k]["aave"] <= 0.7 for k in ("m1", "m2", "m3", "m4") if k in t),
            "0 <= AAVE(M5) - AAVE(k) <= 0.7 for k in M1..M4",
        )
    )
    if training is not None:
        conv = {k: v.get("converged") for k, v in training.items()}
        out.append(
            _claim(
                "training_converges",
                "MARL with and without safety layers converges within 450 episodes (Fig. 7).",
                "converged",
                training,
                all(bool(x) for x in conv.values()) if conv else None,
                "last 10% of updates: mean return within 5% of the total gain of the preceding 10%",
            )
        )
    return out
