"""Randomized safety-critical episodes for several controllers (``safeplatoon stress``, issue 11).

Every episode ``i = 0..N-1`` draws its disturbance from the ``stress`` config section
(:class:`~safeplatoon.config.StressConfig`): which scenario (brake or irrational HDV), which
vehicle, magnitude, duration and onset, from one generator seeded by ``(seed, "stress")``. All
controllers run in **one** batched simulation: the batch is ``C`` blocks of the same ``N``
episodes (:class:`~safeplatoon.evaluation.stacked.StackedController`), and the simulator draws
the drivers, HDV noise and V2V imperfections for one block and repeats them
(``replicas = C``), so episode ``i`` meets exactly the same drivers, noise and disturbance under
every controller; a controller compared with itself gives identical rows.

Under ``backend: sumo`` (``--backend sumo``, issue 14) each controller runs the same ``N``
episodes in a run of its own (:func:`~safeplatoon.backends.dispatch.run_backend`, split across
``sumo.workers`` Ray tasks when above 1): SUMO episode ``i`` depends only on ``(cfg, seed, i)``
(drivers, SUMO ``--seed``, V2V draws: :mod:`safeplatoon.backends.sumo`), so episode ``i`` again
meets the same drivers, driver imperfection and disturbance under every controller. The coverage
of a conformal bound is then scored after the run from the recorded trajectory
(:func:`trajectory_coverage`: the same scores as the native per-step probe, over the steps SUMO
simulated).

Per controller (:class:`StressResult`, :meth:`StressResult.summary`):

- ``collision``: some vehicle at or behind the first CAV has ``s <= 0`` (paper Definition 2);
- ``violation``: some vehicle at or behind the first CAV has ``h = s - tau v < 0`` at some step,
  up to the rounding tolerance :data:`~safeplatoon.evaluation.claims.H_TOL` (``h < -1e-9 m``);
- ``relaxed``: the layer relaxed some CAV constraint at some step (``relaxed_steps > 0``);
- rates with Wilson intervals (:func:`wilson_interval`), the mean time headway and AAVE with
  seeded percentile-bootstrap intervals (:func:`bootstrap_ci`);
- for a controller that applies a conformal bound (coop-cp): ``threshold_C`` and ``coverage``,
  the fraction of (step, CAV) pairs whose true neighbour accelerations all lie within ``C`` of
  the prediction (the score ``R <= C`` of paper Sec. III-C.2, scored on the simulator's truth),
  over the steps before any collision of that episode.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from ..backends.dispatch import run_backend
from ..config import Config, ConfigError, StressConfig
from ..conformal.predictor import ConformalPredictor
from ..conformal.threshold import nonconformity_scores, window_gather
from ..controllers import Controller
from ..distributed import ray_session  # imports Ray only when a session starts
from ..plotting import Rate, draw_rates
from ..population import derive_seed
from ..rollout import RunResult, Trajectory, run
from ..scenarios import HeadCommand, Scenario
from ..simulator import PlatoonState
from ..view import CAVView, Layout, make_view
from .claims import H_TOL
from .stacked import StackedController

KIND_BRAKE, KIND_ACCEL = 0, 1
KIND_NAMES = {KIND_BRAKE: "brake", KIND_ACCEL: "hdv-accel"}


# ----------------------------------------------------------------------------- statistics
def _z(level: float) -> float:
    return statistics.NormalDist().inv_cdf(1.0 - (1.0 - level) / 2.0)


def wilson_interval(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion ``k / n`` at ``level`` (Wilson 1927):
    ``(p + z^2/2n +- z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n)``, clipped to ``[0, 1]``."""
    if n < 1 or not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n and n >= 1, got k={k}, n={n}")
    z = _z(level)
    p = k / n
    den = 1.0 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    lo = 0.0 if k == 0 else max(0.0, mid - half)  # exact ends (no rounding past p = 0 or 1)
    hi = 1.0 if k == n else min(1.0, mid + half)
    return lo, hi


