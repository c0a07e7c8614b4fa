"""SUMO backend: the platoon of :mod:`safeplatoon.platoon.simulator` driven by Eclipse SUMO (``libsumo``).

The HDVs are moved by SUMO's own car-following model (``sumo.hdv_model``: IDM, EIDM or Krauss
with its ``sigma``; parameter mapping in :mod:`safeplatoon.config.sumo`); the head
vehicle follows the scenario's disturbance and the CAVs' accelerations are commanded every
step, exactly as in the native simulator. States and collisions are read back from SUMO.

Optional extra: ``pip install 'safeplatoon[sumo]'`` (``libsumo==1.28.0``). ``libsumo`` is only
imported when a SUMO simulation starts (:func:`import_libsumo`); without it the backend is
refused with one line saying how to install it.

One step (``--step-length platoon.dt``, SUMO's default semi-implicit update)
---------------------------------------------------------------------------
- head: acceleration-driven scenarios (brake, sine) ``vehicle.setAcceleration(head, a_0, dt)``
  with ``a_0`` clipped to ``[a_min, a_max]``; velocity-driven ones (training, replay)
  ``vehicle.setSpeed(head, max(v_0, 0))``;
- CAV ``j``: ``vehicle.setAcceleration(j, clip(u_j, a_min, a_max), dt)`` in speed mode 0 (no
  safe-speed or acceleration checks: the commanded acceleration is applied exactly, only
  ``v >= 0`` is enforced);
- a follower the scenario overrides (hdv-accel, a follower that brakes) is commanded the same
  way while the override is on (speed mode 0), and handed back to its model afterwards in speed
  mode 27 (SUMO's default 31 less the flag 4, "regard maximum deceleration": under 31 a vehicle once
  commanded through TraCI has its model's braking clamped at its comfortable ``decel = b``, not
  at ``emergencyDecel``, so its IDM would no longer be ours). Known remaining difference: such
  a released vehicle is then not clamped at ``emergencyDecel`` either (SUMO skips that bound for
  TraCI-influenced vehicles), so it may brake harder than ``-a_min`` where ours clips; vehicles
  never commanded are clamped at ``emergencyDecel`` exactly like ours at ``a_min``;
- every other HDV: SUMO's model, which for IDM is ``v(k+1) = max(0, v + dt a_IDM)`` clipped
  below at ``v - dt emergencyDecel``; then every vehicle moves ``x += dt v(k+1)``.

So with IDM drivers of the same parameters this is the native simulator with
``platoon.integrator: semi-implicit`` (``tests/test_backends_sumo.py`` checks it to 1e-9 in velocity).
SUMO always integrates semi-implicitly, whatever ``platoon.integrator`` says.

States: ``x_i`` = ``getLanePosition`` (front bumper), ``s_i = x_{i-1} - length - x_i``
(bumper to bumper, as ours), ``v_i`` = ``getSpeed``, ``a`` = ``(v(k+1) - v(k)) / dt``.

Episodes and batches
--------------------
libsumo holds one simulation per process, so :func:`run` runs the ``B`` episodes of a batch one
after the other (``libsumo.load`` resets the simulation between them). Episode ``b`` depends on
``(cfg, seed, b)`` only: its drivers and start state are row ``b`` of the native simulator's
(the same population draw as :func:`safeplatoon.loop.rollout.run`), its scenario parameters row
``b`` of the batched scenario, its SUMO ``--seed`` and any random stream of its own (training
head noise, V2V filter) derived from ``(seed, b)``. So a batch can be split across processes
(``envs=``) and the parts joined with :func:`merge_results`, giving the same rows.
The training scenario's head noise therefore differs from the native run's (whose one
generator draws for the whole batch); deterministic scenarios match row for row.

Differences from the native run (documented, not hidden)
--------------------------------------------------------
- An episode ends at its first collision: ``s_i <= 0`` for any follower (our definition) or
  a collision SUMO reports (``--collision.mingap-factor 0``: physical contact;
  ``--collision.action warn``). After a collision SUMO's lane order is stale, so nothing is
  simulated beyond it. Means (time headway, AAVE) then run over the steps simulated; the
  metric ``episode_steps`` (only present with this backend) says how many; a recorded
  trajectory holds the last state frozen (``a = 0``) after it.
- HDV Gaussian acceleration noise (``platoon.hdv_noise_std``, population ``noisy``) is not
  SUMO's; such configs are refused (use Krauss's ``sumo.sigma`` for SUMO's driver imperfection).
"""

