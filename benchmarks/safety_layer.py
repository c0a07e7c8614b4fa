"""Forward+backward time of ``CBFLayer`` against its pre-optimisation implementation, same run.

``legacy_forward`` below is a frozen copy of ``CBFLayer.forward`` as of commit fa02e84 (one
``torch.isfinite`` scan per input, eleven gathers, three einsums, ``Q`` and ``G`` expanded to
``(B m, ...)`` copies, four ``where`` s before the concatenation, ...), kept here only to time the
old path against the new one and, in ``tests/test_safety_fastpath.py``, to check that the new
one returns the same numbers.

Inputs (``--states``): ``random`` -- uniform random states, gains and nominal actions (most QPs
have an active constraint); ``mappo`` -- ``(u_RL, view, prediction)`` sampled from a rollout of
the M5 trainer after one update (its own layer and gains), i.e. what training hands the layer
(most QPs are inactive there).

For every batch size ``B`` (environments; the layer solves ``B x m`` QPs) two cases are timed,
old and new round-robin so that the noise of a shared machine hits both alike, median reported:

* ``fwd+bwd``: ``out = layer(u_nom, view, pred); out.u @ weights`` backward to ``u_nom`` and the
  gains (what a PPO minibatch does);
* ``no_grad``: forward only under ``torch.no_grad()`` (what a rollout step does).

The largest relative difference between old and new outputs and gradients is printed as well.

    .venv/bin/python benchmarks/safety_layer.py [--batches 16,512,10000] [--states random,mappo]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
import warnings
from collections.abc import Callable

import torch

from safeplatoon.config import PlatoonConfig
from safeplatoon.prediction import Prediction
from safeplatoon.qp import STATUS_OPTIMAL, solve_qp
from safeplatoon.safety import CBFLayer, SafetyConfig, SafetyOutput
from safeplatoon.safety import layer as layer_mod
from safeplatoon.simulator import PlatoonState
from safeplatoon.view import CAVView, make_view

D = torch.float64


# ------------------------------------------------------------------------------------------
# frozen copy of the old implementation (commit fa02e84), for comparison only
# ------------------------------------------------------------------------------------------


def _legacy_check(layer: CBFLayer, u_nom: torch.Tensor, view: CAVView, pred: Prediction) -> None:
    lay, mine = view.layout, layer.layout
    if (lay.n, lay.cavs, lay.ahead, lay.behind) != (mine.n, mine.cavs, mine.ahead, mine.behind):
        raise ValueError("CBFLayer: view layout differs from the layer's")
    B, m, W = view.s.shape
    if u_nom.shape != (B, m):
        raise ValueError(f"CBFLayer: u_nom has shape {tuple(u_nom.shape)}, expected ({B}, {m})")
    if pred.a_hat.shape != (B, m, W) or pred.bound.shape != (B, m):
        raise ValueError("CBFLayer: prediction shapes")
    for name, t in (
        ("u_nom", u_nom), ("view.s", view.s), ("view.v", view.v), ("view.v_prev", view.v_prev),
        ("pred.a_hat", pred.a_hat), ("pred.bound", pred.bound),
    ):
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"CBFLayer: {name} contains NaN or inf")
    if bool((pred.bound < 0).any()):
        raise ValueError("CBFLayer: pred.bound must be >= 0")


def legacy_cbf_terms(
    layer: CBFLayer, u_nom: torch.Tensor, view: CAVView, pred: Prediction
) -> tuple[torch.Tensor, ...]:
    """``(h, dh, h_suf, dh_suf, u_hat)`` as the old ``CBFLayer.cbf_terms`` computed them."""
    st = layer.structure
    dt = layer.dtype
    B, m, _ = view.s.shape
    s, v, vp = view.s.to(dt), view.v.to(dt), view.v_prev.to(dt)
    a_hat = pred.a_hat.to(dt)
    NC, NH = st.NC, st.NH
    ci = st.cav_slot.expand(B, m, NC)
    hi = st.hdv_slot.expand(B, m, NH)
    cav_ok = st.cav_ok.to(dt)
    hdv_ok = st.hdv_ok.to(dt)
    tau = layer.tau
    u_hat = torch.where(st.cav_is_ego, u_nom.to(dt)[..., None], a_hat.gather(2, ci)) * cav_ok
    h_c = (s.gather(2, ci) - tau * v.gather(2, ci)) * cav_ok
    lf_c = (vp.gather(2, ci) - v.gather(2, ci)) * cav_ok
    dh_c = lf_c - tau * u_hat
    h_i = s.gather(2, hi) - tau * v.gather(2, hi)
    lf_i = vp.gather(2, hi) - v.gather(2, hi) - tau * a_hat.gather(2, hi)
    K = st.K.to(dt)
    h_suf = (h_i - torch.einsum("khc,bkc->bkh", K, h_c)) * hdv_ok
    lf_suf = lf_i - torch.einsum("khc,bkc->bkh", K, lf_c)
    lg_suf = layer.sign * tau * torch.einsum("khc,bkc->bkh", K, u_hat)
    dh_suf = (lf_suf + lg_suf) * hdv_ok
    return h_c, dh_c, h_suf, dh_suf, u_hat


def legacy_forward(
    layer: CBFLayer, u_nom: torch.Tensor, view: CAVView, pred: Prediction,
    e_con: torch.Tensor | None = None,
) -> SafetyOutput:
    """The old ``CBFLayer.forward`` (same arithmetic, same order), on ``layer``'s structure/gains."""
    _legacy_check(layer, u_nom, view, pred)
    st = layer.structure
    dt = layer.dtype
    B, m, _ = view.s.shape
    NC, NH = st.NC, st.NH
    h, dh, h_suf, dh_suf, u_hat = legacy_cbf_terms(layer, u_nom, view, pred)
    cav_ok, hdv_ok = st.cav_ok, st.hdv_ok
    g_cav = layer.gamma_cav[st.cav_id]
    g_hdv = layer.gamma_hdv[st.hdv_id] if NH else torch.zeros(m, 0, dtype=dt)
    up = layer.a_max - u_hat
    lo = u_hat - layer.a_min
    r_cav = dh + g_cav * h
    brake = layer.tau * (layer.a_min - u_hat)
    delta_min = (brake - r_cav).clamp_min(0.0) * cav_ok
    if not st.penalty:
        r_cav = torch.maximum(r_cav, brake)
    if e_con is None:
        if layer.mode == "coop-cp" and NH:
            c1, g = layer.linear_form()
            e_con = layer_mod.e_con(pred.bound.to(dt), c1, g)
        else:
            e_con = torch.zeros(B, m, NH, dtype=dt)
    elif e_con.shape != (B, m, NH) or not bool(torch.isfinite(e_con).all()):
        raise ValueError(f"CBFLayer: e_con must be finite with shape ({B}, {m}, {NH})")
    r_hdv = dh_suf + g_hdv * h_suf - e_con.to(dt)
    one = torch.ones((), dtype=dt)
    rhs = torch.cat(
        [torch.where(cav_ok, up, one), torch.where(cav_ok, lo, one),
         torch.where(cav_ok, r_cav, one), torch.where(hdv_ok, r_hdv, one)],
        dim=2,
    ).reshape(B * m, st.nc)
    G = st.G.to(dt).expand(B, m, st.nc, st.nz).reshape(B * m, st.nc, st.nz)
    Q = st.Q.to(dt).expand(B, m, st.nz, st.nz).reshape(B * m, st.nz, st.nz)
    p = torch.zeros(B * m, st.nz, dtype=dt)
    w, info = solve_qp(Q, p, G, rhs, return_info=True)
    w = w.reshape(B, m, st.nz)
    status = info.status.reshape(B, m)
    u_safe = w.gather(2, st.ego_pos.expand(B, m)[..., None])[..., 0]
    u = u_nom + u_safe.to(u_nom.dtype)
    sig = w[..., st.sig0 : st.sig0 + NH]
    slack = (sig.clamp_min(0.0) * hdv_ok).amax(dim=2) if NH else torch.zeros(B, m, dtype=dt)
    if st.penalty:
        delta = (w[..., st.del0 : st.del0 + NC].clamp_min(0.0) * cav_ok).amax(dim=2)
    else:
        delta = delta_min.amax(dim=2)
    delta = delta.detach()
    out = SafetyOutput(u, u_safe, delta > layer.cfg.relax_tol, delta, slack.detach(), status, w)
    n_bad = int((status != STATUS_OPTIMAL).sum())
    if n_bad:
        warnings.warn(f"CBFLayer: {n_bad} of {B * m} safety QPs were not solved to optimality",
                      RuntimeWarning, stacklevel=2)
    return out


