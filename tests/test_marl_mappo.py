"""MAPPO with the safety layer in the loop (safeplatoon.marl): GAE, env semantics, gradients to the
CBF gains, learning, determinism and resume, checkpoints, the policy controller and the CLI."""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

import pytest
import torch

from safeplatoon.cli import main
from safeplatoon.config import Config, ConfigError, build_config
from safeplatoon.loop.view import make_view
from safeplatoon.marl import MAPPOConfig, MAPPOTrainer, PolicyController, train
from safeplatoon.marl.buffer import PPOBatch, compute_gae
from safeplatoon.marl.checkpoint import export_policy, load_checkpoint, save_checkpoint
from safeplatoon.marl.mappo import LOG_COLUMNS, reproducible
from safeplatoon.marl.normalizers import RunningMeanStd, ValueNorm
from safeplatoon.methods import get_method
from safeplatoon.platoon.simulator import PlatoonState
from safeplatoon.rl.env import PlatoonVecEnv


def _has_layer() -> bool:
    try:
        import safeplatoon.safety.layer  # noqa: F401
    except ImportError:
        return False
    return True


needs_layer = pytest.mark.skipif(not _has_layer(), reason="safety layer not available")

TINY: dict[str, Any] = {
    "episodes": 6, "envs": 4, "batch_size": 64, "minibatches": 2, "epochs": 2, "hidden": [16, 16],
    "tensorboard": False, "checkpoint_every": 2,
}


def tiny(steps: int = 50, **mappo: Any) -> tuple[Config, MAPPOConfig]:
    cfg = build_config({"platoon": {"steps": steps}, "mappo": {**TINY, **mappo}})
    return cfg, cfg.mappo


# ---------------------------------------------------------------------------------------- GAE
def test_gae_hand_computed_with_termination_and_truncation() -> None:
    # env 0: step 1 terminates (collision: no bootstrap), step 3 is truncated (bootstrap V=2.0)
    # env 1: no episode end; the rollout end bootstraps from V(final_state[3]) = 1.0
    r = torch.tensor([[1.0, 1.0], [2.0, 0.0], [3.0, 0.0], [4.0, 1.0]])
    v = torch.tensor([[0.5, 0.0], [0.6, 0.0], [0.7, 0.0], [0.8, 0.0]])
    nv = torch.tensor([[0.6, 0.0], [9.0, 0.0], [0.8, 0.0], [2.0, 1.0]])
    term = torch.tensor([[False, False], [True, False], [False, False], [False, False]])
    trunc = torch.tensor([[False, False], [False, False], [False, False], [True, False]])
    adv, ret = compute_gae(r, v, nv, term, term | trunc, gamma=0.9, lam=0.8)
    # deltas env 0: 1 + .9*.6 - .5 = 1.04; 2 - .6 = 1.4; 3 + .9*.8 - .7 = 3.02; 4 + .9*2 - .8 = 5.0
    a3 = 5.0
    a2 = 3.02 + 0.72 * a3
    a1 = 1.4  # the recursion stops at the termination
    a0 = 1.04 + 0.72 * a1
    torch.testing.assert_close(adv[:, 0], torch.tensor([a0, a1, a2, a3]))
    # env 1: deltas 1, 0, 0, 1 + .9 * 1
    b3 = 1.9
    b2 = 0.72 * b3
    b1 = 0.72 * b2
    b0 = 1.0 + 0.72 * b1
    torch.testing.assert_close(adv[:, 1], torch.tensor([b0, b1, b2, b3]))
    torch.testing.assert_close(ret, adv + v)


def test_env_auto_reset_semantics_used_for_bootstrapping() -> None:
    """Truncation: final_state is the pre-reset state, the next obs is the reset one; a collision
    terminates (not truncated); otherwise final_state equals the next stored state."""
    cfg, mc = tiny(steps=10, envs=2, batch_size=32)
    with reproducible(1):
        tr = MAPPOTrainer(cfg, mc, get_method("m2"), 0)
        buf, _ = tr.collect()
    T = buf.reward.shape[0]
    assert T == 16
    assert bool(buf.truncated[9].all()) and not bool(buf.truncated[:9].any())
    assert not bool(buf.terminated.any())
    for t in range(T - 1):
        same = torch.equal(buf.final_state[t], buf.state[t + 1])
        assert same == (t != 9), t
    # a collision terminates: the CAVs accelerate into the vehicles ahead
    env = PlatoonVecEnv(build_config({"platoon": {"steps": 100}}), 2, seed=0)
    env.reset()
    for _ in range(60):
        es = env.step(torch.full((2, 2), 5.0))
        if bool(es.terminated.any()):
            break
    assert bool(es.terminated.any()) and not bool((es.terminated & es.truncated).any())
    e = int(es.terminated.nonzero()[0])
    n = env.pc.n
    s_final = es.final_state[e, :n] + env.pc.s_star
    assert float(s_final[env.first - 1 :].min()) <= 0.0  # the collision state, kept for the record
    assert torch.allclose(es.state[e], torch.zeros_like(es.state[e]))  # reset to equilibrium


