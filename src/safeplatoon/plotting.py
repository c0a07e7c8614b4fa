"""Every figure and animation of safeplatoon: the one module that imports matplotlib.

matplotlib runs on the Agg backend (no display needed); every figure is written atomically
(:func:`save`). The drawing functions take plain arrays and dicts, so this module sits at the
core level and imports nothing of evaluation, marl or conformal: those modules turn their
results into arrays and call in here.

- :func:`plot_trajectory`: spacing, velocity and ``h`` of one recorded run (``simulate --plot``);
- :func:`draw_focus`: one series per controller, e.g. ``h`` of a focus vehicle (paper Figs. 4, 5);
- :func:`draw_positions`: positions relative to the head, one panel per controller (Fig. 6);
- :func:`draw_regions`: overlaid safety-guaranteed regions (Fig. 3);
- :func:`draw_over_reference`: each controller's safe cells over a reference's (``regions
  --grid-of reference``, the report's reference section);
- :func:`draw_conformal`: prediction, ``a_hat +- C`` and truth (Fig. 2);
- :func:`draw_training_curves`: episode return over training (Fig. 7);
- :func:`draw_rates`: event rates with their confidence intervals per controller (``stress``);
- :func:`animate_platoon` / :func:`animate_trajectory`: animated GIF of the platoon on the road
  (``simulate --animate``, the case studies of ``reproduce``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import matplotlib

matplotlib.use("Agg")
import matplotlib.patches as mpatches
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.animation import PillowWriter
from matplotlib.colors import ListedColormap
from PIL import Image

from .config import PlatoonConfig
from .loop.metrics import cbf_h
from .loop.rollout import Trajectory
from .runtime.io import write_with

# Animation defaults [ours]: display only, no effect on any number.
VEHICLE_LENGTH = 4.5  # m, drawn box length (the model's spacing is bumper to bumper, SPEC section 1)
MAX_FRAMES = 100  # frames of a whole run: a 1000-step run is drawn every 10th step
FPS = 10  # frames per second: 100 frames play in 10 s
KIND_COLORS = {"head": "#404040", "hdv": "#9e9e9e", "cav": "#1f77b4"}


def save(fig: plt.Figure, path: str | Path) -> Path:
    write_with(path, lambda tmp: fig.savefig(tmp, dpi=120, bbox_inches="tight", format="png"))
    plt.close(fig)
    return Path(path)


def vehicle_kinds(cfg: PlatoonConfig) -> list[str]:
    """``"head"``, then ``"cav"`` / ``"hdv"`` for vehicles ``1..n``."""
    return ["head"] + ["cav" if i in cfg.cavs else "hdv" for i in range(1, cfg.n + 1)]


def _label(i: int, cfg: PlatoonConfig) -> str:
    return f"CAV {i}" if i in cfg.cavs else f"HDV {i}"


def plot_trajectory(traj: Trajectory, cfg: PlatoonConfig, out: str | Path, env: int = 0) -> list[Path]:
    """Spacing, velocity and ``h`` over time for one environment of a recorded run."""
    out = Path(out)
    T = traj.s.shape[0]
    t = np.arange(T) * traj.dt
    s = traj.s[:, env].numpy()
    v = traj.v[:, env].numpy()
    h = cbf_h(s, v[:, 1:], cfg.tau)
    paths = []
    for name, data, ylabel, with_head in (
        ("spacing", s, "spacing s_i (m)", False),
        ("velocity", v, "velocity v_i (m/s)", True),
        ("h", h, "h_i = s_i - tau v_i (m)", False),
    ):
        fig, ax = plt.subplots(figsize=(7, 3.6))
        if with_head:
            ax.plot(t, data[:, 0], "k--", lw=1.2, label="head 0")
        shift = 0 if with_head else 1  # velocity has a head column, spacing/h do not
        for i in range(1, cfg.n + 1):
            ax.plot(t, data[:, i - shift], lw=2.0 if i in cfg.cavs else 1.0, label=_label(i, cfg))
        if not with_head:
            ax.axhline(0.0, color="r", lw=0.8)
        ax.set_xlabel("t (s)")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=4)
        paths.append(save(fig, out / f"{name}.png"))
    return paths


def draw_focus(
    t: np.ndarray, series: Mapping[str, np.ndarray], *, ylabel: str, title: str, path: str | Path
) -> Path:
    """One line per controller (``series[name]``, legend ``NAME``) over ``t`` with the zero line
    (paper Figs. 4 and 5: ``h`` and spacing of the focus vehicle)."""
    fig, ax = plt.subplots(figsize=(6.5, 3.6))
    for name, y in series.items():
        ax.plot(t, y, label=name.upper(), lw=1.6)
    ax.axhline(0.0, color="r", lw=0.8)
    ax.set_xlabel("t (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return save(fig, path)


def draw_positions(
    t: np.ndarray, panels: Mapping[str, np.ndarray], kinds: Sequence[str], path: str | Path
) -> Path:
    """Positions relative to the head (paper Fig. 6): one panel per title in ``panels``, each an
    array ``(T, n)`` of ``x_i - x_0`` for vehicles ``1..n``; ``kinds`` as :func:`vehicle_kinds`."""
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 3.8), sharey=True)
    axes = np.atleast_1d(axes)
    for ax, (title, rel) in zip(axes, panels.items(), strict=True):
        ax.plot(t, np.zeros_like(t), "k--", lw=1.0, label="head 0")
        for i in range(1, len(kinds)):
            cav = kinds[i] == "cav"
            ax.plot(t, rel[:, i - 1], lw=2.0 if cav else 1.0, label=("CAV " if cav else "HDV ") + str(i))
        ax.set_title(title)
        ax.set_xlabel("t (s)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("position relative to the head (m)")
    axes[-1].legend(fontsize=7, ncol=2)
    return save(fig, path)


class SafeSet(NamedTuple):
    """A safe set on a grid, as :func:`draw_regions` draws it."""

    magnitudes: np.ndarray  # (M,) m/s^2
    durations: np.ndarray  # (D,) s
    safe: np.ndarray  # (M, D), 1.0 safe / 0.0 not, [magnitude, duration]
    area: float  # m/s^2 x s


def draw_regions(regions: Mapping[str, SafeSet], scenario: str, path: str | Path) -> Path:
    """Overlay of the safe sets (paper Fig. 3). Regions are filled largest first, so nested
    regions read as layers (the paper's light M5 region around the dark M2 one), and every
    boundary is drawn on top as a line in its controller's colour."""
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    colors = dict(
        zip(regions, ["#08306b", "#6baed6", "#fd8d3c", "#74c476", "#9e9ac8", "#969696"], strict=False)
    )
    order = sorted(regions, key=lambda n: -regions[n].area)
    handles = []
    for layer, draw_fill in ((0, True), (1, False)):
        for name in order:
            r = regions[name]
            z = np.asarray(r.safe, dtype=np.float64).T  # rows: durations, cols: magnitudes
            x, y = r.magnitudes, r.durations
            if not (z.max() > 0 and min(z.shape) > 1):
                continue
            if draw_fill:
                ax.contourf(x, y, z, levels=[0.5, 1.5], colors=[colors[name]], alpha=0.85)
            else:
                ax.contour(
                    x, y, z, levels=[0.5], colors=[colors[name]], linewidths=2.0 - 0.2 * order.index(name)
                )
        if layer == 0:
            handles = [
                mpatches.Patch(color=colors[n], label=f"{n.upper()} (area {regions[n].area:.1f})")
                for n in regions
            ]
    ax.set_xlabel("disturbance magnitude (m/s^2)")
    ax.set_ylabel("disturbance duration (s)")
    ax.set_title(f"safety-guaranteed regions, {scenario}")
    ax.legend(handles=handles, fontsize=8, loc="upper right", framealpha=0.9)
    ax.grid(alpha=0.3)
    return save(fig, path)


def _edges(x: np.ndarray) -> np.ndarray:
    """Cell edges of grid points ``x`` (evenly spaced): midpoints, half a step beyond the ends."""
    x = np.asarray(x, dtype=np.float64)
    h = (x[1] - x[0]) / 2 if len(x) > 1 else 0.5
    return np.concatenate([x - h, x[-1:] + h])


def _outline(mask: np.ndarray, xe: np.ndarray, ye: np.ndarray) -> list[tuple[tuple[float, float], ...]]:
    """The cell edges between ``mask`` (``[x, y]``) and its outside, as ``((x0, x1), (y0, y1))``."""
    m = np.pad(mask, 1)
    out = []
    for i, j in zip(*np.nonzero(mask), strict=True):
        if not m[i, j + 1]:  # left neighbour (x - 1) is outside
            out.append(((xe[i], xe[i]), (ye[j], ye[j + 1])))
        if not m[i + 2, j + 1]:
            out.append(((xe[i + 1], xe[i + 1]), (ye[j], ye[j + 1])))
        if not m[i + 1, j]:
            out.append(((xe[i], xe[i + 1]), (ye[j], ye[j])))
        if not m[i + 1, j + 2]:
            out.append(((xe[i], xe[i + 1]), (ye[j + 1], ye[j + 1])))
    return out


def draw_over_reference(
    reference: SafeSet, bound: np.ndarray | None, regions: Mapping[str, SafeSet], scenario: str,
    path: str | Path,
) -> Path:
    """One panel per controller on the reference's grid: the reference's saved cells in grey, the
    controller's saved cells as blue squares (red crosses where the reference does not save the
    cell), and the necessary bound (``bound``, where given) as a dashed outline."""
    names = list(regions)
    fig, axes = plt.subplots(1, len(names), figsize=(3.2 * len(names) + 0.4, 3.4), squeeze=False)
    xe, ye = _edges(reference.magnitudes), _edges(reference.durations)
    ref = np.asarray(reference.safe, dtype=np.float64) > 0.5
    mx, dy = np.meshgrid(reference.magnitudes, reference.durations, indexing="ij")  # [magnitude, duration]
    for ax, name in zip(axes[0], names, strict=True):
        safe = np.asarray(regions[name].safe, dtype=np.float64) > 0.5
        ax.pcolormesh(xe, ye, ref.T.astype(np.float64), cmap=ListedColormap(["white", "#d0d0d0"]),
                      vmin=0, vmax=1, edgecolors="#f0f0f0", linewidth=0.3)
        if bound is not None:
            for (x0, x1), (y0, y1) in _outline(np.asarray(bound, dtype=np.float64) > 0.5, xe, ye):
                ax.plot([x0, x1], [y0, y1], color="#404040", linestyle="--", linewidth=1.0)
        inside, outside = safe & ref, safe & ~ref
        ax.scatter(mx[inside], dy[inside], marker="s", s=22, color="#1f77b4", label="saved")
        if outside.any():
            ax.scatter(mx[outside], dy[outside], marker="x", s=30, color="#d62728")
        ax.set_title(f"{name.upper()}: {int(safe.sum())} of {safe.size} (ref. {int(ref.sum())})", fontsize=9)
        ax.set_xlabel("magnitude (m/s^2)", fontsize=8)
        ax.tick_params(labelsize=7)
    axes[0][0].set_ylabel("duration (s)", fontsize=8)
    fig.suptitle(f"{scenario}: saved cells over the reference (grey)"
                 + ("; dashed: necessary bound" if bound is not None else ""), fontsize=9)
    return save(fig, path)


class Rate(NamedTuple):
    """An event rate with its confidence interval, as :func:`draw_rates` draws it."""

    rate: float
    lo: float
    hi: float


def draw_rates(
    rates: Mapping[str, Mapping[str, Rate]], title: str, path: str | Path, *, level: float = 0.95
) -> Path:
    """Grouped bars: one group per event (``rates[event][controller]``), one bar per controller,
    each with its interval ``[lo, hi]`` as an error bar (``safeplatoon stress``)."""
    events = list(rates)
    names = list(next(iter(rates.values()))) if rates else []
    fig, ax = plt.subplots(figsize=(max(5.0, 1.3 * len(events) * max(len(names), 1) * 0.5 + 2), 4.0))
    width = 0.8 / max(len(names), 1)
    palette = ["#08306b", "#6baed6", "#fd8d3c", "#74c476", "#9e9ac8", "#969696", "#e377c2", "#bcbd22"]
    x = np.arange(len(events))
    for j, name in enumerate(names):
        r = np.array([rates[e][name].rate for e in events])
        lo = np.array([rates[e][name].lo for e in events])
        hi = np.array([rates[e][name].hi for e in events])
        ax.bar(x + (j - (len(names) - 1) / 2) * width, r, width, yerr=np.vstack([r - lo, hi - r]),
               capsize=3, color=palette[j % len(palette)], label=name.upper())
    ax.set_xticks(x, [e.replace("_", " ") for e in events])
    ax.set_ylabel(f"fraction of episodes ({100 * level:g} % intervals)")
    ax.set_ylim(0, 1)
    ax.set_title(title)
    ax.legend(fontsize=8, framealpha=0.9)
    ax.grid(alpha=0.3, axis="y")
    return save(fig, path)


STRESS_EVENTS: tuple[str, ...] = ("collision", "violation", "relaxed")


def draw_stress_summary(
    summary: Mapping[str, Mapping[str, Any]], title: str, path: str | Path, *, level: float = 0.95
) -> Path:
    """:func:`draw_rates` of the collision, violation and relaxation rates with their intervals,
    per controller, from ``stress.json`` records (``{event}_rate``, ``{event}_ci``)."""
    rates = {
        key: {n: Rate(s[f"{key}_rate"], *s[f"{key}_ci"]) for n, s in summary.items()}
        for key in STRESS_EVENTS
    }
    return draw_rates(rates, title, path, level=level)


def draw_conformal(
    t: np.ndarray,
    truth: np.ndarray,
    a_hat: np.ndarray,
    C: float,
    *,
    kind: str,
    vehicle: int,
    eps: float,
    path: str | Path,
) -> Path:
    """Paper Fig. 2: truth, prediction and ``a_hat +- C`` of one vehicle (``kind`` ``"HDV"`` /
    ``"CAV"``) of one held-out rollout, with the absolute error against ``C`` below."""
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True, gridspec_kw={"height_ratios": [2, 1]})
    ax.fill_between(t, a_hat - C, a_hat + C, color="tab:orange", alpha=0.3, label=f"a_hat ± C (C = {C:.3g})")
    ax.plot(t, truth, color="k", lw=1.2, label="true acceleration")
    ax.plot(t, a_hat, color="tab:orange", lw=1.0, ls="--", label="prediction a_hat")
    ax.set_ylabel("acceleration (m/s²)")
    ax.set_title(f"Conformal prediction, {kind} {vehicle}, held-out rollout (eps = {eps:g})")
    ax.legend(loc="upper right", fontsize=8)
    ax2.plot(t, abs(truth - a_hat), color="tab:blue", lw=1.0, label="|a - a_hat|")
    ax2.axhline(C, color="tab:red", lw=1.0, ls=":", label="C")
    ax2.set_xlabel("time (s)")
    ax2.set_ylabel("abs. error (m/s²)")
    ax2.legend(loc="upper right", fontsize=8)
    return save(fig, path)


