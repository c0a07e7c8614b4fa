"""Conformal behaviour prediction (paper Sec. III-C; SPEC.md section 8).

Learned acceleration predictors ``a_hat^{t|t-1} = xi_i(y_i^{t-1})`` for every vehicle in a CAV's
communication range with a split-conformal error bound ``C`` (paper Eq. prediction error
regions) and the CBF margin ``E_con`` (paper Eq. represent error bound).

Modules: :mod:`.config` (section ``conformal``), :mod:`.threshold` (scores, ``C``, ``E_con``),
:mod:`.data` (rollout data), :mod:`.nets` (ensembles of fully connected nets and their
training), :mod:`.predictor` (the predictor, checkpoints, the shipped default),
:mod:`.calibrate` (the pipeline; the ``safeplatoon calibrate`` command is
:mod:`safeplatoon.commands.calibrate`).
"""

from ..presets import POPULATION_PREDICTORS, population_predictor_path
from .calibrate import (
    CalibrationResult,
    bound_trace,
    coverage_report,
    fit_predictor,
    recalibrate_for_controller,
    recalibrate_threshold,
)
from .config import ConformalConfig
from .data import RolloutData, VehicleSet, collect_rollouts, split_envs
from .predictor import (
    ConformalPredictor,
    default_predictor_path,
    load_default_predictor,
    load_predictor,
)
from .threshold import (
    conformal_index,
    conformal_threshold,
    e_con,
    nonconformity_scores,
    threshold_at_levels,
    window_gather,
)

__all__ = [
    "POPULATION_PREDICTORS",
    "CalibrationResult",
    "ConformalConfig",
    "ConformalPredictor",
    "RolloutData",
    "VehicleSet",
    "bound_trace",
    "collect_rollouts",
    "conformal_index",
    "conformal_threshold",
    "coverage_report",
    "default_predictor_path",
    "e_con",
    "fit_predictor",
    "load_default_predictor",
    "load_predictor",
    "nonconformity_scores",
    "population_predictor_path",
    "recalibrate_for_controller",
    "recalibrate_threshold",
    "split_envs",
    "threshold_at_levels",
    "window_gather",
]
