"""HDV driver populations: the one place the simulator's HDV parameters come from the config.

:func:`build_hdv_params` is what :class:`~safeplatoon.platoon.simulator.PlatoonSimulator` calls, at
construction and at every reset; :func:`~safeplatoon.loop.rollout.run` and
:class:`~safeplatoon.rl.env.PlatoonVecEnv` hand it ``cfg.drivers``, so every command that simulates
through them gets the population with no code of its own. Populations: see
:mod:`safeplatoon.config.drivers`.

Draws (``heterogeneous``, ``mixed``, ``holdout``)
------------------------------------------------
- Draw number ``j`` of a simulator (``j = 0`` at construction, ``+1`` at every reset) reseeds a
  dedicated ``torch.Generator`` with ``derive_seed(seed, "drivers", j)`` (``seed`` = the
  simulator's seed, i.e. ``cfg.seed`` unless a run names its own) and takes ONE
  ``torch.rand((B, n, N_COLS))`` call: column 0 picks the model, every other column belongs to
  one (model, parameter) pair. So environment ``b``'s drivers depend on ``(seed, j, b)`` only,
  not on the batch size (torch's CPU uniform stream fills the tensor in order), and the
  simulator's own generator (HDV noise, scenario draws) is never touched.
- A masked reset (an RL environment whose episode ended) redraws the whole batch and keeps the
  rows of the environments that reset.
- Episodes start at the equilibrium of the drawn parameters at ``v*``: every HDV at its own
  :func:`~safeplatoon.platoon.models.equilibrium_spacing`, CAVs at ``s*``, every vehicle at ``v*``
  (DeeP-LCC does the same, ``s_star`` from each HDV's parameters). Starting at ``s*`` would
  put a transient into every episode's first seconds that no scenario asked for.
- CAV columns hold the default parameters of the population's first model (ignored by the
  simulator; finite so that every model evaluates everywhere).

Validation that needs the platoon (an equilibrium at ``v*`` must exist, no conflicting
``platoon`` fields) raises :class:`~safeplatoon.config.ConfigError` with one line naming the
field, at simulator construction, i.e. before any step; :func:`check_drivers` runs it alone.
"""

from __future__ import annotations

import hashlib

import torch
from torch import Tensor

from ..config import Config, ConfigError, PlatoonConfig
from ..config.drivers import DriversConfig, FVDRanges, IDMRanges, OVMRanges
from .models import MODEL_KINDS, PARAM_FIELDS, CarFollowingParams, build_params, default_values

# (model, parameter) -> column of the uniform draw; column 0 picks the model
_RANGED: dict[str, tuple[str, ...]] = {
    "fvd": tuple(FVDRanges.model_fields),
    "ovm": tuple(k for k in OVMRanges.model_fields if k != "emergency_braking"),
    "idm": tuple(IDMRanges.model_fields),
}
COLUMNS: dict[tuple[str, str], int] = {}
for _m in MODEL_KINDS:
    for _f in _RANGED[_m]:
        COLUMNS[(_m, _f)] = 1 + len(COLUMNS)
N_COLS = 1 + len(COLUMNS)


def derive_seed(seed: int, stream: str, index: int = 0) -> int:
    """A 63-bit seed for ``(seed, stream, index)`` (independent streams from one config seed)."""
    h = hashlib.blake2b(f"safeplatoon:{stream}:{int(seed)}:{int(index)}".encode(), digest_size=8)
    return int.from_bytes(h.digest(), "little") & (2**63 - 1)


def population_models(d: DriversConfig) -> list[str]:
    """The models a drawn population picks from (uniformly, per vehicle)."""
    if d.population == "heterogeneous":
        return [d.heterogeneous_model]
    if d.population == "mixed":
        return list(d.mixed_models)
    if d.population == "holdout":
        return ["idm"]
    raise ValueError(f"population {d.population!r} draws nothing")


def population_ranges(d: DriversConfig, model: str) -> FVDRanges | OVMRanges | IDMRanges:
    """The parameter ranges of ``model`` in population ``d.population``."""
    if d.population == "holdout":
        return d.holdout_idm
    return {"fvd": d.fvd, "ovm": d.ovm, "idm": d.idm}[model]