def bootstrap_ci(
    x: Tensor, level: float = 0.95, resamples: int = 1000, *, seed: int = 0
) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of ``x (N,)``: ``resamples`` resamples with
    replacement from a generator seeded with ``seed`` (the same seed gives the same interval)."""
    x = x.reshape(-1).to(torch.float64)
    N = x.numel()
    if N == 0:
        raise ValueError("bootstrap of an empty sample")
    g = torch.Generator().manual_seed(int(seed))
    means = torch.empty(resamples, dtype=torch.float64)
    chunk = max(1, 4_000_000 // N)
    for lo in range(0, resamples, chunk):
        hi = min(resamples, lo + chunk)
        idx = torch.randint(0, N, (hi - lo, N), generator=g)
        means[lo:hi] = x[idx].mean(dim=1)
    q = torch.tensor([(1 - level) / 2, 1 - (1 - level) / 2], dtype=torch.float64)
    lo_q, hi_q = torch.quantile(means, q).tolist()
    return float(lo_q), float(hi_q)


# ----------------------------------------------------------------------------- episodes
@dataclass(frozen=True)
class Episodes:
    """The drawn disturbances of ``N`` episodes, each ``(N,)``: ``kind`` (0 brake, 1 hdv-accel),
    ``vehicle`` (0 = the head), ``magnitude`` (m/s^2), ``duration`` and ``onset`` (s)."""

    kind: Tensor
    vehicle: Tensor
    magnitude: Tensor
    duration: Tensor
    onset: Tensor

    @property
    def N(self) -> int:
        return int(self.kind.numel())

    def repeat(self, times: int) -> Episodes:
        return Episodes(*(t.repeat(times) for t in (self.kind, self.vehicle, self.magnitude,
                                                     self.duration, self.onset)))


def accel_vehicles(sc: StressConfig, cfg: Config) -> list[int]:
    """The HDVs that may turn irrational: ``stress.accel_vehicles``, else every HDV behind the
    first CAV."""
    pc = cfg.platoon
    if sc.accel_vehicles is not None:
        return list(sc.accel_vehicles)
    return [i for i in pc.hdvs if i > pc.first_cav]


def check_stress(cfg: Config) -> None:
    """Checks of the ``stress`` section against the platoon: one :class:`ConfigError` line."""
    sc, pc = cfg.stress, cfg.platoon
    if not pc.cavs:
        raise ConfigError("field 'platoon.cavs': stress needs at least one CAV")
    bad = [i for i in sc.brake_vehicles if not 0 <= i <= pc.n]
    if bad:
        raise ConfigError(f"field 'stress.brake_vehicles': {bad} outside 0..{pc.n}")
    acc = accel_vehicles(sc, cfg)
    if sc.scenario != "brake":
        if not acc:
            raise ConfigError(
                "field 'stress.accel_vehicles': the platoon has no HDV behind the first CAV; name some"
            )
        badh = [i for i in acc if i not in pc.hdvs]
        if badh:
            raise ConfigError(f"field 'stress.accel_vehicles': {badh} are not HDVs; allowed: {pc.hdvs}")


def draw_episodes(cfg: Config, N: int, seed: int) -> Episodes:
    """``N`` episodes from one ``torch.rand((N, 5))`` of a generator seeded by
    ``derive_seed(seed, "stress")``: episode ``i`` depends on ``(seed, i)`` only (columns: kind,
    magnitude, duration, onset, vehicle)."""
    sc = cfg.stress
    g = torch.Generator().manual_seed(derive_seed(seed, "stress"))
    U = torch.rand((N, 5), generator=g, dtype=torch.float64)
    if sc.scenario == "brake":
        kind = torch.full((N,), KIND_BRAKE, dtype=torch.long)
    elif sc.scenario == "hdv-accel":
        kind = torch.full((N,), KIND_ACCEL, dtype=torch.long)
    else:
        kind = (U[:, 0] >= 0.5).long()
    is_b = kind == KIND_BRAKE

    def lerp(r: tuple[float, float], u: Tensor) -> Tensor:
        return r[0] + (r[1] - r[0]) * u

    def pick(options: list[int], u: Tensor) -> Tensor:
        opts = torch.tensor(options or [0], dtype=torch.long)
        return opts[(u * len(opts)).floor().long().clamp_max(len(opts) - 1)]

    mag = torch.where(is_b, lerp(sc.brake_magnitude, U[:, 1]), lerp(sc.accel_magnitude, U[:, 1]))
    dur = torch.where(is_b, lerp(sc.brake_duration, U[:, 2]), lerp(sc.accel_duration, U[:, 2]))
    onset = lerp(sc.onset, U[:, 3])
    acc = accel_vehicles(sc, cfg) if sc.scenario != "brake" else []
    veh = torch.where(is_b, pick(sc.brake_vehicles, U[:, 4]), pick(acc, U[:, 4]))
    return Episodes(kind, veh, mag, dur, onset)


class StressScenario(Scenario):
    """Per-environment scenario 1 or 2 (:class:`~safeplatoon.scenarios.Scenario` with the kind
    and the disturbed vehicle per environment).

    ``kind == brake``: vehicle 0 brakes through :meth:`head`, a follower through
    :meth:`override`, both with :meth:`Scenario.brake_profile` (``-a`` for ``d`` s, then ``+a``
    for ``d`` s back to at most ``v*``). ``kind == hdv-accel``: the follower accelerates at
    ``+a`` for ``d`` s from the onset, ignoring its model (paper scenario 2).

    ``per_env_fields``: the ``(B,)`` attributes beyond magnitude, duration and start that one
    environment's row of the scenario keeps (:func:`safeplatoon.backends.sumo.scenario_row`)."""

    per_env_fields = ("kind", "veh", "_head_brakes", "_follower", "_is_brake")

    def __init__(self, cfg: Config, episodes: Episodes, dtype: torch.dtype = torch.float64) -> None:
        super().__init__(
            "brake", cfg.platoon, episodes.N,
            magnitude=episodes.magnitude, duration=episodes.duration, start=episodes.onset, dtype=dtype,
        )
        self.kind = episodes.kind.clone()
        self.veh = episodes.vehicle.clone()
        self._head_brakes = (self.kind == KIND_BRAKE) & (self.veh == 0)
        self._follower = self.veh.clamp_min(1)  # the column an override writes (unused where off)
        self._is_brake = self.kind == KIND_BRAKE

    def head(self, k: int, v0: Tensor) -> HeadCommand:
        t = k * self.p.dt
        a = self.brake_profile(t, v0)
        return HeadCommand("accel", torch.where(self._head_brakes, a, torch.zeros_like(a)))

    def override(self, k: int, v: Tensor) -> tuple[Tensor, Tensor, Tensor]:  # type: ignore[override]
        t = k * self.p.dt
        s0, d = self.start, self.duration
        vb = v.gather(1, self._follower[:, None])[:, 0]
        brake_on = self._is_brake & (self.veh > 0) & self._window(t, s0, s0 + 2 * d)
        accel_on = ~self._is_brake & self._window(t, s0, s0 + d)
        acc = torch.where(self._is_brake, self.brake_profile(t, vb), self.magnitude)
        return self._follower, brake_on | accel_on, acc