# ------------------------------------------------------------------------------------------
# inputs
# ------------------------------------------------------------------------------------------


def random_inputs(
    layer: CBFLayer, B: int, seed: int, dtype: torch.dtype = D
) -> tuple[torch.Tensor, CAVView, Prediction]:
    """Random gains (set on ``layer``), states, predictions and nominal actions of ``B`` envs.

    Spacings 3-40 m, speeds 5-25 m/s, accelerations -4..4 (predictions) and -6..6 (nominal):
    a mix of inactive, active, relaxed and slack-using QPs."""
    pc_n, lay = layer.layout.n, layer.layout
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        layer.gamma_cav_raw.copy_(-1.0 + 2.5 * torch.rand(lay.m, generator=gen, dtype=D))
        layer.gamma_hdv_raw.copy_(-1.0 + 2.5 * torch.rand(layer.gamma_hdv_raw.shape[0], generator=gen,
                                                          dtype=D))
    s = 3.0 + 37.0 * torch.rand(B, pc_n, generator=gen, dtype=D)
    v = 5.0 + 20.0 * torch.rand(B, pc_n + 1, generator=gen, dtype=D)
    a = -4.0 + 8.0 * torch.rand(B, pc_n + 1, generator=gen, dtype=D)
    view = make_view(lay, PlatoonState(s, v, a, 3), 0.1)
    view = CAVView(lay, view.s.to(dtype), view.v.to(dtype), view.v_prev.to(dtype),
                   view.a_last.to(dtype), view.k, view.dt)
    a_full = -4.0 + 8.0 * torch.rand(B, pc_n + 1, generator=gen, dtype=D)
    a_hat = a_full[:, lay.idx.reshape(-1)].reshape(B, lay.m, lay.W) * lay.mask.to(D)
    bound = 0.5 * torch.rand(B, lay.m, generator=gen, dtype=D)
    if layer.mode != "coop-cp":
        bound = torch.zeros_like(bound)
    u_nom = -6.0 + 12.0 * torch.rand(B, lay.m, generator=gen, dtype=D)
    return u_nom.to(dtype), view, Prediction(a_hat.to(dtype), bound.to(dtype))