from __future__ import annotations

import copy
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Sequence
from importlib import resources
from pathlib import Path
from types import ModuleType
from typing import Any

import torch
from torch import Tensor

from ..config import Config, ConfigError
from ..config.sumo import SUMO_MODEL_NAMES, SumoConfig
from ..loop.controllers import Controller
from ..loop.observation import make_observation_filter
from ..loop.rollout import RunResult, closed_loop, join_trajectories
from ..platoon.models import CarFollowingParams
from ..platoon.population import derive_seed
from ..platoon.scenarios import Scenario, make_scenario
from ..platoon.simulator import PlatoonSimulator, PlatoonState
from ..runtime.progress import progress_bar

LIBSUMO_VERSION = "1.28.0"
INSTALL_HINT = (
    "field 'backend': 'sumo' needs the optional extra, install it with "
    f"pip install 'safeplatoon[sumo]' (libsumo=={LIBSUMO_VERSION})"
)
EDGE = "road"  # the committed network's one edge (lane "road_0")
SPEED_MODE_RELEASED = 27  # SUMO's default 31 less the flag 4 (regard max decel): module docstring


class SumoUnavailable(ConfigError):
    """``libsumo`` cannot be imported; ``str(err)`` is the one-line install hint."""


def import_libsumo() -> ModuleType:
    """``libsumo``, or :class:`SumoUnavailable` (one line: how to install the extra)."""
    try:
        import libsumo
    except ImportError:
        raise SumoUnavailable(INSTALL_HINT) from None
    return libsumo


def net_file(sc: SumoConfig) -> Path:
    """The network: ``sumo.net_file`` or the committed straight lane (``data/sumo/net.xml``)."""
    if sc.net_file is not None:
        return Path(sc.net_file)
    return Path(str(resources.files("safeplatoon") / "data" / "sumo" / "net.xml"))


def lane_length(path: Path) -> float:
    """Length (m) of lane ``road_0`` of the network; refuses a file without it (one line)."""
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as exc:
        raise ConfigError(f"field 'sumo.net_file': cannot read network {str(path)!r}: {exc}") from None
    for lane in root.iter("lane"):
        if lane.get("id") == f"{EDGE}_0":
            return float(lane.get("length", "nan"))
    raise ConfigError(f"field 'sumo.net_file': {str(path)!r} has no lane '{EDGE}_0' (edge '{EDGE}')")


def check_sumo_config(cfg: Config) -> None:
    """What the SUMO backend refuses, before any work (one :class:`ConfigError` line each)."""
    pc = cfg.platoon
    if pc.hdv_noise_std > 0 or any((p.noise_std or 0) > 0 for p in pc.hdv_params.values()):
        raise ConfigError(
            "field 'platoon.hdv_noise_std': the SUMO backend has no Gaussian HDV acceleration noise; "
            "set it to 0 (SUMO's driver imperfection: sumo.hdv_model krauss with sumo.sigma)"
        )
    if cfg.drivers.population == "noisy":
        raise ConfigError(
            "field 'drivers.population': 'noisy' adds Gaussian acceleration noise, which the SUMO backend "
            "does not have; allowed with sumo: paper, heterogeneous, mixed, holdout"
        )
    length = lane_length(net_file(cfg.sumo))
    need = _platoon_extent(cfg) + pc.steps * pc.dt * pc.v_star
    if need > length:
        raise ConfigError(
            f"field 'platoon.steps': {pc.steps} steps at v* = {pc.v_star} m/s need about {need:.0f} m "
            "of lane; "
            f"the SUMO network's lane is {length:.0f} m (sumo.net_file)"
        )


def _platoon_extent(cfg: Config) -> float:
    """Lane (m) the start state needs: margin + n spacings (at most 2 s*) + n+1 lengths."""
    pc, sc = cfg.platoon, cfg.sumo
    return sc.start_margin + pc.n * 2.0 * pc.s_star + (pc.n + 1) * sc.vehicle_length