# ----------------------------------------------------------------------------- coverage
def conformal_predictor_of(ctrl: Controller) -> ConformalPredictor | None:
    """The calibrated predictor whose bound ``C`` the controller's layer applies (coop-cp), or
    ``None`` (no layer, or a layer without the conformal margin)."""
    head = getattr(ctrl, "head", None)  # PolicyController (learned methods)
    if head is not None:
        pred, mode = getattr(head, "predictor", None), getattr(head, "mode", None)
    else:  # SafeController (a car-following controller behind a layer)
        layer = getattr(ctrl, "layer", None)
        pred, mode = getattr(ctrl, "predictor", None), getattr(layer, "mode", None)
    return pred if mode == "coop-cp" and isinstance(pred, ConformalPredictor) else None


class CoverageProbe:
    """A controller that also scores ``predictor``'s bound: at every step the predictor's ``a_hat``
    of the accelerations applied from this step to the next and its bound ``C``, then
    (:meth:`observe`, with the true next state) whether ``R <= C`` for every CAV. Steps from an
    episode's first collision on are not scored (vehicles overlap; the calibration data drops them
    too).

    ``predictor`` is asked through ``predict_static`` (the calibrated ``C``; stateless, so it may
    be the controller's own predictor) unless ``adaptive``: then through ``predict``, whose ACI
    state advances once per step, so it must be a predictor object of its own."""

    def __init__(
        self, inner: Controller, predictor: ConformalPredictor, layout: Layout, *, adaptive: bool = False
    ) -> None:
        self.inner, self.pred, self.layout, self.adaptive = inner, predictor, layout, adaptive
        self.name = inner.name
        self.reset(1)

    def reset(self, batch_size: int) -> None:
        self.inner.reset(batch_size)
        if self.adaptive:
            self.pred.reset(batch_size)
        self.covered = torch.zeros(batch_size, dtype=torch.long)
        self.scored = torch.zeros(batch_size, dtype=torch.long)
        self.bound_sum = torch.zeros(batch_size, dtype=torch.float64)
        self._alive = torch.ones(batch_size, dtype=torch.bool)
        self._a_hat: Tensor | None = None
        self._C: Tensor | None = None

    def act(self, view: CAVView) -> Tensor:
        p = self.pred.predict(view) if self.adaptive else self.pred.predict_static(view)
        self._a_hat, self._C = p.a_hat, p.bound
        return self.inner.act(view)

    def observe(self, new: PlatoonState) -> None:
        if self._a_hat is None or self._C is None:
            return
        self.score(self._a_hat, self._C, new, self._alive)
        self._alive &= (new.s > 0).all(dim=1)
        self._a_hat = self._C = None

    def score(self, a_hat: Tensor, C: Tensor, new: PlatoonState, live: Tensor) -> None:
        """Add one step: ``R <= C`` per CAV (``R`` of the true ``new.a`` against ``a_hat``),
        counted where ``live (B,)``."""
        truth = window_gather(self.layout, new.a)
        R = nonconformity_scores(truth, a_hat, self.layout)  # (B, m)
        ok = (R <= C).sum(dim=1)
        m = R.shape[1]
        zero = torch.zeros_like(ok)
        self.covered += torch.where(live, ok, zero)
        self.scored += torch.where(live, torch.full_like(ok, m), zero)
        self.bound_sum += torch.where(live, C.sum(dim=1).to(torch.float64), 0.0)

    def stats(self) -> dict[str, Tensor]:
        return self.inner.stats()


