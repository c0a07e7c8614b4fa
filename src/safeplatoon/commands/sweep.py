"""``safeplatoon sweep``: train (method, seed) runs as Ray tasks into one folder and summarise them
(library: :mod:`safeplatoon.evaluation.sweep`).

Everything is checked before Ray starts: the method and seed lists, the number of runs (at most
:data:`~safeplatoon.evaluation.sweep.MAX_SWEEP_RUNS`), the numbers, the config file, the Ray
address (a head must answer there within
:data:`~safeplatoon.runtime.distributed.CONNECT_TIMEOUT_S`), every run folder (a run with other settings,
or one another process is writing, is refused); one line, exit 2. Then it prints the runs and an
estimate of their CPU time (:func:`~safeplatoon.evaluation.sweep.estimate_seconds`) and starts Ray.
"""

from __future__ import annotations

import os
import platform
import time

from ..backends.dispatch import require_native
from ..config import ConfigError
from ..evaluation.sweep import (
    cell_config,
    check_sweep_size,
    estimate_seconds,
    parse_methods,
    parse_seeds,
    plan_cells,
    sweep,
)
from ..platoon.population import check_config
from ..runtime.distributed import check_address, probe_address
from ..runtime.io import check_output_folder
from .common import check_train_size


def sweep_command(
    *, methods: str, seeds: str, episodes: int | None, envs: int | None, drivers: str | None,
    train_mix: str | None, config_file: str | None, address: str | None, num_cpus: int | None, out: str,
    progress: bool | None = None,
) -> None:
    mlist, slist = parse_methods(methods), parse_seeds(seeds)
    check_sweep_size(len(mlist), len(slist), seeds)
    address = check_address(address)
    if address is not None and num_cpus is not None:
        raise ConfigError("field 'num_cpus': only for a local Ray; a cluster's machines declare their CPUs "
                          "at `ray start` (leave --num-cpus out with --address)")
    probe_address(address)  # a head must answer there; Ray itself would retry without end
    root = check_output_folder(out)
    configs = {(m, k): cell_config(config_file, m, k, episodes=episodes, envs=envs, drivers=drivers,
                                   train_mix=train_mix) for m in mlist for k in slist}
    for cfg in configs.values():  # what `train` checks of one run, for every run
        check_config(cfg)
        require_native(cfg, "sweep")
        check_train_size(cfg)
    cells = plan_cells(root, mlist, slist, configs)
    # ---- everything is validated; from here on Ray runs the trainings
    root.mkdir(parents=True, exist_ok=True)
    first = next(iter(configs.values()))
    meta = {"methods": [m.id for m in mlist], "seeds": slist, "episodes": first.mappo.episodes,
            "envs": first.mappo.envs,
            "drivers": first.drivers.population, "train_mix": {m.id: configs[(m, slist[0])].train_mix.name
                                                               for m in mlist},
            "config_file": config_file, "address": address, "host": platform.node(),
            "started": time.strftime("%Y-%m-%dT%H:%M:%S")}
    states = [c.state for c in cells]
    cpu_s = estimate_seconds(cells)
    cpus = None if address is not None else num_cpus or os.cpu_count() or 1
    on = f", about {cpu_s / 60 / min(cpus, len(cells)):.1f} min on {cpus} CPUs" if cpus else ""
    print(f"sweep: {len(cells)} runs ({len(mlist)} method(s) x {len(slist)} seed(s), {first.mappo.episodes} "
          f"episodes each; {states.count('done')} finished): estimated {cpu_s / 60:.1f} CPU-min{on}",
          flush=True)
    res = sweep(cells, root, meta, address=address, num_cpus=num_cpus, progress=progress)
    msg = (f"sweep: {len(cells)} runs ({states.count('done')} already finished, "
           f"{states.count('resume')} resumed, {states.count('fresh')} new) in {res['wall_s']:.0f} s "
           f"-> {root / 'summary.json'}")
    print(msg)
    if res["failures"]:
        raise ConfigError(f"sweep: {len(res['failures'])} run(s) failed: {'; '.join(res['failures'])}")