# ----------------------------------------------------------------------------- vehicle types
def _fmt(x: float) -> str:
    return repr(float(x))  # shortest round-trip decimal: SUMO parses back the same double


def hdv_type(values: dict[str, float], cfg: Config) -> dict[str, str]:
    """``vType`` attributes of one HDV from its IDM fields (mapping: :mod:`.sumo_config`)."""
    sc, pc = cfg.sumo, cfg.platoon
    b = values["b"]
    emergency = sc.emergency_decel if sc.emergency_decel is not None else -pc.a_min
    attrs = {
        "carFollowModel": SUMO_MODEL_NAMES[sc.hdv_model],
        "length": _fmt(sc.vehicle_length),
        "minGap": _fmt(values["s0"]),
        "maxSpeed": _fmt(values["v0"]),
        "desiredMaxSpeed": _fmt(values["v0"]),
        "speedFactor": "1",
        "speedDev": "0",
        "accel": _fmt(values["a"]),
        "decel": _fmt(b),
        "apparentDecel": _fmt(b),
        "emergencyDecel": _fmt(max(b, emergency)),
        "tau": _fmt(values["T"]),
        "sigma": _fmt(sc.sigma if sc.hdv_model == "krauss" else 0.0),
    }
    if sc.hdv_model in ("idm", "eidm"):
        attrs["delta"] = _fmt(values["delta"])
        attrs["stepping"] = _fmt(pc.dt)
    attrs |= {k: _fmt(v) for k, v in sc.hdv_type_params.items()}
    return attrs


def commanded_type(cfg: Config, max_speed: float) -> dict[str, str]:
    """``vType`` of the head and the CAVs (commanded every step in speed mode 0)."""
    pc = cfg.platoon
    bound = _fmt(max(pc.a_max, -pc.a_min))
    return {
        "length": _fmt(cfg.sumo.vehicle_length), "minGap": "0", "maxSpeed": _fmt(max_speed),
        "speedFactor": "1", "speedDev": "0", "accel": bound, "decel": bound,
        "apparentDecel": bound, "emergencyDecel": bound, "sigma": "0",
    }


def params_row(p: CarFollowingParams, b: int) -> list[dict[str, float]]:
    """Parameters of environment ``b`` per follower column (``(n,)`` or ``(B, n)`` tensors)."""
    vals = {k: (t[b] if t.ndim == 2 else t).tolist() for k, t in p.values.items()}
    n = len(next(iter(vals.values())))
    return [{k: float(v[i]) for k, v in vals.items()} for i in range(n)]


def routes_xml(cfg: Config, hdv_values: list[dict[str, float]], s: Sequence[float], v: Sequence[float],
               max_speed: float) -> str:
    """The route file of one episode: vehicle types and every vehicle at its start state."""
    pc, sc = cfg.platoon, cfg.sumo
    root = ET.Element("routes")
    ET.SubElement(root, "vType", {"id": "commanded", **commanded_type(cfg, max_speed)})
    for i in pc.hdvs:
        ET.SubElement(root, "vType", {"id": f"hdv{i}", **hdv_type(hdv_values[i - 1], cfg)})
    ET.SubElement(root, "route", {"id": "r", "edges": EDGE})
    # front-bumper positions: the last vehicle's rear at start_margin
    x = [0.0] * (pc.n + 1)
    x[pc.n] = sc.start_margin + sc.vehicle_length
    for i in range(pc.n, 0, -1):
        x[i - 1] = x[i] + float(s[i - 1]) + sc.vehicle_length
    for i in range(pc.n + 1):
        typ = f"hdv{i}" if i in pc.hdvs else "commanded"
        ET.SubElement(root, "vehicle", {
            "id": f"v{i}", "type": typ, "route": "r", "depart": "0", "departLane": "0",
            "departPos": _fmt(x[i]), "departSpeed": _fmt(v[i]), "insertionChecks": "none",
        })
    return ET.tostring(root, encoding="unicode")