# ------------------------------------------------------------------------------------------
# measurement
# ------------------------------------------------------------------------------------------

Forward = Callable[..., SafetyOutput]


def _fwd_bwd(fwd: Forward, layer: CBFLayer, u_nom: torch.Tensor, view: CAVView, pred: Prediction,
             weights: torch.Tensor) -> tuple[SafetyOutput, tuple[torch.Tensor, ...]]:
    u = u_nom.detach().clone().requires_grad_(True)
    out = fwd(layer, u, view, pred)
    params = (u, layer.gamma_cav_raw, layer.gamma_hdv_raw)
    grads = torch.autograd.grad((out.u * weights).sum(), params, allow_unused=True)
    return out, tuple(torch.zeros_like(p) if g is None else g for p, g in zip(params, grads, strict=True))


def new_forward(layer: CBFLayer, u_nom: torch.Tensor, view: CAVView, pred: Prediction,
                e_con: torch.Tensor | None = None) -> SafetyOutput:
    return layer(u_nom, view, pred, e_con)


def max_difference(layer: CBFLayer, u_nom: torch.Tensor, view: CAVView, pred: Prediction) -> float:
    """Largest ``|old - new| / (1 + max |old|)`` over every output field and the gradients of
    ``u @ weights`` (inf if a status or flag differs)."""
    weights = torch.randn(u_nom.shape, generator=torch.Generator().manual_seed(7), dtype=u_nom.dtype)
    o_old, g_old = _fwd_bwd(legacy_forward, layer, u_nom, view, pred, weights)
    o_new, g_new = _fwd_bwd(new_forward, layer, u_nom, view, pred, weights)
    diff = 0.0
    for name in ("u", "u_safe", "delta", "slack", "w"):
        a, b = getattr(o_old, name).detach().double(), getattr(o_new, name).detach().double()
        diff = max(diff, _rel(a, b))
    for name in ("relaxed", "qp_status"):
        if not torch.equal(getattr(o_old, name), getattr(o_new, name)):
            diff = float("inf")
    for a, b in zip(g_old, g_new, strict=True):
        diff = max(diff, _rel(a, b))
    return diff


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / (1.0 + a.abs().max())) if a.numel() else 0.0


def _time(fns: dict[str, Callable[[], object]], min_time: float, min_reps: int = 5) -> dict[str, float]:
    """Median seconds per call of each function, timed round-robin."""
    for f in fns.values():  # warm-up
        f()
    times: dict[str, list[float]] = {k: [] for k in fns}
    t_end = time.perf_counter() + min_time
    while time.perf_counter() < t_end or min(len(v) for v in times.values()) < min_reps:
        for k, f in fns.items():
            t = time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t)
    return {k: statistics.median(v) for k, v in times.items()}