class _Idle:
    """The inner controller of a probe that only scores a recorded run (never asked to act)."""

    name = "recorded"

    def reset(self, batch_size: int) -> None:
        pass

    def act(self, view: CAVView) -> Tensor:  # pragma: no cover - never called
        raise RuntimeError("a recorded run is scored, not driven")

    def stats(self) -> dict[str, Tensor]:
        return {}


def trajectory_coverage(
    traj: Trajectory, predictor: ConformalPredictor, layout: Layout, *, steps_run: Tensor | None = None
) -> CoverageProbe:
    """The scores of :class:`CoverageProbe` computed after the run, from a recorded trajectory
    (for a backend without the per-step observer, e.g. SUMO). Step ``k``: the predictor's
    ``predict_static`` on the view the CAVs had (the observed state ``obs_*`` where the V2V filter
    acted, else the true state ``(s[k], v[k], a[k-1])``, ``a = 0`` at ``k = 0`` as at a reset)
    against the true accelerations ``a[k]`` applied from ``k`` to ``k + 1``; the same scoring and
    stop at the first collision (``s <= 0`` in the state after a step) as the probe.
    ``steps_run (B,)``: the steps each environment simulated (the SUMO metric ``episode_steps``;
    later steps of a recording are padding and not scored). Returns the probe with its counts."""
    probe = CoverageProbe(_Idle(), predictor, layout)  # type: ignore[arg-type]
    T, B = traj.s.shape[0], traj.s.shape[1]
    probe.reset(B)
    s_next = torch.cat([traj.s[1:], traj.final_s[None]])
    v_next = torch.cat([traj.v[1:], traj.final_v[None]])
    alive = torch.ones(B, dtype=torch.bool)
    with torch.no_grad():
        for k in range(T):
            if traj.obs_s is not None and traj.obs_v is not None and traj.obs_a is not None:
                seen = PlatoonState(traj.obs_s[k], traj.obs_v[k], traj.obs_a[k], k)
            else:
                a_k = traj.a[k - 1] if k > 0 else torch.zeros_like(traj.v[0])
                seen = PlatoonState(traj.s[k], traj.v[k], a_k, k)
            p = predictor.predict_static(make_view(layout, seen, traj.dt))
            live = alive if steps_run is None else alive & (k < steps_run)
            new = PlatoonState(s_next[k], v_next[k], traj.a[k], k + 1)
            probe.score(p.a_hat, p.bound, new, live)
            alive &= (new.s > 0).all(dim=1)
    return probe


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
    behind its layer: the behaviour the bound is deployed with) under ``cfg``'s scenario and
    drivers: ``envs`` rollouts of ``steps`` steps from seed ``seed``. Returns the coverage
    ``P(R <= C)`` over (step, CAV) pairs, ``n``, the mean bound and the rollouts that collided."""
    probe = CoverageProbe(controller, predictor, Layout.from_config(cfg.platoon), adaptive=adaptive)
    res = run(cfg, probe, batch_size=envs, steps=steps, seed=seed, observer=probe.observe)
    n = int(probe.scored.sum())
    per = probe.covered.to(torch.float64) / probe.scored.clamp_min(1).to(torch.float64)
    return {
        "coverage": int(probe.covered.sum()) / n if n else None,
        "n": n,
        "rollout_sd": float(per.std()) if envs > 1 else 0.0,
        "rollouts": envs,
        "steps": steps,
        "seed": seed,
        "mean_bound": float(probe.bound_sum.sum()) / n if n else None,
        "threshold_C": float(predictor.threshold),
        "eps": float(predictor.eps),
        "adaptive": adaptive,
        "collided_rollouts": int(res.metrics["collision_any_vehicle"].sum()),
    }


# ----------------------------------------------------------------------------- results
@dataclass
class StressResult:
    """Per-episode outcomes of one controller (each ``(N,)``) and its bound, if any."""

    name: str
    collision: Tensor
    violation: Tensor
    relaxed_steps: Tensor
    min_h: Tensor
    min_spacing: Tensor
    avg_time_headway: Tensor
    aave: Tensor
    threshold_C: float | None = None
    covered: Tensor | None = None
    scored: Tensor | None = None

    @property
    def episodes(self) -> int:
        return int(self.collision.numel())

    def summary(self, level: float = 0.95, resamples: int = 1000, seed: int = 0) -> dict[str, Any]:
        """The ``stress.json`` record (module docstring)."""
        N = self.episodes
        out: dict[str, Any] = {"episodes": N}
        for key, ev in (("collision", self.collision), ("violation", self.violation),
                        ("relaxed", self.relaxed_steps > 0)):
            k = int(ev.sum())
            out[f"{key}_rate"] = k / N
            out[f"{key}_ci"] = list(wilson_interval(k, N, level))
        for key, x in (("avg_time_headway", self.avg_time_headway), ("aave", self.aave)):
            out[key] = float(x.mean())
            bseed = derive_seed(seed, f"bootstrap:{key}")
            out[f"{key}_ci"] = list(bootstrap_ci(x, level, resamples, seed=bseed))
        out["min_h_mean"] = float(self.min_h.mean())
        if self.threshold_C is not None and self.covered is not None and self.scored is not None:
            n = int(self.scored.sum())
            out["threshold_C"] = self.threshold_C
            out["coverage"] = int(self.covered.sum()) / n if n else None
            out["coverage_n"] = n
        return out


@dataclass
class StressRun:
    """Everything one stress run produced: the episodes and one result per controller."""

    episodes: Episodes
    results: dict[str, StressResult]
    steps: int
    seconds: float = 0.0

    def to_json(self, sc: StressConfig, seed: int) -> dict[str, Any]:
        return {n: r.summary(sc.confidence, sc.bootstrap, seed) for n, r in self.results.items()}

    def rows(self) -> list[list[Any]]:
        """``stress.csv``: one row per episode and controller (:data:`CSV_COLUMNS`)."""
        ep = self.episodes
        kinds = [KIND_NAMES[int(k)] for k in ep.kind]
        rows: list[list[Any]] = []
        for name, r in self.results.items():
            cov = r.covered.tolist() if r.covered is not None else None
            sco = r.scored.tolist() if r.scored is not None else None
            cols = [r.collision.tolist(), r.violation.tolist(), r.relaxed_steps.tolist(), r.min_h.tolist(),
                    r.min_spacing.tolist(), r.avg_time_headway.tolist(), r.aave.tolist()]
            for i in range(ep.N):
                rows.append([
                    i, name, kinds[i], int(ep.vehicle[i]), f"{float(ep.magnitude[i]):.6f}",
                    f"{float(ep.duration[i]):.6f}", f"{float(ep.onset[i]):.6f}",
                    int(cols[0][i]), int(cols[1][i]), int(cols[2][i]), f"{cols[3][i]:.6f}",
                    f"{cols[4][i]:.6f}", f"{cols[5][i]:.6f}", f"{cols[6][i]:.6f}",
                    "" if cov is None else cov[i], "" if sco is None else sco[i],
                ])
        return rows


CSV_COLUMNS = (
    "episode", "controller", "scenario", "vehicle", "magnitude", "duration", "onset", "collision",
    "violation", "relaxed_steps", "min_h", "min_spacing", "avg_time_headway", "aave",
    "covered_steps", "scored_steps",
)


def stress_run_config(cfg: Config) -> Config:
    """``cfg`` as the stress episodes run it: ``platoon.steps = stress.steps``."""
    return cfg.model_copy(update={"platoon": cfg.platoon.model_copy(update={"steps": cfg.stress.steps})})


def _result(
    name: str, met: Mapping[str, Tensor], relaxed: Tensor, probe: CoverageProbe | None
) -> StressResult:
    """One controller's :class:`StressResult` from its ``(N,)`` metrics and relaxation counts."""
    return StressResult(
        name,
        met["collision"].clone(),
        (met["min_h"] < -H_TOL).clone(),
        relaxed.to(torch.long).clone(),
        met["min_h"].clone(),
        met["min_spacing"].clone(),
        met["avg_time_headway"].clone(),
        met["aave"].clone(),
        threshold_C=None if probe is None else float(probe.pred.threshold),
        covered=None if probe is None else probe.covered.clone(),
        scored=None if probe is None else probe.scored.clone(),
    )


