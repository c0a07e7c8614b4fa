"""SUMO-backend episodes/s against the native backend, measured in the same run.

Usage: ``python benchmarks/sumo_backend.py [--episodes 8] [--steps 1000] [--batch 64]``

Every episode is the paper's platoon (n = 7, CAVs {2, 4}) with IDM HDVs and M1 (IDM) CAVs in
scenario 1 (head brakes at -3 m/s^2 for 4 s), float64, ``--steps`` steps:

- ``sumo``: :func:`safeplatoon.backends.sumo.run`, ``--episodes`` episodes one after the other
  in this process (libsumo: one simulation per process), the whole closed loop (controller,
  metrics, ``libsumo.load`` per episode);
- ``sumo step only``: the bare :class:`~safeplatoon.backends.sumo.SumoPlatoon` step (SUMO plus
  our reads/commands, no controller or metrics), for where the time goes;
- ``native B=1``: :func:`safeplatoon.loop.rollout.run` with ``batch_size=1``, the same episodes one
  after the other (``platoon.integrator: semi-implicit``, as SUMO);
- ``native B=<batch>``: one batched native run of ``--batch`` episodes;
- ``sumo Ray x<workers>``: the same ``--episodes`` SUMO episodes split over ``--workers`` Ray tasks
  (``sumo.workers``, :func:`safeplatoon.backends.dispatch.run_backend`), in a Ray session started
  once before the timing (its start-up is printed apart); checked equal to the sequential run.

Ratios are native / sumo. It also prints the largest velocity difference between the SUMO and
the native B=1 episodes (the agreement tests demand < 1e-9). Torch threads as set by
``SAFEPLATOON_TORCH_THREADS`` (default 1, as the CLI).
"""

from __future__ import annotations

import argparse
import os
import time

import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=3, help="best of N for every measurement")
    ap.add_argument("--workers", type=int, default=2, help="Ray tasks of the parallel SUMO run (0: skip)")
    args = ap.parse_args()
    torch.set_num_threads(int(os.environ.get("SAFEPLATOON_TORCH_THREADS", "1")))

    from safeplatoon.backends import sumo as sb
    from safeplatoon.config import build_config
    from safeplatoon.loop.controllers import CarFollowingController
    from safeplatoon.loop.rollout import run
    from safeplatoon.platoon.models import build_params
    from safeplatoon.platoon.scenarios import make_scenario

    cfg = build_config({
        "platoon": {"hdv_model": "idm", "m1_model": "idm", "integrator": "semi-implicit",
                    "steps": args.steps},
        "scenario": {"name": "brake"},
    })
    ctrl = CarFollowingController(cfg.platoon)
    E, B = args.episodes, args.batch

    def best(fn) -> float:  # type: ignore[no-untyped-def]
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return min(times)

    out: dict[str, object] = {}

    def sumo_run() -> None:
        out["sumo"] = sb.run(cfg, ctrl, batch_size=E, record=True)

    def native_b1() -> None:
        out["native"] = [run(cfg, ctrl, batch_size=1, record=True) for _ in range(E)]

    def native_bb() -> None:
        run(cfg, ctrl, batch_size=B)

    def sumo_steps() -> None:
        pc = cfg.platoon
        scen = make_scenario(cfg.scenario, pc, 1)
        u = torch.zeros(1, len(pc.cavs), dtype=torch.float64)
        vals = sb.params_row(build_params(pc), 0)
        with sb.SumoPlatoon(cfg) as sim:
            for b in range(E):
                sim.begin(vals, torch.full((pc.n,), pc.s_star, dtype=torch.float64),
                          torch.full((pc.n + 1,), pc.v_star, dtype=torch.float64), b)
                for _ in range(pc.steps):
                    sim.step(u, scen)

    t_sumo = best(sumo_run)
    t_ray = t_start = None
    if args.workers > 0:
        from safeplatoon.backends.dispatch import run_backend
        from safeplatoon.runtime.distributed import ray_session

        pcfg = cfg.model_copy(update={"backend": "sumo",
                                      "sumo": cfg.sumo.model_copy(update={"workers": args.workers})})
        t0 = time.perf_counter()
        with ray_session(num_cpus=args.workers):
            t_start = time.perf_counter() - t0

            def ray_run() -> None:
                out["ray"] = run_backend(pcfg, ctrl, batch_size=E, record=True)

            ray_run()  # warm the workers (imports), not timed
            t_ray = best(ray_run)
        same = torch.equal(out["ray"].trajectory.v, out["sumo"].trajectory.v)  # type: ignore[attr-defined]
    t_step = best(sumo_steps)
    t_n1 = best(native_b1)
    t_nb = best(native_bb)
    rs = out["sumo"]
    dv = max(
        float((rn.trajectory.v[:, 0] - rs.trajectory.v[:, b]).abs().max())  # type: ignore[attr-defined, union-attr]
        for b, rn in enumerate(out["native"])  # type: ignore[arg-type]
    )
    eps = {
        "sumo": E / t_sumo,
        "sumo step only": E / t_step,
        "native B=1": E / t_n1,
        f"native B={B}": B / t_nb,
    }
    print(f"torch threads: {torch.get_num_threads()}   episodes of {args.steps} steps, "
          f"best of {args.repeats}")
    for k, v in eps.items():
        print(f"  {k:<16} {v:9.2f} episodes/s   {v * args.steps:11.0f} steps/s")
    if t_ray is not None:
        r_ray = E / t_ray
        print(f"  {'sumo Ray x' + str(args.workers):<16} {r_ray:9.2f} episodes/s   "
              f"(Ray session start {t_start:.1f} s, not timed; equal to sequential: {same})")
        print(f"ratio sumo Ray x{args.workers} / sumo:    {r_ray / eps['sumo']:.2f}")
    print(f"ratio native B=1 / sumo:     {eps['native B=1'] / eps['sumo']:.2f}")
    print(f"ratio native B={B} / sumo:    {eps[f'native B={B}'] / eps['sumo']:.2f}")
    print(f"ratio sumo step only / sumo: {eps['sumo step only'] / eps['sumo']:.2f}")
    print(f"max |v_sumo - v_native| over the {E} episodes: {dv:.2e} m/s")


if __name__ == "__main__":
    main()