# ----------------------------------------------------------------------------- one simulation
class SumoPlatoon:
    """One SUMO simulation holding one platoon (libsumo: one simulation per process).

    :meth:`begin` (re)loads the simulation with an episode's drivers and start state;
    :meth:`step` mirrors :meth:`safeplatoon.platoon.simulator.PlatoonSimulator.step` for ``B = 1``.
    Use as a context manager (or call :meth:`close`).
    """

    def __init__(self, cfg: Config) -> None:
        check_sumo_config(cfg)
        self.ls = import_libsumo()
        self.cfg = cfg
        self.pc = cfg.platoon
        self.net = net_file(cfg.sumo)
        self.length = lane_length(self.net)
        self.max_speed = float(self._lane_speed())
        self.dtype = torch.float64 if self.pc.dtype == "float64" else torch.float32
        self.ids = [f"v{i}" for i in range(self.pc.n + 1)]
        self._tmp = tempfile.TemporaryDirectory(prefix="safeplatoon-sumo-")
        self._routes = Path(self._tmp.name) / "episode.rou.xml"
        self._overridden: set[int] = set()
        self.collided = False
        self.sumo_collision = False
        self.state: PlatoonState | None = None

    def _lane_speed(self) -> float:
        for lane in ET.parse(self.net).getroot().iter("lane"):
            if lane.get("id") == f"{EDGE}_0":
                return float(lane.get("speed", "100"))
        return 100.0

    def __enter__(self) -> SumoPlatoon:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self.ls.simulation.isLoaded():
            self.ls.close()
        self._tmp.cleanup()

    def _args(self, sumo_seed: int) -> list[str]:
        return [
            "-n", str(self.net), "-r", str(self._routes), "--step-length", _fmt(self.pc.dt),
            "--collision.mingap-factor", "0", "--collision.action", "warn",
            "--seed", str(sumo_seed), "--no-step-log", "true", "--no-warnings", "true",
            "--duration-log.disable", "true",
        ]

    def begin(self, hdv_values: list[dict[str, float]], s: Tensor, v: Tensor, sumo_seed: int) -> PlatoonState:
        """Load the episode (start state ``s (n,)``, ``v (n+1,)``) and insert every vehicle."""
        self._routes.write_text(routes_xml(self.cfg, hdv_values, s.tolist(), v.tolist(), self.max_speed))
        args = self._args(sumo_seed)
        if self.ls.simulation.isLoaded():
            self.ls.load(args)
        else:
            self.ls.start(["sumo", *args])
        self.ls.simulationStep()  # inserts the vehicles (depart 0) at their start state, unmoved
        for i in [0, *self.pc.cavs]:
            self.ls.vehicle.setSpeedMode(self.ids[i], 0)
        self._overridden.clear()
        self.collided = self.sumo_collision = False
        s_r, v_r = self._read()
        self.state = PlatoonState(s_r, v_r, torch.zeros_like(v_r), 0)
        return self.state

    def _read(self) -> tuple[Tensor, Tensor]:
        veh = self.ls.vehicle
        ids = self.ids
        if len(veh.getIDList()) != len(ids):
            raise ConfigError(
                f"field 'sumo.net_file': a vehicle left the network (lane of {self.length:.0f} m ended); "
                "shorten platoon.steps or use a longer lane"
            )
        x = torch.tensor([veh.getLanePosition(i) for i in ids], dtype=torch.float64)
        v = torch.tensor([veh.getSpeed(i) for i in ids], dtype=torch.float64)
        s = x[:-1] - self.cfg.sumo.vehicle_length - x[1:]
        return s[None].to(self.dtype), v[None].to(self.dtype)

    def _command(self, i: int, a: float) -> None:
        self.ls.vehicle.setAcceleration(self.ids[i], a, self.pc.dt)

    def step(self, u_cav: Tensor, scenario: Scenario) -> PlatoonState:
        """One SUMO step with CAV accelerations ``u_cav (1, m)`` (column order = ``cfg.cavs``)."""
        st = self.state
        assert st is not None, "begin() first"
        pc = self.pc
        if u_cav.shape != (1, len(pc.cavs)):
            raise ValueError(f"u_cav has shape {tuple(u_cav.shape)}, expected (1, {len(pc.cavs)})")
        head = scenario.head(st.k, st.v[:, 0])
        if head.mode == "accel":
            self._command(0, float(head.value[0].clamp(pc.a_min, pc.a_max)))
        else:
            self.ls.vehicle.setSpeed(self.ids[0], max(float(head.value[0]), 0.0))
        for i, u in zip(pc.cavs, u_cav[0].clamp(pc.a_min, pc.a_max).tolist(), strict=True):
            self._command(i, u)
        ov = scenario.override(st.k, st.v)
        if ov is not None:
            veh_, on, acc = ov
            veh = int(veh_)  # an int, or the (1,) per-environment vehicle of a batched scenario's row
            if bool(on[0]):
                if veh not in self._overridden and veh not in pc.cavs:
                    self.ls.vehicle.setSpeedMode(self.ids[veh], 0)
                    self._overridden.add(veh)
                self._command(veh, float(acc[0].clamp(pc.a_min, pc.a_max)))
            elif veh in self._overridden:
                self.ls.vehicle.setSpeedMode(self.ids[veh], SPEED_MODE_RELEASED)
                self._overridden.discard(veh)
        self.ls.simulationStep()
        self.sumo_collision = self.ls.simulation.getCollidingVehiclesNumber() > 0
        s, v = self._read()
        self.collided = self.sumo_collision or bool((s <= 0).any())
        self.state = PlatoonState(s, v, (v - st.v) / pc.dt, st.k + 1)
        return self.state