# ------------------------------------------------------------------------------ normalisers
def test_running_mean_std_matches_batch_statistics() -> None:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(300, 3, generator=g, dtype=torch.float64) * torch.tensor([1.0, 2.0, 5.0]) + 3.0
    rms = RunningMeanStd(3)
    for chunk in x.split(37):
        rms.update(chunk)
    torch.testing.assert_close(rms.mean, x.mean(0), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(rms.var, x.var(0, unbiased=False), rtol=1e-4, atol=1e-4)
    vn = ValueNorm(beta=0.9)
    vn.update(torch.tensor([10.0, 12.0]))
    y = torch.tensor([10.0, 11.0, 12.0], dtype=torch.float64)
    torch.testing.assert_close(vn.denormalize(vn.normalize(y)), y)


# ------------------------------------------------------------------------ gradient to the gains
@needs_layer
def test_actor_loss_gradient_reaches_cbf_gains_and_matches_finite_difference() -> None:
    cfg, mc = tiny(envs=4, batch_size=32, minibatches=1)
    with reproducible(1):
        tr = MAPPOTrainer(cfg, mc, get_method("m4"), 0)
        buf, _ = tr.collect()
        d, adv, ret_n, old_v_n, ev = tr.prepare(buf)
    tr.actor.double()
    layer = tr.head.layer
    assert layer is not None
    # make the CBF constraints bind: spacings shrunk so that h < 0 for many slots
    d = dict(d)
    d["view_s"] = d["view_s"] * 0.2
    idx = torch.arange(adv.shape[0])
    from safeplatoon.loop.prediction import Prediction
    from safeplatoon.loop.view import CAVView
    from safeplatoon.marl.networks import gaussian_log_prob

    with torch.no_grad():  # re-score the stored actions under the current policy: ratio = 1
        view = CAVView(tr.layout, d["view_s"], d["view_v"], d["view_v_prev"], d["view_a_last"], 0, 0.1)
        mean, out = tr.safe_mean(d["obs"].double(), view, Prediction(d["pred_a_hat"], d["pred_bound"]))
        d["log_prob"] = gaussian_log_prob(d["action"].double(), mean, tr.actor.log_std)
        assert float(out.u_safe.abs().max()) > 0.1  # the layer intervenes

    def loss() -> torch.Tensor:
        L = tr.minibatch_loss(PPOBatch(d, adv.double(), ret_n, old_v_n, ev).minibatch(idx))
        return L.pg - mc.entropy_coef * L.entropy

    params = [layer.gamma_cav_raw, layer.gamma_hdv_raw]
    grads = torch.autograd.grad(loss(), params)
    total = sum(float(g.abs().sum()) for g in grads)
    assert total > 1e-6, grads
    eps = 1e-6
    for p, g in zip(params, grads, strict=True):
        for i in range(p.numel()):
            with torch.no_grad():
                p[i] += eps
                up = float(loss())
                p[i] -= 2 * eps
                down = float(loss())
                p[i] += eps
            fd = (up - down) / (2 * eps)
            assert fd == pytest.approx(float(g[i]), rel=1e-4, abs=1e-9), (i, fd, float(g[i]))
    # and the actor's weights get a gradient through du/du_RL as well
    ga = torch.autograd.grad(loss(), [tr.actor.net[0].weight])[0]
    assert float(ga.abs().sum()) > 0


# ------------------------------------------------------------------------------- learning
@pytest.mark.slow
def test_short_training_improves_return() -> None:
    """15 updates of one 200-step episode per env: the episode return at least halves its gap
    (the first update's policy is the freshly initialised one, std 1 m/s^2)."""
    cfg, mc = tiny(steps=200, episodes=60, envs=4, batch_size=800, minibatches=4, epochs=10,
                   hidden=[32, 32])
    with reproducible(1):
        tr = MAPPOTrainer(cfg, mc, get_method("m2"), 0)
        rows = [tr.iterate() for _ in range(tr.num_updates)]
    assert all(math.isfinite(r["ep_return"]) for r in rows)  # every update ends 4 episodes
    first = rows[0]["ep_return"]
    last = sum(r["ep_return"] for r in rows[-3:]) / 3
    assert last > 0.5 * first, (first, last)


# ---------------------------------------------------------------------- determinism and resume
def _weights(path: Path) -> dict[str, torch.Tensor]:
    ck = load_checkpoint(path, kind="train")
    out = {f"actor.{k}": v for k, v in ck["actor"].items()}
    out.update({f"critic.{k}": v for k, v in ck["critic"].items()})
    out.update({f"safety.{k}": v for k, v in ck["safety"].items()})
    for name in ("obs_rms", "state_rms", "value_norm"):
        out.update({f"{name}.{k}": v for k, v in ck[name].items()})
    return out


def _log_rows(path: Path) -> list[dict[str, str]]:
    with path.open() as fh:
        rows = list(csv.DictReader(fh))
    return [{k: v for k, v in r.items() if k not in ("env_steps_per_s", "wall_s")} for r in rows]


@pytest.mark.parametrize("method", ["m2", pytest.param("m4", marks=needs_layer)])
def test_resume_equals_uninterrupted_run_and_same_seed_same_result(
    tmp_path: Path, method: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg, mc = tiny(episodes=6)  # 300 transitions / 64 = 5 updates, checkpoints at 2 and 4
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    train(cfg, mc, get_method(method), 3, a, progress=False)
    train(cfg, mc, get_method(method), 3, c, progress=False)
    wa, wc = _weights(a / "checkpoint.pt"), _weights(c / "checkpoint.pt")
    assert wa.keys() == wc.keys() and all(torch.equal(wa[k], wc[k]) for k in wa)

    real = MAPPOTrainer.iterate
    calls = {"n": 0}

    def interrupted(self: MAPPOTrainer) -> dict[str, float]:
        calls["n"] += 1
        if calls["n"] == 4:  # dies during update 4: update 3 (after the checkpoint at 2) is lost
            raise KeyboardInterrupt
        return real(self)

    monkeypatch.setattr(MAPPOTrainer, "iterate", interrupted)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, mc, get_method(method), 3, b, progress=False)
    monkeypatch.setattr(MAPPOTrainer, "iterate", real)
    assert load_checkpoint(b / "checkpoint.pt", kind="train")["progress"]["update"] == 2
    train(cfg, mc, get_method(method), 3, b, resume=True, progress=False)
    wb = _weights(b / "checkpoint.pt")
    assert all(torch.equal(wa[k], wb[k]) for k in wa), [k for k in wa if not torch.equal(wa[k], wb[k])]
    assert _log_rows(a / "log.csv") == _log_rows(b / "log.csv")
    ck = load_checkpoint(b / "checkpoint.pt", kind="train")
    assert ck["progress"]["update"] == 5 and ck["predictor"]["kind"] in (
        "none", "conformal", "last-acceleration")
    header = (a / "log.csv").read_text().splitlines()[0].split(",")
    assert tuple(header) == LOG_COLUMNS


# ------------------------------------------------------------------ checkpoints and the policy
def test_checkpoint_round_trip_keeps_normalisers_and_policy_acts_like_trainer(tmp_path: Path) -> None:
    cfg, mc = tiny()
    with reproducible(1):
        tr = MAPPOTrainer(cfg, mc, get_method("m2"), 0)
        tr.iterate()
        save_checkpoint(tmp_path / "ck.pt", tr.state_dict(), kind="train")
        save_checkpoint(tmp_path / "pol.pt", export_policy(tr.state_dict()), kind="policy")
        tr2 = MAPPOTrainer(cfg, mc, get_method("m2"), 0)
        tr2.load_state_dict(load_checkpoint(tmp_path / "ck.pt", kind="train"))
    for name in ("obs_rms", "state_rms", "value_norm"):
        s1, s2 = getattr(tr, name).state_dict(), getattr(tr2, name).state_dict()
        assert all(torch.equal(s1[k], s2[k]) for k in s1), name
    assert not torch.equal(tr.obs_rms.mean, torch.zeros_like(tr.obs_rms.mean))  # it did learn stats
    assert torch.equal(tr.obs_n, tr2.obs_n) and torch.equal(tr.env.sim.state.s, tr2.env.sim.state.s)
    pol = load_checkpoint(tmp_path / "pol.pt", kind="policy")
    assert (tmp_path / "pol.pt").stat().st_size < 100_000
    ctrl = PolicyController(pol, cfg, get_method("m2"))
    ctrl.reset(mc.envs)
    view = make_view(tr.layout, tr.env.sim.state, cfg.platoon.dt)
    with torch.no_grad():
        u_tr, _ = tr.safe_mean(tr.obs_rms.normalize(tr.env._obs(tr.env.sim.state)[0]), view,
                               tr.head.predict(view))
    torch.testing.assert_close(ctrl.act(view).float(), u_tr.float())
    assert set(ctrl.stats()) == {"relaxed_steps", "interventions"}


def test_policy_refuses_mismatched_or_corrupt_checkpoint(tmp_path: Path) -> None:
    cfg, mc = tiny()
    with reproducible(1):
        tr = MAPPOTrainer(cfg, mc, get_method("m2"), 0)
    pol = export_policy(tr.state_dict())
    pol = {"format": "safeplatoon.mappo/1", "kind": "policy", **pol}
    with pytest.raises(ConfigError, match="holds a m2 policy, not m3"):
        PolicyController(pol, cfg, get_method("m3"))
    other = build_config({"platoon": {"n": 5, "cavs": [1, 3]}})
    with pytest.raises(ConfigError, match=r"platoon\.n=7"):
        PolicyController(pol, other, get_method("m2"))
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ConfigError, match="not a readable checkpoint"):
        load_checkpoint(bad)
    with pytest.raises(ConfigError, match="not a safeplatoon MAPPO checkpoint"):
        PolicyController({"format": "x"}, cfg)


