"""Where the shipped policies come from, checked without their own metadata: the settings the
policies README names (``safeplatoon train --method mX --seed 0``, the defaults) retrain the first
PPO updates to the shipped ``mX.log.csv`` rows, and the shipped weights carry the exploration
std and CBF gains the last log row records (so log and weights are one run).

Tolerance: the log stores 9 significant digits; the retrained rows agree with it to a relative
1e-6 (absolute 1e-6 for the near-zero losses). A different seed, budget or setting moves every
column by orders of magnitude more.
"""

from __future__ import annotations

import csv

import pytest
import torch

from safeplatoon.evaluation.sweep import run_config
from safeplatoon.marl import load_policy, shipped_log_path
from safeplatoon.marl.mappo import MAPPOTrainer, reproducible
from safeplatoon.methods import get_method

UPDATES = 2  # PPO updates retrained (about 1 s each for M2 on one core, 2.5 s for M5)
COLUMNS = ("env_steps", "episodes_done", "ep_return", "reward_mean", "reward_global_mean",
           "reward_local_mean", "interventions", "relaxed_steps", "collisions", "gamma_cav", "gamma_hdv",
           "pg_loss", "value_loss", "entropy", "approx_kl", "clipfrac", "explained_var", "std", "actor_lr")


def _float(x: str) -> float:
    return float(x) if x != "" else float("nan")


def _retrained_rows(method: str, seed: int = 0, updates: int = UPDATES) -> list[dict[str, float]]:
    # what `safeplatoon train --method <method> --seed <seed>` runs
    cfg = run_config(None, get_method(method), seed)
    with reproducible(cfg.mappo.threads):
        tr = MAPPOTrainer(cfg, cfg.mappo, get_method(method), seed)
        return [tr.iterate() for _ in range(updates)]


def _assert_rows_match(method: str, got: list[dict[str, float]]) -> None:
    shipped = list(csv.DictReader(shipped_log_path(get_method(method)).open()))
    for k, (row, ref) in enumerate(zip(got, shipped, strict=False)):
        for col in COLUMNS:
            want = _float(ref[col])
            assert float(row[col]) == pytest.approx(want, rel=1e-6, abs=1e-6, nan_ok=True), (
                method, k + 1, col)


@pytest.mark.parametrize("method", ["m2", pytest.param("m5", marks=pytest.mark.slow)])
def test_first_updates_retrain_to_the_shipped_log(method: str) -> None:
    _assert_rows_match(method, _retrained_rows(method))


def test_another_seed_does_not_match_the_shipped_log() -> None:
    """The comparison can fail: seed 1's first update is not seed 0's row."""
    shipped = next(iter(csv.DictReader(shipped_log_path(get_method("m2")).open())))
    row = _retrained_rows("m2", seed=1, updates=1)[0]
    assert float(row["reward_mean"]) != pytest.approx(_float(shipped["reward_mean"]), rel=1e-3)


SHIPPED = ("m2", "m3", "m4", "m5", "m4-braking", "m5-braking", "m2-robust", "m5-robust")


@pytest.mark.parametrize("method", SHIPPED)
def test_shipped_weights_are_the_end_of_their_log(method: str) -> None:
    """The actor's log-std and the layer's CBF gains in the weights equal the last row of the log."""
    ck = load_policy(get_method(method))
    last = list(csv.DictReader(shipped_log_path(get_method(method)).open()))[-1]
    assert int(last["update"]) == 220
    assert float(ck["actor"]["log_std"].exp().mean()) == pytest.approx(float(last["std"]), rel=1e-8)
    safety = ck["safety"]
    for name in ("gamma_cav", "gamma_hdv"):
        raw = safety.get(f"layer.{name}_raw") if isinstance(safety, dict) else None
        if raw is None:
            assert last[name] == "", (method, name)  # no layer: no gain logged
            continue
        gain = torch.nn.functional.softplus(torch.as_tensor(raw, dtype=torch.float64)).mean()
        assert float(gain) == pytest.approx(float(last[name]), rel=1e-8), (method, name)