def stress_test(
    cfg: Config, controllers: Mapping[str, Controller], *, seed: int | None = None, progress: bool = True
) -> StressRun:
    """Run ``cfg.stress.episodes`` episodes of every controller in one batched simulation, or
    under ``backend: sumo`` in one run per controller of the same episodes (module docstring).
    ``seed``: of the episodes and the simulator (default ``stress.seed``, else the top-level
    ``seed``)."""
    import time

    check_stress(cfg)
    sc = cfg.stress
    seed = (sc.seed if sc.seed is not None else cfg.seed) if seed is None else seed
    N, C = sc.episodes, len(controllers)
    if C == 0:
        raise ConfigError("field 'controllers': at least one controller")
    eps = draw_episodes(cfg, N, seed)
    if cfg.backend != "native":
        return _stress_per_controller(stress_run_config(cfg), controllers, eps, seed, progress)
    layout = Layout.from_config(cfg.platoon)
    blocks: list[Controller] = []
    probes: dict[str, CoverageProbe] = {}
    for name, ctrl in controllers.items():
        pred = conformal_predictor_of(ctrl)
        if pred is None:
            blocks.append(ctrl)
        else:
            probes[name] = CoverageProbe(ctrl, pred, layout)
            blocks.append(probes[name])  # type: ignore[arg-type]
    stacked = StackedController(blocks, [N] * C)
    cfg = stress_run_config(cfg)
    scen = StressScenario(cfg, eps.repeat(C))
    names = list(controllers)
    offsets = {n: c * N for c, n in enumerate(names)}

    def observer(new: PlatoonState) -> None:
        for n, p in probes.items():
            o = offsets[n]
            p.observe(PlatoonState(new.s[o:o + N], new.v[o:o + N], new.a[o:o + N], new.k))

    t0 = time.perf_counter()
    res = run_backend(
        cfg, stacked, batch_size=N * C, scenario=scen, seed=seed, replicas=C,
        observer=observer if probes else None,
        progress=f"stress {sc.scenario} ({N} episodes x {C} controllers)" if progress else None,
    )
    wall = time.perf_counter() - t0
    met = res.metrics
    relaxed = res.stats.get("relaxed_steps", torch.zeros(N * C, dtype=torch.float64))
    out: dict[str, StressResult] = {}
    for c, name in enumerate(names):
        sl = slice(c * N, (c + 1) * N)
        out[name] = _result(name, {k: v[sl] for k, v in met.items()}, relaxed[sl], probes.get(name))
    return StressRun(eps, out, sc.steps, wall)