def draw_training_curves(
    curves: Mapping[str, tuple[Sequence[float], Sequence[float]]], path: str | Path
) -> Path:
    """Episode return (y) over training episodes (x), one line per label (paper Fig. 7)."""
    fig, ax = plt.subplots(figsize=(6.0, 3.8))
    for label, (xs, ys) in curves.items():
        ax.plot(xs, ys, label=label, lw=1.4)
    ax.set_xlabel("training episodes")
    ax.set_ylabel("episode return")
    ax.set_title("Accumulated training reward per episode")
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend()
    return save(fig, path)


# ---------------------------------------------------------------------------------- animation
def platoon_positions(s: np.ndarray, vehicle_length: float = VEHICLE_LENGTH) -> np.ndarray:
    """Front-bumper positions relative to the head, ``(..., n+1)`` for vehicles ``0..n``, from the
    bumper-to-bumper spacings ``s (..., n)``: ``x_i - x_0 = -(s_1 + ... + s_i) - i l`` with the
    drawn length ``l`` (a collision, ``s_i <= 0``, shows as overlapping boxes)."""
    s = np.asarray(s, dtype=np.float64)
    i = np.arange(1, s.shape[-1] + 1)
    rel = -(np.cumsum(s, axis=-1) + i * vehicle_length)
    return np.concatenate([np.zeros((*s.shape[:-1], 1)), rel], axis=-1)