def mappo_inputs(seed: int = 0) -> tuple[CBFLayer, Callable[[int], tuple[torch.Tensor, CAVView, Prediction]]]:
    """The M5 trainer's layer and a sampler of ``B`` (u_RL, view, prediction) triples drawn from
    one of its rollouts (after one update), i.e. what a PPO minibatch hands the layer."""
    from safeplatoon.config import build_config
    from safeplatoon.marl.mappo import MAPPOTrainer, reproducible

    cfg = build_config({"mappo": {"tensorboard": False, "threads": torch.get_num_threads()}})
    mc = cfg.mappo
    with reproducible(mc.threads), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = MAPPOTrainer(cfg, mc, "m5", seed)
        tr.iterate()
        buf, _ = tr.collect()
    d = buf.flat()
    layer = tr.head.layer
    assert isinstance(layer, CBFLayer)

    def sample(B: int) -> tuple[torch.Tensor, CAVView, Prediction]:
        idx = torch.randint(d["obs"].shape[0], (B,), generator=torch.Generator().manual_seed(B))
        with torch.no_grad():
            u_rl = tr.actor(d["obs"][idx].to(tr.actor.log_std.dtype)).to(d["view_s"].dtype)
        view = CAVView(layer.layout, d["view_s"][idx], d["view_v"][idx], d["view_v_prev"][idx],
                       d["view_a_last"][idx], 0, cfg.platoon.dt)
        return u_rl, view, Prediction(d["pred_a_hat"][idx], d["pred_bound"][idx])

    return layer, sample


def measure(layer: CBFLayer, inputs: tuple[torch.Tensor, CAVView, Prediction],
            min_time: float) -> dict[str, float]:
    u_nom, view, pred = inputs
    weights = torch.randn(u_nom.shape, generator=torch.Generator().manual_seed(1), dtype=u_nom.dtype)

    def nograd(fwd: Forward) -> Callable[[], object]:
        def run() -> object:
            with torch.no_grad():
                return fwd(layer, u_nom, view, pred)
        return run

    fns: dict[str, Callable[[], object]] = {
        "old fwd+bwd": lambda: _fwd_bwd(legacy_forward, layer, u_nom, view, pred, weights),
        "new fwd+bwd": lambda: _fwd_bwd(new_forward, layer, u_nom, view, pred, weights),
        "old no_grad": nograd(legacy_forward),
        "new no_grad": nograd(new_forward),
    }
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        res = _time(fns, min_time)
        res["max |old - new|"] = max_difference(layer, u_nom, view, pred)
        with torch.no_grad():
            out = legacy_forward(layer, u_nom, view, pred)
    res["hard"] = float((out.w.detach() != 0).any(dim=2).double().mean()) if u_nom.numel() else 0.0
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", default="16,512,10000", help="comma-separated environment counts B")
    ap.add_argument("--states", default="random,mappo",
                    help="random: uniform random states (most QPs active); mappo: inputs taken from an "
                         "M5 training rollout (most QPs inactive)")
    ap.add_argument("--mode", default="coop-cp", choices=["noncoop", "coop", "coop-cp"],
                    help="layer mode for --states random (mappo: M5's coop-cp)")
    ap.add_argument("--min-time", type=float, default=2.0, help="seconds of timing per batch size")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"torch threads {torch.get_num_threads()}, OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}; "
          "median per call; ratio = old / new; hard = share of QPs with w != 0")
    for states in args.states.split(","):
        if states == "random":
            layer = CBFLayer(PlatoonConfig(), SafetyConfig(mode=args.mode))
            sample = lambda B, layer=layer: random_inputs(layer, B, seed=B)  # noqa: E731
        elif states == "mappo":
            layer, sample = mappo_inputs()
        else:
            raise SystemExit(f"--states: unknown {states!r}")
        st = layer.structure
        print(f"\n{states} states, mode {layer.mode}: m = {st.m} QPs per env, nz = {st.nz}, nc = {st.nc}")
        print("    B |  old fwd+bwd |  new fwd+bwd | ratio |  old no_grad |  new no_grad | ratio "
              "| hard | max|diff|")
        for B in (int(b) for b in args.batches.split(",")):
            r = measure(layer, sample(B), args.min_time)
            fb = r["old fwd+bwd"] / r["new fwd+bwd"]
            ng = r["old no_grad"] / r["new no_grad"]
            ms = {k: f"{r[k] * 1e3:9.3f} ms" for k in ("old fwd+bwd", "new fwd+bwd", "old no_grad",
                                                        "new no_grad")}
            print(f"{B:5d} | {ms['old fwd+bwd']} | {ms['new fwd+bwd']} | {fb:4.2f}x | {ms['old no_grad']} "
                  f"| {ms['new no_grad']} | {ng:4.2f}x | {r['hard']:4.2f} | {r['max |old - new|']:.1e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