def _stress_per_controller(
    cfg: Config, controllers: Mapping[str, Controller], eps: Episodes, seed: int, progress: bool
) -> StressRun:
    """:func:`stress_test` on a backend without replicas or a per-step observer (SUMO): one run of
    the ``N`` episodes per controller, from the same seed and scenario rows; a controller with a
    conformal bound is recorded and scored by :func:`trajectory_coverage`. ``cfg`` has
    ``platoon.steps = stress.steps``."""
    sc, N = cfg.stress, eps.N
    layout = Layout.from_config(cfg.platoon)
    out: dict[str, StressResult] = {}

    def one(name: str, ctrl: Controller) -> None:
        pred = conformal_predictor_of(ctrl)
        res: RunResult = run_backend(
            cfg, ctrl, batch_size=N, scenario=StressScenario(cfg, eps), seed=seed, record=pred is not None,
            progress=f"stress {sc.scenario} ({N} episodes, {name}, {cfg.backend})" if progress else None,
        )
        probe = None
        if pred is not None:
            assert res.trajectory is not None
            steps_run = res.metrics.get("episode_steps")  # SUMO: the steps before its first collision
            probe = trajectory_coverage(res.trajectory, pred, layout, steps_run=steps_run)
        relaxed = res.stats.get("relaxed_steps", torch.zeros(N, dtype=torch.float64))
        out[name] = _result(name, res.metrics, relaxed, probe)

    t0 = time.perf_counter()
    if cfg.sumo.workers > 1:  # one Ray session for every controller's run
        with ray_session(num_cpus=cfg.sumo.workers):
            for name, ctrl in controllers.items():
                one(name, ctrl)
    else:
        for name, ctrl in controllers.items():
            one(name, ctrl)
    return StressRun(eps, out, sc.steps, time.perf_counter() - t0)


def plot_stress(run_: StressRun, title: str, path: str | Path, level: float = 0.95) -> Path:
    """Collision, violation and relaxation rates with their Wilson intervals, per controller."""
    rates: dict[str, dict[str, Rate]] = {}
    for key, get in (("collision", lambda r: r.collision), ("violation", lambda r: r.violation),
                     ("relaxed", lambda r: r.relaxed_steps > 0)):
        rates[key] = {}
        for n, r in run_.results.items():
            k, N = int(get(r).sum()), r.episodes
            lo, hi = wilson_interval(k, N, level)
            rates[key][n] = Rate(k / N, lo, hi)
    return draw_rates(rates, title, path, level=level)


def plot_stress_summary(summary: Mapping[str, Mapping[str, Any]], title: str, path: str | Path,
                        level: float = 0.95) -> Path:
    """:func:`plot_stress` from ``stress.json`` records (rates and their intervals)."""
    rates = {
        key: {n: Rate(s[f"{key}_rate"], *s[f"{key}_ci"]) for n, s in summary.items()}
        for key in ("collision", "violation", "relaxed")
    }
    return draw_rates(rates, title, path, level=level)