def check_drivers(d: DriversConfig, pc: PlatoonConfig) -> None:
    """Checks across sections; raises :class:`ConfigError` (one line naming the field)."""
    if d.population == "noisy" and pc.hdv_noise_std > 0:
        raise ConfigError(
            "field 'platoon.hdv_noise_std': population 'noisy' sets the HDV noise from "
            f"drivers.noise_std; leave platoon.hdv_noise_std at 0 (got {pc.hdv_noise_std})"
        )
    if not d.drawn:
        return
    if pc.hdv_params:
        raise ConfigError(
            f"field 'platoon.hdv_params': population {d.population!r} draws every HDV's parameters; "
            "per-HDV overrides are only allowed with populations paper and noisy"
        )
    v = pc.v_star
    for model in population_models(d):
        r = population_ranges(d, model)
        sec = "holdout_idm" if d.population == "holdout" else model
        if isinstance(r, FVDRanges) and r.v_max[0] <= v:
            raise ConfigError(
                f"field 'drivers.{sec}.v_max': lower bound {r.v_max[0]} must exceed platoon.v_star = {v} "
                "(the drawn drivers need an equilibrium at v*)"
            )
        if isinstance(r, IDMRanges) and r.v0[0] <= v:
            raise ConfigError(
                f"field 'drivers.{sec}.v0': lower bound {r.v0[0]} must exceed platoon.v_star = {v} "
                "(the drawn drivers need an equilibrium at v*)"
            )


def draw_params(
    d: DriversConfig, pc: PlatoonConfig, batch: int, generator: torch.Generator, dtype: torch.dtype
) -> CarFollowingParams:
    """One draw of ``(B, n)`` parameters for a drawn population (one ``torch.rand`` call)."""
    n = pc.n
    models = population_models(d)
    U = torch.rand((batch, n, N_COLS), generator=generator, dtype=torch.float64)
    pick = (U[..., 0] * len(models)).floor().long().clamp_max(len(models) - 1)
    allowed = torch.tensor([MODEL_KINDS.index(m) for m in models], dtype=torch.long)
    is_cav = torch.zeros(n, dtype=torch.bool)
    is_cav[torch.tensor(pc.cavs, dtype=torch.long) - 1] = True
    kind = torch.where(is_cav, allowed[0], allowed[pick])
    values: dict[str, Tensor] = {}
    for f in PARAM_FIELDS:
        out = torch.full((batch, n), default_values(models[0])[f], dtype=torch.float64)
        for m in models:  # at most three models, each on the whole batch, selected by mask
            r = population_ranges(d, m)
            if f in _RANGED[m]:
                lo, hi = getattr(r, f)
                cand = lo + (hi - lo) * U[..., COLUMNS[(m, f)]]
            elif f == "emergency_braking" and m == "ovm":
                cand = torch.full((batch, n), float(d.ovm.emergency_braking), dtype=torch.float64)
            else:
                cand = torch.full((batch, n), default_values(m)[f], dtype=torch.float64)
            out = torch.where((kind == MODEL_KINDS.index(m)) & ~is_cav, cand, out)
        values[f] = out.to(dtype)
    noise = torch.full((n,), float(pc.hdv_noise_std), dtype=dtype).expand(batch, n).clone()
    return CarFollowingParams(kind=kind, values=values, noise_std=noise)


def build_hdv_params(
    d: DriversConfig | None,
    pc: PlatoonConfig,
    batch: int,
    *,
    seed: int = 0,
    draw: int = 0,
    dtype: torch.dtype = torch.float64,
) -> CarFollowingParams:
    """The simulator's HDV parameters for population ``d`` (``None`` = ``paper``).

    ``paper``: :func:`~safeplatoon.platoon.models.build_params` exactly as before (``(n,)`` tensors, no
    random numbers). ``noisy``: the same with ``drivers.noise_std`` as ``platoon.hdv_noise_std``.
    Drawn populations: draw number ``draw`` with its own generator (module docstring).
    """
    if d is None or d.population == "paper":
        return build_params(pc, dtype)
    check_drivers(d, pc)
    if d.population == "noisy":
        return build_params(pc.model_copy(update={"hdv_noise_std": d.noise_std}), dtype)
    g = torch.Generator().manual_seed(derive_seed(seed, "drivers", draw))
    return draw_params(d, pc, batch, g, dtype)


def select_rows(mask: Tensor, new: CarFollowingParams, old: CarFollowingParams) -> CarFollowingParams:
    """``new`` on the environments where ``mask (B,)`` is True, ``old`` elsewhere (both ``(B, n)``)."""
    m = mask[:, None]
    return CarFollowingParams(
        kind=torch.where(m, new.kind, old.kind),
        values={k: torch.where(m, new.values[k], old.values[k]) for k in new.values},
        noise_std=torch.where(m, new.noise_std, old.noise_std),
    )


def check_config(cfg: Config) -> None:
    """:func:`check_drivers` on a whole config: what a command calls right after building it,
    so that a bad combination is refused before any work (the simulator calls it again)."""
    check_drivers(cfg.drivers, cfg.platoon)