# ----------------------------------------------------------------------------- batched runs
def scenario_row(scen: Scenario, b: int, seed: int) -> Scenario:
    """Environment ``b`` of a batched scenario as a ``B = 1`` scenario; its own random stream
    (training head noise) is seeded by ``(seed, b)``. Besides magnitude, duration and start, the
    ``(B,)`` tensors a scenario subclass names in ``per_env_fields`` are sliced too (e.g. the
    kind and disturbed vehicle of :class:`~safeplatoon.evaluation.stress_draws.StressScenario`)."""
    one = copy.copy(scen)
    one.B = 1
    for name in ("magnitude", "duration", "start", *getattr(scen, "per_env_fields", ())):
        setattr(one, name, getattr(scen, name)[b : b + 1].clone())
    one.generator = torch.Generator().manual_seed(derive_seed(seed, "sumo-scenario", b))
    return one


def sumo_seed(seed: int, b: int) -> int:
    """SUMO's ``--seed`` of episode ``b`` (a non-negative 31-bit int)."""
    return derive_seed(seed, "sumo", b) % (2**31 - 1)


def run(
    cfg: Config,
    controller: Controller,
    *,
    batch_size: int = 1,
    steps: int | None = None,
    scenario: Scenario | None = None,
    record: bool = False,
    seed: int | None = None,
    envs: Iterable[int] | None = None,
    progress: str | None = None,
) -> RunResult:
    """:func:`safeplatoon.loop.rollout.run` with SUMO moving the platoon: episodes ``envs`` (default
    all ``0..batch_size-1``) of the batch, one after the other; rows in the order of ``envs``.

    A controller that drives blocks of environments with different controllers
    (:class:`~safeplatoon.evaluation.stacked.StackedController`) says which one drives
    environment ``b`` through ``block(b)``; episode ``b`` then runs that controller alone
    (``reset(1)``), and the statistics are joined as the stacked controller joins them (float64,
    zeros for a counter a controller does not keep). ``progress``: label of a bar over the
    episodes (shown on a terminal only)."""
    pc = cfg.platoon
    T = pc.steps if steps is None else steps
    seed = cfg.seed if seed is None else seed
    check_sumo_config(cfg.model_copy(update={"platoon": pc.model_copy(update={"steps": T})}))
    import_libsumo()  # refused (one line) before any work
    envs = list(range(batch_size)) if envs is None else list(envs)
    bad = [b for b in envs if not 0 <= b < batch_size]
    if bad:
        raise ValueError(f"envs {bad} outside 0..{batch_size - 1}")
    # drivers and start states exactly as the native run draws them (row b = environment b)
    native = PlatoonSimulator(pc, batch_size, seed=seed, drivers=cfg.drivers)
    scen = scenario or make_scenario(cfg.scenario, pc, batch_size, generator=native.generator,
                                     dtype=native.dtype)
    native.reset(v0=scen.initial_head_velocity())
    start = native.state
    block = getattr(controller, "block", None)
    parts: list[RunResult] = []  # one row each
    bar = progress_bar(len(envs), progress, unit="episode", leave=False) if progress is not None else None
    with SumoPlatoon(cfg) as sim:
        for b in envs:
            ctrl = block(b) if callable(block) else controller
            parts.append(_episode(cfg, sim, ctrl, scenario_row(scen, b, seed), native.params, b,
                                  start.s[b], start.v[b], T, record, seed))
            if bar is not None:
                bar.update()
    if bar is not None:
        bar.close()
    return merge_results(parts, stacked=callable(block))