def test_the_marl_stack_takes_a_method_not_a_name(tmp_path: Path) -> None:
    """Below the commands the MAPPO stack takes the resolved Method (the checkpoint's stored id is
    resolved once on loading, ``PolicyController(ck, cfg)``); a name is one TypeError line naming
    the function and the way out, before any work (``train`` creates no folder)."""
    from safeplatoon.marl.policy import load_policy, shipped_log_path, shipped_policy_path
    from safeplatoon.marl.safety_head import SafetyHead

    cfg, mc = tiny()
    ck = load_policy(get_method("m2"))
    assert PolicyController(ck, cfg).method is get_method("m2")  # the file's id, resolved on loading
    calls = [  # (the function that refuses, the call)
        ("MAPPOTrainer", lambda: MAPPOTrainer(cfg, mc, "m2", 0)),  # type: ignore[arg-type]
        ("train", lambda: train(cfg, mc, "m2", 0, tmp_path / "run", progress=False)),  # type: ignore[arg-type]
        ("SafetyHead", lambda: SafetyHead("m2", cfg)),  # type: ignore[arg-type]
        ("PolicyController", lambda: PolicyController(ck, cfg, "m2")),  # type: ignore[arg-type]
        ("load_policy", lambda: load_policy("m2")),  # type: ignore[arg-type]
        ("shipped_policy_path", lambda: shipped_policy_path("m2")),  # type: ignore[arg-type]
        ("shipped_policy_path", lambda: shipped_log_path("m2")),  # type: ignore[arg-type]
    ]
    for where, call in calls:
        msg = (rf"^{where} takes a safeplatoon\.methods\.Method, got str 'm2' "
               r"\(resolve it once: safeplatoon\.methods\.resolve_method\('m2'\)\)$")
        with pytest.raises(TypeError, match=msg):
            call()
    assert not (tmp_path / "run").exists()
    assert shipped_log_path(get_method("m2")).name == "m2.log.csv"


