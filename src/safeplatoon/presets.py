"""The ``--drivers NAME`` preset of every command that simulates, calibrates, trains or evaluates.

:func:`with_drivers` sets ``drivers.population`` and, unless the config names a predictor file
(``mappo.predictor_file``), the shipped predictor calibrated for that population
(:data:`POPULATION_PREDICTORS`), so that M3-M5 predict the
drivers they meet. ``paper`` (the default) changes nothing: the shipped ``default.pt`` and every
number of the reproduction stay as they are. Checks across sections
(:func:`safeplatoon.platoon.population.check_config`) run here too, before any work.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from pydantic import ValidationError

from .config import Config, ConfigError, format_validation_error
from .config.drivers import DriversConfig
from .platoon.population import check_config

# The shipped predictor calibrated for each driver population (under safeplatoon/data/predictors;
# how each was made: the README there). ``paper`` is the paper's default.pt, unchanged. ``mixed``
# and ``holdout`` have none of their own: they are the distribution-shift populations, evaluated
# with the heterogeneous predictor (fitted on FVD drivers only) [ours].
POPULATION_PREDICTORS: dict[str, str] = {
    "paper": "default.pt",
    "noisy": "noisy.pt",
    "heterogeneous": "heterogeneous.pt",
    "mixed": "heterogeneous.pt",
    "holdout": "heterogeneous.pt",
}


def population_predictor_path(population: str) -> Path:
    """The shipped predictor for driver population ``population`` (:data:`POPULATION_PREDICTORS`)."""
    try:
        name = POPULATION_PREDICTORS[population]
    except KeyError:
        allowed = ", ".join(POPULATION_PREDICTORS)
        raise ConfigError(f"field 'drivers.population': got {population!r}; allowed: {allowed}") from None
    return Path(str(resources.files("safeplatoon").joinpath("data", "predictors", name)))


def with_drivers(cfg: Config, name: str | None, *, predictor: bool = True) -> Config:
    """``cfg`` with driver population ``name`` (``None``: the config's own), validated.

    ``predictor``: also point ``mappo.predictor_file`` at the population's shipped predictor
    when the config names none and the population is not ``paper``."""
    if name is not None:
        try:
            drivers = DriversConfig.model_validate({**cfg.drivers.model_dump(), "population": name})
        except ValidationError as exc:
            raise ConfigError(format_validation_error(exc, "drivers")) from None
        cfg = cfg.model_copy(update={"drivers": drivers})
    pop = cfg.drivers.population
    if predictor and pop != "paper" and cfg.mappo.predictor_file is None:
        path = population_predictor_path(pop)
        if path.is_file():
            cfg = cfg.model_copy(
                update={"mappo": cfg.mappo.model_copy(update={"predictor_file": str(path)})}
            )
    check_config(cfg)
    return cfg