def frame_stride(T: int, max_frames: int = MAX_FRAMES) -> int:
    """Steps between frames so that a ``T``-step run has at most ``max_frames`` frames."""
    if max_frames < 1:
        raise ValueError(f"max_frames must be >= 1, got {max_frames}")
    return max(1, math.ceil(T / max_frames))


class _GifWriter(PillowWriter):
    """matplotlib's ``PillowWriter``, for frames drawn by blitting (:func:`animate_platoon`):

    - a frame is the canvas as it stands (``buffer_rgba``), not a fresh ``savefig``, so only the
      moving artists are drawn per frame (measured: 20 s -> about 2 s for 101 frames of 5 lanes);
    - every frame is mapped, without dithering, onto one palette (quantised from the first frame):
      re-quantising each frame on its own gives each a different palette, so each is stored whole
      (measured: 620 KB vs 70 KB for a 1000-step run)."""

    def setup(self, fig: plt.Figure, outfile: str, dpi: float | None = None) -> None:
        super().setup(fig, outfile, dpi=dpi)
        self._palette: Image.Image | None = None

    def grab_frame(self, **savefig_kwargs: object) -> None:
        im = Image.fromarray(np.asarray(self.fig.canvas.buffer_rgba())).convert("RGB")
        if self._palette is None:
            self._palette = im.quantize(colors=255, method=Image.Quantize.MEDIANCUT)
        self._frames.append(im.quantize(palette=self._palette, dither=Image.Dither.NONE))