# ------------------------------------------------------------------------------------- CLI
def _run_cli(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exc:
        main(list(args))
        raise SystemExit(0)
    out, err = capsys.readouterr()
    code = exc.value.code if isinstance(exc.value.code, int) else 0
    return code, out, err


def _refused(res: tuple[int, str, str], *needles: str) -> None:
    code, _, err = res
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1, (code, err)
    for n in needles:
        assert n in lines[0], (n, lines[0])


def test_cli_train_refuses_bad_inputs_before_work(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    _refused(_run_cli(capsys, "train", "--method", "m9", "--out", str(out)), "m9")
    _refused(_run_cli(capsys, "train", "--method", "m2", "--envs", "3", "--out", str(out)),
             "mappo.envs", "divide")
    _refused(_run_cli(capsys, "train", "--method", "m2", "--episodes", "0", "--out", str(out)), "episodes")
    yml = tmp_path / "c.yaml"
    yml.write_text("mappo:\n  lr: 0.1\n")
    _refused(_run_cli(capsys, "train", "--method", "m2", "--config", str(yml), "--out", str(out)),
             "mappo.lr", "unknown field")
    yml.write_text("mappo:\n  clip: -1\n")
    _refused(_run_cli(capsys, "train", "--method", "m2", "--config", str(yml), "--out", str(out)),
             "mappo.clip")
    assert not out.exists()
    out.mkdir()
    (out / "checkpoint.pt").write_bytes(b"")  # a run that wrote a checkpoint: resume, never replace
    _refused(_run_cli(capsys, "train", "--method", "m2", "--out", str(out)), "already holds", "--resume")
    # (--resume without a checkpoint and leftovers of a run killed before its first checkpoint
    # start from scratch: tests/test_cli_hardening.py)


@pytest.mark.slow
def test_cli_train_then_simulate_and_resume_checks(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    yml = tmp_path / "tiny.yaml"
    yml.write_text(
        "platoon:\n  steps: 10\nmappo:\n  batch_size: 64\n  minibatches: 2\n  epochs: 1\n"
        "  hidden: [8]\n  tensorboard: true\n"
    )
    out = tmp_path / "run"
    code, _, err = _run_cli(capsys, "train", "--method", "m2", "--episodes", "8", "--envs", "4",
                                 "--config", str(yml), "--out", str(out))
    assert code == 0, err
    assert (out / "policy.pt").is_file() and (out / "checkpoint.pt").is_file()
    assert any((out / "tb").iterdir())
    rows = list(csv.DictReader((out / "log.csv").open()))
    assert len(rows) == math.ceil(8 * 10 / 64) and rows[-1]["update"] == "2"
    assert rows[-1]["ep_return"] != ""  # episodes of 10 steps ended within the 16-step rollouts
    from safeplatoon.marl.logs import plot_training_curves

    assert plot_training_curves({"M2": out / "log.csv"}, tmp_path / "fig7.png").stat().st_size > 1000
    # a resume with other settings is refused
    _refused(_run_cli(capsys, "train", "--method", "m2", "--seed", "5", "--resume", "--out", str(out)),
             "seed")
    _refused(_run_cli(capsys, "train", "--method", "m3", "--resume", "--out", str(out)), "method")
    sim = tmp_path / "sim"
    code, _, err = _run_cli(capsys, "simulate", "--controller", "m2", "--checkpoint", str(out / "policy.pt"),
                            "--steps", "30", "--out", str(sim))
    assert code == 0, err
    assert (sim / "metrics.json").is_file()
    _refused(_run_cli(capsys, "simulate", "--controller", "m3", "--checkpoint", str(out / "policy.pt"),
                      "--steps", "30", "--out", str(tmp_path / "s2")), "m2 policy, not m3")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"garbage")
    _refused(_run_cli(capsys, "simulate", "--controller", "m2", "--checkpoint", str(bad),
                      "--out", str(tmp_path / "s3")), "checkpoint")
    assert not (tmp_path / "s2").exists() and not (tmp_path / "s3").exists()


@pytest.mark.slow
def test_cli_resume_with_config_of_a_method_with_its_own_barrier(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--resume`` with the run's own ``--config`` rebuilds the config as the run built it, the
    method's barrier included (m4-braking records ``safety.cav_barrier: braking``): it continues,
    while a file that does change a setting is still refused."""
    yml = tmp_path / "tiny.yaml"
    yml.write_text("platoon:\n  steps: 10\nmappo:\n  batch_size: 64\n  minibatches: 2\n  epochs: 1\n"
                   "  hidden: [8]\n")
    out = tmp_path / "run"
    args = ["train", "--method", "m4-braking", "--episodes", "8", "--envs", "4", "--config", str(yml),
            "--out", str(out)]
    code, _, err = _run_cli(capsys, *args)
    assert code == 0, err
    code, _, err = _run_cli(capsys, *args, "--resume")
    assert code == 0, err
    other = tmp_path / "other.yaml"
    other.write_text(yml.read_text().replace("epochs: 1", "epochs: 2"))
    _refused(_run_cli(capsys, *args[:-4], "--config", str(other), "--out", str(out), "--resume"),
             "field 'config'", "differs")


# ------------------------------------------------------------------------ observation kind
def test_checkpoint_records_the_observation_and_a_policy_refuses_another(tmp_path: Path) -> None:
    """A ``relative`` run's checkpoint says so, its policy acts on relative observations, and a
    config of another kind (or another ``relative_headway``) is refused with one line; a paper
    run's checkpoint holds none of the newer fields (its bytes stay those of the shipped runs)."""
    cfg_r, mc_r = tiny(observation="relative")
    cfg_p, mc_p = tiny()
    with reproducible(1):
        tr = MAPPOTrainer(cfg_r, mc_r, get_method("m2"), 0)
        tr.iterate()
        paper = MAPPOTrainer(cfg_p, mc_p, get_method("m2"), 0)
    assert tr.env.obs_kind == "relative" and paper.env.obs_kind == "paper"
    sd = tr.state_dict()
    assert sd["mappo"]["observation"] == "relative" and sd["config"]["mappo"]["observation"] == "relative"
    sd_p = paper.state_dict()
    for k in ("observation", "preset", "relative_headway"):
        assert k not in sd_p["mappo"] and k not in sd_p["config"]["mappo"], k
    save_checkpoint(tmp_path / "pol.pt", export_policy(sd), kind="policy")
    pol = load_checkpoint(tmp_path / "pol.pt", kind="policy")
    ctrl = PolicyController(pol, cfg_r, get_method("m2"))
    view = make_view(tr.layout, tr.env.sim.state, cfg_r.platoon.dt)
    with torch.no_grad():
        obs_n = tr.obs_rms.normalize(tr.env._obs(tr.env.sim.state)[0])
        u_tr, _ = tr.safe_mean(obs_n, view, tr.head.predict(view))
    torch.testing.assert_close(ctrl.act(view).float(), u_tr.float())
    with pytest.raises(ConfigError, match=r"^field 'mappo.observation': the policy was trained with "
                                          r"observation 'relative', the config has 'paper'"):
        PolicyController(pol, cfg_p, get_method("m2"))
    other_h = build_config({**cfg_r.model_dump(mode="json"), "mappo": {**TINY, "observation": "relative",
                                                                         "relative_headway": 1.5}})
    with pytest.raises(ConfigError, match=r"^field 'mappo.relative_headway'"):
        PolicyController(pol, other_h, get_method("m2"))
    pol_p = {"format": "safeplatoon.mappo/1", "kind": "policy", **export_policy(sd_p)}
    PolicyController(pol_p, cfg_p, get_method("m2"))  # read as paper
    with pytest.raises(ConfigError, match="trained with observation 'paper', the config has 'relative'"):
        PolicyController(pol_p, cfg_r, get_method("m2"))


def test_old_checkpoints_read_as_paper_observation() -> None:
    """The shipped policies were written before the field: they load under the default config and
    are refused under ``relative`` (the candidate preset included)."""
    from safeplatoon.marl import load_policy

    ck = load_policy(get_method("m2"))
    assert "observation" not in ck["mappo"]
    PolicyController(ck, Config(), get_method("m2"))
    for over in ({"observation": "relative"}, {"preset": "candidate"}):
        with pytest.raises(ConfigError, match="trained with observation 'paper'"):
            PolicyController(ck, build_config({"mappo": over}), get_method("m2"))


def test_cli_simulate_refuses_a_relative_policy_under_the_paper_config(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg_r, mc_r = tiny(observation="relative")
    with reproducible(1):
        tr = MAPPOTrainer(cfg_r, mc_r, get_method("m2"), 0)
    save_checkpoint(tmp_path / "pol.pt", export_policy(tr.state_dict()), kind="policy")
    out = tmp_path / "never"
    sim = ("simulate", "--controller", "m2", "--checkpoint", str(tmp_path / "pol.pt"), "--steps", "5")
    _refused(_run_cli(capsys, *sim, "--out", str(out)), "field 'mappo.observation'",
             "set mappo.observation: relative")
    assert not out.exists()
    cf = tmp_path / "c.yaml"
    cf.write_text("mappo: {observation: relative}\n")
    code, _, err = _run_cli(capsys, *sim, "--config", str(cf), "--out", str(tmp_path / "ok"))
    assert code == 0, err
    assert (tmp_path / "ok" / "metrics.json").is_file()


def test_candidate_preset_trains_with_its_minibatches() -> None:
    """The preset reaches the trainer: 32 minibatches per epoch (explicit 2 in TINY wins otherwise)."""
    mappo = {**{k: v for k, v in TINY.items() if k != "minibatches"}, "preset": "candidate"}
    cfg = build_config({"platoon": {"steps": 50}, "mappo": mappo})
    assert cfg.mappo.minibatches == 32 and cfg.mappo.observation == "relative"
    with reproducible(1):
        tr = MAPPOTrainer(cfg, cfg.mappo, get_method("m2"), 0)
        n = 0
        real = tr.minibatch_loss

        def counting(mb: Any, *rest: Any) -> Any:
            nonlocal n
            n += 1
            assert mb.adv.shape[0] == 2  # 64 transitions / 32 minibatches
            return real(mb, *rest)

        tr.minibatch_loss = counting  # type: ignore[method-assign]
        tr.iterate()
    assert n == 32 * cfg.mappo.epochs and tr.env.obs_kind == "relative"


# ------------------------------------------------------------------ the update's fast path
def _reference_update(tr: MAPPOTrainer, buf: Any) -> None:
    """The PPO update as first written: one gather per minibatch, ``clip_grad_norm_`` on each
    optimiser's parameters, the single-tensor Adam loop (the trainer's optimisers are rebuilt so)."""
    mc = tr.mcfg
    batch = tr.prepare(buf)
    N = batch.adv.shape[0]
    actor_params = [p for g in tr.actor_opt.param_groups for p in g["params"]]
    critic_params = list(tr.critic.parameters())
    for _ in range(mc.epochs):
        perm = torch.randperm(N, generator=tr.sample_gen)
        for idx in perm.chunk(mc.minibatches):
            L = tr.minibatch_loss(batch.minibatch(idx))
            tr.actor_opt.zero_grad(set_to_none=True)
            tr.critic_opt.zero_grad(set_to_none=True)
            (L.pg - mc.entropy_coef * L.entropy + mc.value_coef * L.value).backward()
            torch.nn.utils.clip_grad_norm_(actor_params, mc.max_grad_norm)
            torch.nn.utils.clip_grad_norm_(critic_params, mc.max_grad_norm)
            tr.actor_opt.step()
            tr.critic_opt.step()


@pytest.mark.parametrize("method", ["m2", pytest.param("m5", marks=needs_layer)])
@pytest.mark.parametrize("preset", ["paper", "candidate"])
def test_ppo_update_gives_the_weights_of_the_update_as_first_written(method: str, preset: str) -> None:
    """The update's speed-ups (gradient norms shared by the check and the clip, foreach Adam)
    change no bit: weights, CBF gains and Adam moments after two
    updates equal those of the plain loop with single-tensor Adam, for both presets."""
    mappo = {k: v for k, v in TINY.items() if k not in ("minibatches", "epochs")}
    cfg = build_config({"platoon": {"steps": 50}, "mappo": {**mappo, "preset": preset, "epochs": 3}})
    mc = cfg.mappo
    with reproducible(1):
        fast = MAPPOTrainer(cfg, mc, get_method(method), 0)
        ref = MAPPOTrainer(cfg, mc, get_method(method), 0)
        for opt in (ref.actor_opt, ref.critic_opt):
            for g in opt.param_groups:  # torch's single-tensor loop, whatever the trainer asks for
                g["foreach"], g["fused"] = False, None
        for _ in range(2):
            fast.ppo_update(fast.collect()[0])
            _reference_update(ref, ref.collect()[0])
            fast.update += 1
            ref.update += 1
    a, b = fast.state_dict(), ref.state_dict()
    for part in ("actor", "critic", "safety"):
        assert a[part].keys() == b[part].keys()
        assert all(torch.equal(a[part][k], b[part][k]) for k in a[part]), part
    for opt in ("actor_opt", "critic_opt"):
        sa, sb = a[opt]["state"], b[opt]["state"]
        assert sa.keys() == sb.keys() and len(sa) > 0
        assert all(torch.equal(sa[i][k], sb[i][k]) for i in sa for k in sa[i]), opt
    assert fast.actor.log_std.grad is not None and float(fast.actor.log_std.grad.abs()) > 0


def test_checkpoint_stores_adam_without_its_foreach_flag_and_a_resume_gets_it_back() -> None:
    """The foreach flag is how Adam runs, not state: a checkpoint stores torch's default (so its
    bytes are those of the runs before the flag), and a trainer loading it runs foreach again."""
    cfg, mc = tiny()
    with reproducible(1):
        tr = MAPPOTrainer(cfg, mc, get_method("m2"), 0)
        tr.iterate()
        sd = tr.state_dict()
        flags = [g["foreach"] for o in ("actor_opt", "critic_opt") for g in sd[o]["param_groups"]]
        assert flags == [None, None]
        assert all(g["foreach"] is True for o in (tr.actor_opt, tr.critic_opt) for g in o.param_groups)
        back = MAPPOTrainer(cfg, mc, get_method("m2"), 0)
        back.load_state_dict(sd)
        assert all(g["foreach"] is True for o in (back.actor_opt, back.critic_opt) for g in o.param_groups)


@needs_layer
def test_adam_fused_is_torchs_fused_kernel_close_to_the_loop_and_recorded_only_when_on() -> None:
    """``mappo.adam_fused``: the trainer's Adam runs torch's fused kernel (other rounding: the
    weights after two updates differ from the default's, by less than 1e-5); a checkpoint records
    the field only when it is on, and loading keeps the fused kernel."""
    out = {}
    for fused in (False, True):
        cfg, mc = tiny(adam_fused=fused)
        with reproducible(1):
            tr = MAPPOTrainer(cfg, mc, get_method("m5"), 0)
            tr.iterate()
            tr.iterate()
        out[fused] = tr
    a, b = out[False].state_dict(), out[True].state_dict()
    assert "adam_fused" not in a["mappo"] and b["mappo"]["adam_fused"] is True
    diffs = [float((a["actor"][k] - b["actor"][k]).abs().max()) for k in a["actor"]]
    assert 0 < max(diffs) < 1e-5
    assert all(g["fused"] is True and not g["foreach"] for g in out[True].actor_opt.param_groups)
    cfg, mc = tiny(adam_fused=True)
    back = MAPPOTrainer(cfg, mc, get_method("m5"), 0)
    back.load_state_dict(b)
    assert all(g["fused"] is True for o in (back.actor_opt, back.critic_opt) for g in o.param_groups)


# ------------------------------------------------------------------------ any layout (neighbours)
@pytest.mark.parametrize("layouts", [None, {"n": 5, "n_max": 9, "cavs": 2, "groups": 4},
                                     {"n": 5, "n_max": 9, "cavs": 1, "cavs_max": 3, "groups": 4}])
def test_any_layout_training_resumes_exactly_and_its_policy_runs_on_unseen_layouts(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, layouts: dict[str, int] | None
) -> None:
    """m2-any trains over drawn layouts with the pooled critic; an interrupted run resumed ends where
    an uninterrupted one ends; its policy acts on layouts it never saw (n = 20, three CAVs), giving a
    CAV the same action wherever the same neighbourhood sits; a paper run's checkpoint holds none of
    the new fields."""
    m = get_method("m2-any")
    base, _ = tiny(episodes=6) if layouts is None else tiny(
        episodes=6, observation="neighbours", layouts=layouts)
    cfg = m.training_config(base)
    mc = cfg.mappo
    assert mc.observation == "neighbours" and mc.layouts is not None and mc.layouts.groups == 4
    a, b = tmp_path / "a", tmp_path / "b"
    train(cfg, mc, m, 3, a, progress=False)
    real = MAPPOTrainer.iterate
    calls = {"n": 0}

    def interrupted(self: MAPPOTrainer) -> dict[str, float]:
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt
        return real(self)

    monkeypatch.setattr(MAPPOTrainer, "iterate", interrupted)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, mc, m, 3, b, progress=False)
    monkeypatch.setattr(MAPPOTrainer, "iterate", real)
    train(cfg, mc, m, 3, b, resume=True, progress=False)
    wa, wb = _weights(a / "checkpoint.pt"), _weights(b / "checkpoint.pt")
    assert all(torch.equal(wa[k], wb[k]) for k in wa), [k for k in wa if not torch.equal(wa[k], wb[k])]
    ck = load_checkpoint(a / "checkpoint.pt", kind="train")
    assert len(ck["layouts"]) == 4 and ck["mappo"]["observation"] == "neighbours"
    sizes = {d["n"] for d in ck["layouts"]}
    assert sizes == {7} if layouts is None else (len(sizes) > 1 and sizes <= set(range(5, 10)))
    assert "critic.phi.0.0.weight" in wa and float(ck["state_rms"]["count"]) < 1  # pooled, unnormalised
    pol = load_checkpoint(a / "policy.pt", kind="policy")
    assert pol["layouts"] == ck["layouts"]
    # unseen layouts: the neighbourhood of CAV 4 in n=7 (CAVs 2, 4) is that of CAV 14 in n=20 (12, 14)
    c7 = build_config({"platoon": {"cavs": [2, 4]}})
    c20 = build_config({"platoon": {"n": 20, "cavs": [3, 12, 14]}})
    g = torch.Generator().manual_seed(0)
    s7 = 20 + torch.randn(2, 7, generator=g, dtype=torch.float64)
    v7 = 15 + torch.randn(2, 8, generator=g, dtype=torch.float64)
    s20 = torch.full((2, 20), 20.0, dtype=torch.float64)
    v20 = torch.full((2, 21), 15.0, dtype=torch.float64)
    s20[:, 10:17], v20[:, 10:18] = s7, v7
    acts = []
    for c, (s, v) in ((c7, (s7, v7)), (c20, (s20, v20))):
        ctrl = PolicyController(pol, c, m)
        st = PlatoonState(s, v, torch.zeros_like(v), 0)
        acts.append(ctrl.act(make_view(ctrl.layout, st, 0.1)))
    assert acts[0].shape == (2, 2) and acts[1].shape == (2, 3) and bool(torch.isfinite(acts[1]).all())
    # the same input (bit for bit: tests/test_rl_neighbours.py); a batch of another size rounds ~1e-9
    torch.testing.assert_close(acts[0][:, 1], acts[1][:, 2], rtol=0, atol=1e-7)
    assert float((acts[1][:, 0] - acts[1][:, 2]).abs().max()) > 1e-7  # other neighbourhoods, other actions
    with pytest.raises(ConfigError, match=r"platoon.dt=0.1, the config has 0.2 \(a layout-agnostic policy"):
        PolicyController(pol, build_config({"platoon": {"dt": 0.2, "n": 20, "cavs": [3]}}), m)
    paper = MAPPOTrainer(*tiny(), get_method("m2"), 0).state_dict()
    assert "layouts" not in paper and not {"neighbours", "layouts"} & set(paper["mappo"])
    assert not {"neighbours", "layouts"} & set(paper["config"]["mappo"])


def test_layouts_with_a_layered_method_or_another_observation_are_refused() -> None:
    """Refused before any work; a config with layouts but no observation is fine for m2-any,
    which sets its observation itself."""
    cfg = get_method("m2-any").training_config(tiny()[0])
    with pytest.raises(ConfigError, match=r"^field 'mappo.layouts': .* m4 has the coop layer; allowed"):
        MAPPOTrainer(cfg, cfg.mappo, get_method("m4"), 0)
    paper, mc = tiny(layouts={"groups": 2})
    with pytest.raises(ConfigError, match=r"^field 'mappo.layouts': training over layouts needs observation "
                                          r"'neighbours' .* got 'paper'; allowed"):
        MAPPOTrainer(paper, mc, get_method("m2"), 0)
    any_cfg = get_method("m2-any").training_config(paper)
    assert any_cfg.mappo.observation == "neighbours" and any_cfg.mappo.layouts.groups == 2


def test_padded_agents_do_not_enter_the_surrogate_or_the_normaliser() -> None:
    """Groups of 1..3 CAVs: the policy loss of a minibatch is the same whatever the padded agents'
    stored actions, and the observation normaliser counts only real agents."""
    cfg, mc = tiny(observation="neighbours", layouts={"n": 7, "cavs": 1, "cavs_max": 3, "groups": 4})
    with reproducible(1), torch.no_grad():
        tr = MAPPOTrainer(cfg, mc, get_method("m2"), 0)
        assert tr.agent_mask is not None and not bool(tr.agent_mask.all())
        assert float(tr.obs_rms.count) == pytest.approx(1e-4 + int(tr.agent_mask.sum()))
        buf, _ = tr.collect()
        batch = tr.prepare(buf)
        idx = torch.arange(batch.adv.shape[0])
        agents = tr.agent_mask[idx % mc.envs]
        mb = batch.minibatch(idx)
        pg = tr.minibatch_loss(mb, agents).pg
        garbage = mb._replace(action=torch.where(agents, mb.action, torch.full_like(mb.action, 50.0)))
        assert float(tr.minibatch_loss(garbage, agents).pg) == float(pg)
        assert float(tr.minibatch_loss(garbage).pg) != float(pg)  # unmasked, the padding would count


def test_advantages_normalised_per_layout_group() -> None:
    """``mappo.layouts.adv_norm: group``: within each layout group the advantages have mean 0 and
    std 1; ``batch`` (default) normalises over the whole batch, where the groups' means differ."""
    out = {}
    for how in ("batch", "group"):
        cfg, mc = tiny(observation="neighbours", layouts={"n": 7, "cavs": 2, "groups": 2, "adv_norm": how})
        with reproducible(1), torch.no_grad():
            tr = MAPPOTrainer(cfg, mc, get_method("m2"), 0)
            buf, _ = tr.collect()
            out[how] = tr.prepare(buf).adv.reshape(tr.T, mc.envs)
    g = out["group"]
    for cols in (slice(0, 2), slice(2, 4)):
        assert abs(float(g[:, cols].mean())) < 1e-6 and abs(float(g[:, cols].std()) - 1) < 1e-5
    b = out["batch"]
    assert abs(float(b.mean())) < 1e-6 and abs(float(b[:, :2].mean() - b[:, 2:].mean())) > 1e-3


# ------------------------------------------------------------ advantage normalisation groups
def test_normalize_advantages_per_group_by_hand() -> None:
    """``batch``: the MAPPO formula over every row; with groups: each group's rows on their own
    mean 0 / std 1 (a group of one row gets 0), whatever the other groups' scale."""
    from safeplatoon.marl.mappo import normalize_advantages

    adv = torch.tensor([1.0, 2.0, 3.0, -100.0, 100.0, 7.0])
    torch.testing.assert_close(normalize_advantages(adv), (adv - adv.mean()) / (adv.std() + 1e-8))
    out = normalize_advantages(adv, torch.tensor([0, 0, 0, 4, 4, 2]))
    torch.testing.assert_close(out[:3], torch.tensor([-1.0, 0.0, 1.0]))  # std of 1, 2, 3 is 1
    s = math.sqrt(2.0) * 100.0
    torch.testing.assert_close(out[3:5], torch.tensor([-100.0 / (s + 1e-8), 100.0 / (s + 1e-8)]))
    assert float(out[5]) == 0.0


@needs_layer
def test_component_advantage_groups_follow_the_training_mix() -> None:
    """``mappo.adv_norm_groups = component``: the rollout records each transition's mix component
    (the env's, step by step) and the update normalises the advantages within each component; under
    the paper mix it is the batch normalisation bit for bit; a checkpoint records the field only
    when it is not ``batch``."""
    mix = {"name": "robust", "w_paper": 0.5, "w_brake": 0.0, "w_sine": 0.0, "w_hdv_accel": 0.0,
           "w_cruise": 0.5, "population_weights": {"paper": 1.0}, "onset": [0.0, 0.5]}
    cfg = build_config({"platoon": {"steps": 8}, "train_mix": mix,
                        "mappo": {**TINY, "adv_norm_groups": "component"}})
    with reproducible(1):
        tr = MAPPOTrainer(cfg, cfg.mappo, get_method("m2"), 0)
        buf, _ = tr.collect()
        batch = tr.prepare(buf)
    g = buf.group.reshape(-1)
    assert set(g.tolist()) == {0, 4}  # paper and cruise episodes, episodes of 8 steps redrawn
    for c in (0, 4):
        a = batch.adv[g == c]
        assert abs(float(a.mean())) < 1e-5 and abs(float(a.std()) - 1.0) < 1e-4
    assert tr.state_dict()["mappo"]["adv_norm_groups"] == "component"
    out = {}
    for groups in ("batch", "component"):
        cfg_p, mc_p = tiny(adv_norm_groups=groups)
        with reproducible(1):
            trp = MAPPOTrainer(cfg_p, mc_p, get_method("m2"), 0)
            trp.iterate()
        out[groups] = trp.state_dict()
    assert "adv_norm_groups" not in out["batch"]["mappo"]
    assert "adv_norm_groups" not in out["batch"]["config"]["mappo"]
    for k in out["batch"]["actor"]:
        assert torch.equal(out["batch"]["actor"][k], out["component"]["actor"][k]), k


def test_adv_norm_groups_refuses_an_unknown_value() -> None:
    assert Config().mappo.adv_norm_groups == "batch"
    assert build_config({"mappo": {"adv_norm_groups": "component"}}).mappo.adv_norm_groups == "component"
    with pytest.raises(ConfigError, match="adv_norm_groups"):
        build_config({"mappo": {"adv_norm_groups": "episode"}})


def test_checkpoint_stores_the_start_fields_only_when_set() -> None:
    """``train_mix.start_*`` are newer than the shipped policies: a run that leaves them at their
    defaults stores none of them (its checkpoint keeps the old bytes); one that sets some stores
    those it sets, and its config reads back equal."""
    cfg, mc = tiny()
    with reproducible(1):
        sd = MAPPOTrainer(cfg, mc, get_method("m2"), 0).state_dict()
    for k in ("start_prob", "start_spacing", "start_velocity"):
        assert k not in sd["config"]["train_mix"], k
    assert build_config(sd["config"]).model_dump() == cfg.model_dump()
    mix = {"name": "robust", "population_weights": {"paper": 1.0}, "onset": [0.0, 1.0], "start_prob": 0.25}
    cfg_s = build_config({"platoon": {"steps": 50}, "train_mix": mix, "mappo": TINY})
    with reproducible(1):
        sd_s = MAPPOTrainer(cfg_s, cfg_s.mappo, get_method("m2"), 0).state_dict()
    assert sd_s["config"]["train_mix"]["start_prob"] == 0.25
    assert "start_spacing" not in sd_s["config"]["train_mix"]  # its default: read back as 8 m
    assert build_config(sd_s["config"]).model_dump() == cfg_s.model_dump()


def test_component_and_layout_group_advantage_splits_are_refused_together() -> None:
    """Two ways of splitting the advantages: one config takes one of them, never both silently."""
    msg = r"^field 'mappo.adv_norm_groups': 'component' and layouts.adv_norm 'group' .*allowed: one of them"
    with pytest.raises(ConfigError, match=msg):
        tiny(observation="neighbours", adv_norm_groups="component",
             layouts={"n": 7, "cavs": 2, "groups": 2, "adv_norm": "group"})
    tiny(observation="neighbours", adv_norm_groups="component", layouts={"n": 7, "cavs": 2, "groups": 2})


# ------------------------------------------------------------------ residual action (marl.residual)
def _u_nom_by_hand(pc: Any, s: torch.Tensor, v: torch.Tensor, vp: torch.Tensor) -> torch.Tensor:
    """The linear baseline's law at its defaults (0.23, 0.07, 1.1 s, s_0 = s* - 1.1 v*), unclipped."""
    return 0.23 * (s - (pc.s_star - 1.1 * pc.v_star) - 1.1 * v) + 0.07 * (vp - v)


@pytest.mark.parametrize("bound", [None, 0.5])
def test_residual_log_prob_is_that_of_the_sampled_residual(bound: float | None) -> None:
    """Under ``action: residual`` the stored log-probability of each sampled command ``a`` is that
    of the residual ``a - u_nom`` under ``N(u_res, std)`` (torch's Normal, with u_nom from the
    stored view by hand; ``u_res = actor(obs)``, or ``b tanh(actor(obs) / b)`` under
    ``residual_bound b``), and the update recomputes the same mean: before any step every ratio is 1."""
    cfg, mc = tiny(observation="predecessor", action="residual", residual_bound=bound)
    with reproducible(1):
        tr = MAPPOTrainer(cfg, mc, get_method("m2"), 0)
        if bound is not None:  # an actor whose output often exceeds the bound
            with torch.no_grad():
                tr.actor.net[-1].weight.mul_(300.0)
        buf, _ = tr.collect()
        e = tr.layout.ego_slot
        u_nom = _u_nom_by_hand(cfg.platoon, buf.view_s[..., e], buf.view_v[..., e], buf.view_v_prev[..., e])
        with torch.no_grad():
            mu = tr.actor(buf.obs).double()
            u_res = mu if bound is None else bound * torch.tanh(mu / bound)
            std = tr.actor.log_std.exp().double()
            ref = torch.distributions.Normal(u_res, std).log_prob(buf.action.double() - u_nom)
            batch = tr.prepare(buf)
            L = tr.minibatch_loss(batch.minibatch(torch.arange(batch.adv.shape[0])))
    assert float(u_nom.abs().max()) > 0.05  # the prior acts during the rollout
    torch.testing.assert_close(buf.log_prob.double(), ref, rtol=1e-5, atol=1e-5)
    # the mean a is drawn around is u_nom + u_res (M2: no layer), not actor(obs)
    assert float((buf.action.double() - u_nom - u_res).abs().mean()) < 1.2 * float(std)
    assert float(L.log_ratio.abs().max()) < 1e-5
    if bound is not None:
        assert float((mu.abs() > 2 * bound).double().mean()) > 0.2 and float(u_res.abs().max()) <= bound


@needs_layer
def test_residual_safety_layer_gets_the_full_command(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """M4 with a residual action: the layer's input is ``u_nom + actor(obs)``, in the trainer and in
    the deployed policy."""
    cfg, mc = tiny(observation="predecessor", action="residual")
    seen: list[torch.Tensor] = []
    with reproducible(1):
        tr = MAPPOTrainer(cfg, mc, get_method("m4"), 0)
        fwd = tr.head.forward
        monkeypatch.setattr(tr.head, "forward",
                            lambda u, *a: (seen.append(u.detach().clone()), fwd(u, *a))[1])
        view = tr.view
        with torch.no_grad():
            tr.safe_mean(tr.obs_n, view, tr.head.predict(view))
            mu = tr.actor(tr.obs_n)
        monkeypatch.undo()
        tr.iterate()
    e = tr.layout.ego_slot
    want = mu.double() + _u_nom_by_hand(cfg.platoon, view.s[..., e], view.v[..., e], view.v_prev[..., e])
    torch.testing.assert_close(seen[0].double(), want, rtol=1e-5, atol=1e-5)
    save_checkpoint(tmp_path / "pol.pt", export_policy(tr.state_dict()), kind="policy")
    ctrl = PolicyController(load_checkpoint(tmp_path / "pol.pt", kind="policy"), cfg, get_method("m4"))
    got: list[torch.Tensor] = []
    pfwd = ctrl.head.forward
    monkeypatch.setattr(ctrl.head, "forward", lambda u, *a: (got.append(u.detach().clone()), pfwd(u, *a))[1])
    view = tr.view
    ctrl.reset(view.s.shape[0])
    ctrl.act(view)
    with torch.no_grad():
        mu = tr.actor(tr.obs_rms.normalize(tr.env._obs(tr.env.sim.state)[0]))
    want = mu.double() + _u_nom_by_hand(cfg.platoon, view.s[..., e], view.v[..., e], view.v_prev[..., e])
    torch.testing.assert_close(got[0], want, rtol=1e-5, atol=1e-5)


def test_action_refuses_bad_values_before_work(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``mappo.action``: an unknown value, a ``nominal`` under the absolute action (it would not be
    read) and a residual action over layouts are refused with one line naming the field."""
    assert Config().mappo.action == "absolute"
    out = tmp_path / "run"
    yml = tmp_path / "c.yaml"
    yml.write_text("mappo:\n  action: relative\n")
    _refused(_run_cli(capsys, "train", "--method", "m2", "--config", str(yml), "--out", str(out)),
             "field 'mappo.action'", "'absolute' or 'residual'")
    yml.write_text("mappo:\n  nominal: {k_s: 0.5}\n")
    _refused(_run_cli(capsys, "train", "--method", "m2", "--config", str(yml), "--out", str(out)),
             "field 'mappo.nominal'", "action: residual")
    yml.write_text("mappo:\n  action: residual\n  nominal: {k_s: -1}\n")
    _refused(_run_cli(capsys, "train", "--method", "m2", "--config", str(yml), "--out", str(out)),
             "mappo.nominal.k_s")
    yml.write_text("mappo:\n  residual_bound: 1.0\n")
    _refused(_run_cli(capsys, "train", "--method", "m2", "--config", str(yml), "--out", str(out)),
             "field 'mappo.residual_bound'", "action: residual")
    yml.write_text("mappo:\n  action: residual\n  residual_bound: 0\n")
    _refused(_run_cli(capsys, "train", "--method", "m2", "--config", str(yml), "--out", str(out)),
             "mappo.residual_bound", "greater than 0")
    assert not out.exists()
    cfg = get_method("m2-any").training_config(tiny(action="residual", layouts={"groups": 2})[0])
    msg = r"^field 'mappo.action': a residual action .* allowed: action: absolute"
    with pytest.raises(ConfigError, match=msg):
        MAPPOTrainer(cfg, cfg.mappo, get_method("m2-any"), 0)


def test_checkpoint_stores_the_action_fields_only_when_residual() -> None:
    """``action``, ``nominal`` and ``residual_bound`` are newer than the shipped policies: an
    absolute run stores none (its checkpoint keeps the old bytes), a residual one its action and
    prior (and the bound when set), and its config reads back."""
    cfg, mc = tiny()
    cfg_r, mc_r = tiny(action="residual")
    with reproducible(1):
        sd = MAPPOTrainer(cfg, mc, get_method("m2"), 0).state_dict()
        sd_r = MAPPOTrainer(cfg_r, mc_r, get_method("m2"), 0).state_dict()
    for k in ("action", "nominal", "residual_bound"):
        assert k not in sd["mappo"] and k not in sd["config"]["mappo"], k
    assert sd_r["mappo"]["action"] == "residual" and "residual_bound" not in sd_r["mappo"]
    assert sd_r["mappo"]["nominal"] == {"k_s": 0.23, "k_v": 0.07, "time_headway": 1.1, "standstill": None}
    assert build_config(sd_r["config"]).model_dump() == cfg_r.model_dump()
    cfg_b, mc_b = tiny(action="residual", residual_bound=0.75)
    with reproducible(1):
        sd_b = MAPPOTrainer(cfg_b, mc_b, get_method("m2"), 0).state_dict()
    assert sd_b["mappo"]["residual_bound"] == 0.75 == sd_b["config"]["mappo"]["residual_bound"]
    assert MAPPOConfig.from_checkpoint(sd_b["mappo"]) == mc_b
