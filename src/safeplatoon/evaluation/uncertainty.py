"""``reproduce``'s section "Under uncertainty": does conformal prediction improve safety?

For each driver population of :data:`SECTION_POPULATIONS` (``paper``, ``noisy``, ``heterogeneous``,
``holdout``), with the shipped predictor of that population
(:func:`safeplatoon.presets.with_drivers`):

- a stress run (:func:`~safeplatoon.evaluation.stress.stress_test`) of M3, M4, M5 and the
  ablation ``m5-no-econ`` (M5's policy behind the layer without ``E_con``) on the same episodes;
- the coverage of the bound M5 applies, on fresh rollouts of M5 itself under the training
  disturbance (:func:`deployed_coverage`); for ``holdout`` also that of online adaptive
  conformal inference (ACI) on the same rollouts;
- a verdict on "conformal prediction improves safety", computed by :func:`cp_verdict` from M5
  against the ablation (same policy, same episodes: only the margin differs), with the paired
  exact McNemar test (:func:`~.statistics.mcnemar_p`) on the episodes where only one of the two
  violated (or collided).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from ..config import Config, StressConfig
from ..conformal import ConformalPredictor, load_predictor
from ..conformal.coverage import conformal_predictor_of
from ..loop.controllers import Controller
from ..methods import M5, M5_NO_ECON, REGISTRY
from ..presets import with_drivers
from .controllers import make_controller
from .coverage import own_coverage
from .statistics import mcnemar_p
from .stress import stress_test
from .stress_results import StressRun

# the section's populations: drivers.POPULATIONS less "mixed"
SECTION_POPULATIONS = ("paper", "noisy", "heterogeneous", "holdout")
# [section-specific] the section's rows: the paper's methods with a layer (M3-M5) and the E_con
# ablation (M5's policy behind the layer without the conformal margin), the one it is compared with
CONTROLLERS = ("m3", "m4", "m5", "m5-no-econ")
ABLATION = M5_NO_ECON.id
# [ours] stress episodes per controller and population of a full reproduce (4 populations x 4
# controllers x 1000 episodes x 200 steps: about 1-2 minutes on 2 cores); Wilson half-width at a
# rate of 0.2: about 0.025. --quick: 8 episodes.
REPRODUCE_EPISODES, QUICK_EPISODES = 1000, 8
# [ours] coverage rollouts of M5 under the training disturbance (fresh seed, not a calibration one)
COVERAGE_ENVS, COVERAGE_STEPS, COVERAGE_SEED = 16, 1000, 777
QUICK_COVERAGE = (2, 100)
# the keys of own_coverage that deployed_coverage reports (the section's published fields)
DEPLOYED_KEYS = ("coverage", "n", "rollout_sd", "rollouts", "steps", "seed", "mean_bound",
                 "threshold_C", "eps", "adaptive", "collided_rollouts")


def _separated(a: list[float], b: list[float]) -> int:
    """-1 when interval ``a`` lies entirely below ``b``, +1 entirely above, 0 when they overlap."""
    return -1 if a[1] < b[0] else (1 if a[0] > b[1] else 0)


SIGNIFICANCE = 0.05  # [ours] level of the paired test, matching the 95 % intervals


def cp_verdict(
    m5: Mapping[str, Any], ablation: Mapping[str, Any], paired: Mapping[str, int] | None = None
) -> dict[str, Any]:
    """Compare M5 with the ablation on violation and collision rates.

    Both run the same episodes, so the test is paired: the exact McNemar test on the episodes
    where only one of them had the event (``paired``, :func:`paired_counts`), at level
    :data:`SIGNIFICANCE`. ``improves``: some rate is significantly lower for M5 and none
    significantly higher; ``worsens`` the reverse; ``no difference`` when neither is
    significant; else ``mixed``. Without ``paired`` the unpaired test is used: the 95 % Wilson
    intervals do not overlap (more conservative). Also reported either way: whether the
    intervals are separated, and the margin's cost (M5 minus ablation in mean time headway and
    AAVE)."""
    sides: dict[str, int] = {}
    p_values: dict[str, float] = {}
    for k in ("violation", "collision"):
        unpaired = _separated(m5[f"{k}_ci"], ablation[f"{k}_ci"])
        if paired is None:
            sides[k] = unpaired
            continue
        only_m5, only_abl = paired[f"{k}_m5_only"], paired[f"{k}_{ABLATION}_only"]
        p_values[k] = mcnemar_p(only_m5, only_abl)
        sides[k] = 0 if p_values[k] >= SIGNIFICANCE else (-1 if only_m5 < only_abl else 1)
    lower = [k for k, v in sides.items() if v < 0]
    higher = [k for k, v in sides.items() if v > 0]
    if lower and not higher:
        verdict = "improves"
    elif higher and not lower:
        verdict = "worsens"
    elif not lower and not higher:
        verdict = "no difference"
    else:
        verdict = "mixed"
    return {
        "verdict": verdict,
        "test": "paired exact McNemar, p < 0.05" if paired is not None else "Wilson intervals separated",
        "p_values": p_values,
        "intervals_separated": {
            k: _separated(m5[f"{k}_ci"], ablation[f"{k}_ci"]) != 0 for k in ("violation", "collision")
        },
        "lower_for_m5": lower,
        "higher_for_m5": higher,
        "violation_diff": m5["violation_rate"] - ablation["violation_rate"],
        "collision_diff": m5["collision_rate"] - ablation["collision_rate"],
        "headway_cost_s": m5["avg_time_headway"] - ablation["avg_time_headway"],
        "aave_cost": m5["aave"] - ablation["aave"],
    }


def paired_counts(run: StressRun, a: str, b: str) -> dict[str, int]:
    """Episodes where exactly one of ``a`` and ``b`` violated (or collided): the discordant pairs
    of the same episodes."""
    ra, rb = run.results[a], run.results[b]
    return {
        f"violation_{a}_only": int((ra.violation & ~rb.violation).sum()),
        f"violation_{b}_only": int((rb.violation & ~ra.violation).sum()),
        f"collision_{a}_only": int((ra.collision & ~rb.collision).sum()),
        f"collision_{b}_only": int((rb.collision & ~ra.collision).sum()),
    }


def coverage_tolerance(
    eps: float, n_test: int, n_cal: int, m: int, *, rollout_sd: float = 0.0, rollouts: int = 1,
    cal_rollouts: int = 1,
) -> float:
    """3 standard deviations of a coverage estimate, the larger of two units:

    - steps: the binomial spread of the test estimate and of the calibration quantile, each at
      the number of (rollout, step) rows (the ``m`` scores of one step share most vehicles, so
      they count once): the tolerance of ``tests/test_conformal.py``;
    - rollouts: the measured spread ``rollout_sd`` of the per-rollout coverage over ``rollouts``
      test and ``cal_rollouts`` calibration rollouts. Steps of one rollout share its drivers, so
      where drivers are drawn per episode the rollout, not the step, is the independent unit."""
    rows_t, rows_c = max(n_test / m, 1.0), max(n_cal / m, 1.0)
    steps = 3 * math.sqrt(eps * (1 - eps) * (1 / rows_t + 1 / rows_c))
    return max(steps, 3 * rollout_sd * math.sqrt(1 / max(rollouts, 1) + 1 / max(cal_rollouts, 1)))


def deployed_coverage(
    cfg: Config,
    controller: Controller,
    predictor: ConformalPredictor,
    *,
    envs: int,
    steps: int,
    seed: int,
    adaptive: bool = False,
) -> dict[str, Any]:
    """Coverage of ``predictor``'s bound on fresh rollouts of ``controller`` (e.g. the shipped M5
    behind its layer: the behaviour the bound is deployed with), :func:`coverage_episodes`.
    Returns the coverage ``P(R <= C)`` over (step, CAV) pairs
    (:class:`~safeplatoon.conformal.coverage.CoverageProbe`), ``n``, the spread over rollouts,
    the mean bound and the rollouts that collided: the keys :data:`DEPLOYED_KEYS` of
    :func:`~safeplatoon.evaluation.coverage.own_coverage` (which also has the Wilson interval)."""

    rep = own_coverage(cfg, controller, predictor, envs=envs, steps=steps, seed=seed, adaptive=adaptive)
    return {k: rep[k] for k in DEPLOYED_KEYS}


def under_uncertainty(
    base: Config, *, quick: bool = False, seed: int = 0, progress: bool = False
) -> dict[str, Any]:
    """Stress results, deployed coverage and the verdict for every population (module docstring).

    ``base``: the configuration the populations are applied to (its ``stress`` section sets the
    ranges; the episode count is :data:`REPRODUCE_EPISODES`, or :data:`QUICK_EPISODES`)."""
    N = QUICK_EPISODES if quick else REPRODUCE_EPISODES
    envs, steps = QUICK_COVERAGE if quick else (COVERAGE_ENVS, COVERAGE_STEPS)
    sc: StressConfig = base.stress.model_copy(update={"episodes": N})
    out: dict[str, Any] = {}
    for pop in SECTION_POPULATIONS:
        cfg = with_drivers(base.model_copy(update={"stress": sc}), pop)
        ctrls = {n: make_controller(REGISTRY[n], cfg, None) for n in CONTROLLERS}
        res = stress_test(cfg, ctrls, seed=seed, progress=progress)
        summ = res.to_json(sc, seed)
        pred = conformal_predictor_of(ctrls["m5"])
        assert pred is not None
        pfile = cfg.mappo.predictor_file
        cov_cfg = cfg.model_copy(update={"scenario": cfg.scenario.model_copy(update={"name": "training"})})
        cov = deployed_coverage(cov_cfg, make_controller(M5, cfg, None), pred, envs=envs, steps=steps,
                                seed=COVERAGE_SEED)
        m = len(cfg.platoon.cavs)
        cal_rollouts = int(pred.provenance.get("rollouts", {}).get("cal", 1))
        tol = coverage_tolerance(pred.eps, cov["n"], int(pred.cal_scores.numel()), m,
                                 rollout_sd=cov["rollout_sd"], rollouts=envs, cal_rollouts=cal_rollouts)
        cov["tolerance"] = tol
        cov["within_tolerance"] = cov["coverage"] is not None and cov["coverage"] >= 1 - pred.eps - tol
        paired = paired_counts(res, "m5", ABLATION)
        entry: dict[str, Any] = {
            "predictor": "default.pt" if pfile is None else pfile.rsplit("/", 1)[-1],
            "episodes": N,
            "stress": summ,
            "coverage": cov,
            "paired": paired,
            "verdict": cp_verdict(summ["m5"], summ[ABLATION], paired),
            "seconds": round(res.seconds, 2),
        }
        if pop == "holdout":
            path = pfile if pfile is not None else None
            aci = load_predictor(path, cfg.platoon, adaptive=True) if path else None
            if aci is not None:
                entry["coverage_aci"] = deployed_coverage(
                    cov_cfg, make_controller(M5, cfg, None), aci, envs=envs, steps=steps,
                    seed=COVERAGE_SEED, adaptive=True,
                )
        out[pop] = entry
    return out