def _episode(cfg: Config, sim: SumoPlatoon, controller: Controller, scen: Scenario,
             params: CarFollowingParams, b: int, s0: Tensor, v0: Tensor, T: int, record: bool,
             seed: int) -> RunResult:
    """Episode ``b``: :func:`safeplatoon.loop.rollout.closed_loop` for ``B = 1`` until ``T`` steps or
    the first collision (``episode_steps``: the steps simulated)."""
    pc = cfg.platoon
    sim.begin(params_row(params, b), s0, v0, sumo_seed(seed, b))
    filt = make_observation_filter(cfg.v2v, 1, pc.n, seed=derive_seed(seed, "sumo-v2v", b), dtype=sim.dtype,
                                   dt=pc.dt)
    acc, rec = closed_loop(cfg, sim, controller, scen, filt, batch_size=1, steps=T, record=record,
                           stop=lambda: sim.collided)
    final = sim.state
    assert final is not None
    metrics = acc.summary(pc.dt)
    metrics["episode_steps"] = torch.tensor([final.k], dtype=torch.long)
    if filt is not None:
        metrics |= filt.counts()
    traj = rec.trajectory(final, pc.dt, T) if record else None
    return RunResult(metrics, controller.stats(), traj)


def merge_results(parts: Sequence[RunResult], *, stacked: bool | None = None) -> RunResult:
    """Join the results of batch parts run separately (e.g. in other processes, or the episodes of
    :func:`run`) along the batch, in the given order: ``merge_results([run(envs=[0, 1]),
    run(envs=[2])])`` equals ``run()``. ``stacked``: join the controller counters as
    :class:`~safeplatoon.evaluation.stacked.StackedController` does (every counter of any part,
    float64, zeros where a part has none); ``None``: so when the parts' counters differ."""
    if not parts:
        raise ValueError("merge_results needs at least one part")
    metrics = {k: torch.cat([p.metrics[k] for p in parts]) for k in parts[0].metrics}
    keys = sorted({k for p in parts for k in p.stats})
    rows = [len(next(iter(p.metrics.values()))) for p in parts]
    if stacked is None:
        stacked = not all(set(p.stats) == set(keys) for p in parts)
    if not stacked:
        stats = {k: torch.cat([p.stats[k] for p in parts]) for k in parts[0].stats}
    else:  # parts of a stacked run (holding different blocks): joined as the stacked controller does
        f64 = torch.float64
        stats = {k: torch.cat([p.stats[k].to(f64) if k in p.stats else torch.zeros(n, dtype=f64)
                               for p, n in zip(parts, rows, strict=True)]) for k in keys}
    traj = None
    if parts[0].trajectory is not None:
        trs = [p.trajectory for p in parts]
        if any(t is None for t in trs):
            raise ValueError("merge_results: every part must be recorded, or none")
        traj = join_trajectories(trs)  # type: ignore[arg-type]
    return RunResult(metrics, stats, traj)


def describe() -> dict[str, Any]:
    """Versions for logs and reports (imports libsumo)."""
    ls = import_libsumo()
    return {"backend": "sumo", "libsumo": getattr(ls, "__version__", LIBSUMO_VERSION),
            "version": ls.getVersion() if hasattr(ls, "getVersion") else None}