def animate_platoon(
    t: np.ndarray,
    x_rel: np.ndarray,
    kinds: Sequence[str],
    path: str | Path,
    *,
    lanes: Sequence[str] | None = None,
    title: str = "",
    vehicle_length: float = VEHICLE_LENGTH,
    stride: int | None = None,
    fps: int = FPS,
) -> Path:
    """Animated GIF of the platoon on the road: vehicles as boxes coloured by kind (head / HDV /
    CAV), positions relative to the head (the head's front bumper at 0, driving to the right),
    a time stamp; a box overlapping the one ahead (a collision) gets a red outline.

    ``t (T,)``; ``x_rel (T, n+1)`` or ``(T, L, n+1)`` front-bumper positions (one lane per
    controller, e.g. from :func:`platoon_positions`); ``kinds (n+1,)``; ``lanes`` labels the
    ``L`` lanes. Every ``stride``-th step is a frame, and the last one (default
    :func:`frame_stride` of the ``T - 1`` steps: a 1000-step run, 1001 states, is drawn every 10th
    step, 101 frames, 10 s at :data:`FPS`, 70-180 KB), written through matplotlib's ``PillowWriter``."""
    t = np.asarray(t, dtype=np.float64)
    x = np.asarray(x_rel, dtype=np.float64)
    if x.ndim == 2:
        x = x[:, None, :]
    T, L, N = x.shape
    if t.shape != (T,) or len(kinds) != N:
        raise ValueError(f"t {t.shape}, x_rel {x.shape} and kinds ({len(kinds)}) do not match")
    if not np.isfinite(x).all():
        raise ValueError("x_rel has non-finite positions")
    lanes = list(lanes) if lanes is not None else [""] * L
    if len(lanes) != L:
        raise ValueError(f"{len(lanes)} lane labels for {L} lanes")
    stride = frame_stride(T - 1) if stride is None else stride
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    frames = list(range(0, T, stride))
    if frames[-1] != T - 1:
        frames.append(T - 1)
    lo, hi = float(x.min()) - vehicle_length - 5.0, float(x.max()) + 5.0
    box_h = 0.5  # lane heights are 1
    fig, ax = plt.subplots(figsize=(8.0, 1.5 + 0.5 * L), dpi=80)
    ax.set_xlim(lo, hi)
    ax.set_ylim(-0.5, L - 0.5)
    ax.set_yticks(range(L), [s.upper() for s in lanes])
    ax.invert_yaxis()
    ax.set_xlabel("position relative to the head (m)")
    ax.set_title(title, fontsize=10, loc="left")
    stamp = ax.set_title("", fontsize=10, loc="right", family="monospace")
    for k in range(L + 1):
        ax.axhline(k - 0.5, color="#bbbbbb", lw=0.8)
    boxes: list[list[mpatches.Rectangle]] = []
    for k in range(L):
        row = []
        for i in range(N):
            r = mpatches.Rectangle(
                (x[0, k, i] - vehicle_length, k - box_h / 2), vehicle_length, box_h,
                facecolor=KIND_COLORS[kinds[i]], edgecolor="none", lw=1.5, antialiased=False,
            )
            ax.add_patch(r)
            row.append(r)
        boxes.append(row)
    handles = [mpatches.Patch(color=c, label=k if k == "head" else k.upper())
               for k, c in KIND_COLORS.items() if k in kinds]
    handles.append(mpatches.Patch(facecolor="white", edgecolor="red", label="spacing <= 0 (collision)"))
    ax.legend(handles=handles, fontsize=7, loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=len(handles),
              frameon=False, handlelength=1.2, columnspacing=1.0, borderaxespad=0.1)
    gap = x[:, :, :-1] - vehicle_length - x[:, :, 1:]  # (T, L, n) = s_i
    fig.tight_layout()

    moving = [*(r for row in boxes for r in row), stamp]
    for art in moving:
        art.set_animated(True)  # left out of the background, drawn per frame
    fig.canvas.draw()
    background = fig.canvas.copy_from_bbox(fig.bbox)

    def write(tmp: str) -> None:
        writer = _GifWriter(fps=fps)
        with writer.saving(fig, tmp, fig.dpi):
            for k_t in frames:
                fig.canvas.restore_region(background)
                for k in range(L):
                    for i in range(N):
                        r = boxes[k][i]
                        r.set_x(x[k_t, k, i] - vehicle_length)
                        r.set_edgecolor("red" if i > 0 and gap[k_t, k, i - 1] <= 0 else "none")
                stamp.set_text(f"t = {t[k_t]:5.1f} s")
                for art in moving:
                    fig.draw_artist(art)
                writer.grab_frame()

    write_with(path, write)
    plt.close(fig)
    return Path(path)


def animate_trajectory(
    traj: Trajectory,
    cfg: PlatoonConfig,
    path: str | Path,
    *,
    envs: Sequence[int] = (0,),
    lanes: Sequence[str] | None = None,
    title: str = "",
    stride: int | None = None,
) -> Path:
    """:func:`animate_platoon` of the environments ``envs`` of a recorded run (one lane each),
    steps ``0..T`` (the final state included)."""
    idx = list(envs)
    s = np.concatenate([traj.s[:, idx].numpy(), traj.final_s[idx].numpy()[None]], axis=0)
    t = np.arange(s.shape[0]) * traj.dt
    return animate_platoon(
        t, platoon_positions(s), vehicle_kinds(cfg), path, lanes=lanes, title=title, stride=stride
    )
