"""Run artefacts, I/O only: the learning curve, the eval video and the transfer-network picture."""
from __future__ import annotations

import os
from typing import Sequence

import numpy as np

from cibc_jax.run import run_dir as rd

CI_METHOD = "Student t"
# Every DMC task's return lies here: rewards in [0, 1] per control step, 1000 control steps.
RETURN_RANGE = (0.0, 1000.0)


def mean_and_ci(returns: np.ndarray, level: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """Mean over seeds (axis 1) and the half-width of a Student-t confidence interval at `level`.

    half-width = t_{(1+level)/2, n-1} * s / sqrt(n) with the sample std s (ddof 1); 0 for
    one seed. NaN entries (a seed without that evaluation) are left out.
    """
    from scipy import stats

    returns = np.asarray(returns, float)
    n = np.sum(np.isfinite(returns), axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.nanmean(returns, axis=1) if returns.size else np.zeros(returns.shape[0])
        std = np.nanstd(returns, axis=1, ddof=1) if returns.shape[1] > 1 else np.zeros(returns.shape[0])
        t = stats.t.ppf((1 + level) / 2, np.maximum(n - 1, 1))
        half = np.where(n > 1, t * std / np.sqrt(np.maximum(n, 1)), 0.0)
    return mean, half


def band_label(seeds: int) -> str:
    return (f"mean ± 95% CI over {seeds} seeds ({CI_METHOD})" if seeds > 1 else "1 seed (no interval)")


BAND_COLOURS = ("gray", "tab:brown", "tab:olive")   # published references, each its own shade
MIN_Y_SPAN = 100.0   # returns: a flat curve (327 to 329) is drawn flat, not across the whole height


def y_limits(low: float, high: float, span: float = MIN_Y_SPAN, bounds=RETURN_RANGE) -> tuple[float, float]:
    """(low, high) widened about its middle to at least `span`, moved inside `bounds` where it fits."""
    if high - low >= span:
        return low, high
    middle = (low + high) / 2
    low, high = middle - span / 2, middle + span / 2
    if low < bounds[0]:
        low, high = bounds[0], bounds[0] + span
    elif high > bounds[1]:
        low, high = bounds[1] - span, bounds[1]
    return low, high


PROBE_LINES = {"style_sensitivity": ("style sensitivity", "-"), "denoising_factor": ("denoising factor", (0, (5, 1))),
               "content_r2_default": ("content R², default", "--"), "content_r2_shifted": ("content R², shifted", ":"),
               "style_r2": ("style R²", "-.")}


def probe_panel(ax, run: str) -> bool:
    """The run's probe rows (`--probe-every`) as lines over frames, means over seeds; False if it has none."""
    rows = sorted(rd.read_rows(run, "probe"), key=lambda r: r["frames"])
    if not rows:
        return False
    frames = [r["frames"] for r in rows]
    for name, (label, style) in PROBE_LINES.items():
        values = [np.nanmean([np.nan if v is None else v for v in r.get(name) or [np.nan]]) for r in rows]
        ax.plot(frames, values, linestyle=style, marker="o", markersize=3, label=label)
    ax.axhline(0.0, color="gray", linewidth=0.6)
    low, high = ax.get_ylim()
    ax.set_ylim(max(low, -1.0), max(high, 1.05))   # an R² far below 0 says "not decodable": clipped at -1
    ax.set_xlabel("env frames")
    ax.set_ylabel("encoder probe")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.22), fontsize=7, frameon=False, ncol=2)
    return True


def plot_runs(run_dirs: Sequence[str], path: str, labels: Sequence[str] | None = None, title: str = "",
              references: dict[str, float] | None = None, bands: dict | None = None,
              probe: bool = False) -> list[str]:
    """Overlay the eval curves (mean and 95% CI over seeds) of several runs (each colour shift a run
    evaluated under, `eval_return_color_<set>`, dashed in the run's colour), with dashed horizontal
    `references` (label -> return, e.g. a random policy) and grey reference `bands` (label ->
    (frames, mean, half-width), e.g. a published curve); returns the runs left out because they
    have no evaluation yet. The x axis ends at the runs' last frame where they have any."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with_probe = probe and len(run_dirs) == 1 and bool(rd.read_rows(run_dirs[0], "probe"))
    if with_probe:   # a second panel below: the encoder probe's figures
        fig, (ax, probe_ax) = plt.subplots(2, 1, figsize=(6, 7), gridspec_kw={"height_ratios": [3, 2]})
    else:
        fig, ax = plt.subplots(figsize=(6, 4))
    skipped, seed_counts, last = [], set(), 0
    for k, (label, (frames, mean, half)) in enumerate((bands or {}).items()):
        frames, mean, half = (np.asarray(v, float) for v in (frames, mean, half))
        shade = BAND_COLOURS[k % len(BAND_COLOURS)]
        ax.fill_between(frames, np.clip(mean - half, *RETURN_RANGE), np.clip(mean + half, *RETURN_RANGE),
                        color=shade, alpha=0.18, linewidth=0)
        ax.plot(frames, mean, color=shade, linestyle=":", linewidth=1.2, label=label)
    for i, run in enumerate(run_dirs):
        label = labels[i] if labels else os.path.basename(os.path.normpath(run))
        colour = None
        for key in rd.eval_keys(run):   # the default colours' curve, then each colour shift's, dashed
            frames, returns = rd.eval_curve(run, key)
            if len(frames) == 0:
                if key == rd.EVAL_RETURN:
                    skipped.append(run)
                    break
                continue
            mean, ci = mean_and_ci(returns)
            low, high = np.clip(mean - ci, *RETURN_RANGE), np.clip(mean + ci, *RETURN_RANGE)  # returns cannot leave it
            n = returns.shape[1]
            shift = key[len(rd.SHIFTED_RETURN):] if key != rd.EVAL_RETURN else None
            name = f"{label}{f', DMC-GB color_{shift}' if shift else ''} ({n} seed{'s' if n != 1 else ''})"
            line, = ax.plot(frames, mean, label=name, marker="o" if len(frames) == 1 else None, color=colour,
                            linestyle="--" if shift else "-")
            colour = line.get_color()
            if len(frames) == 1:  # one evaluation: a marker, and the interval as an error bar
                ax.errorbar(frames, mean, yerr=[mean - low, high - mean], color=colour, capsize=3)
            ax.fill_between(frames, low, high, alpha=0.12 if shift else 0.25, color=colour)
            seed_counts.add(n)
            last = max(last, float(np.max(frames)))
    if bands and last:  # a published band runs to 1M frames; show it over the runs' span (and a bit)
        ax.set_xlim(0, last * 1.05)
    for label, value in (references or {}).items():
        ax.axhline(value, linestyle="--", color="gray", linewidth=1)
        ax.annotate(label, (0, value), xycoords=("axes fraction", "data"), fontsize=7, color="gray",
                    xytext=(4, 3), textcoords="offset points")
    ax.set_ylim(*y_limits(*ax.get_ylim()))
    ax.set_xlabel("env frames")
    ax.set_ylabel("eval return")
    band = band_label(seed_counts.pop()) if len(seed_counts) == 1 else f"mean ± 95% CI over seeds ({CI_METHOD})"
    ax.set_title(f"{title}\n{band}" if title else band, fontsize=9)
    if ax.lines:  # below the axes, so that the curves stay visible however many there are
        entries = len(ax.get_legend_handles_labels()[1])
        fig.set_size_inches(6, (7 if with_probe else 4) + 0.17 * entries)
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), fontsize=7, frameon=False)
    if with_probe:
        probe_panel(probe_ax, run_dirs[0])
        if last:
            probe_ax.set_xlim(ax.get_xlim())
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return skipped


def learning_curve(run: str) -> None:
    """RUN/curve.png from RUN's eval rows."""
    task = rd.read_config_json(run)["task"]
    plot_runs([run], os.path.join(run, rd.CURVE), labels=[task], title=task, probe=True)


def video(path: str, frames: np.ndarray, frame_seconds: float) -> None:
    """Frames (T, H, W, 3) uint8 -> an animated gif showing each frame for `frame_seconds`
    (the task's control timestep x action repeat, so the gif plays in real time)."""
    import imageio.v3 as iio

    frames = np.asarray(frames, np.uint8)
    # GIF delays are whole centiseconds; imageio's pillow plugin takes milliseconds.
    iio.imwrite(path, list(frames), extension=".gif", duration=max(10, round(frame_seconds * 100) * 10), loop=0)


def clipped_text(fig) -> list[str]:
    """The texts a matplotlib figure draws (titles, labels, legends, the tick labels in view) that
    extend past its canvas: each would be cut off in the saved picture. Only what the renderer is
    asked to draw counts: tick labels beyond the axis limits, hidden axes and axes turned off draw
    nothing."""
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    drawn, draw_text = [], renderer.draw_text

    def record(gc, x, y, s, prop, angle, ismath=False, mtext=None):
        if mtext is not None and mtext not in drawn:
            drawn.append(mtext)
        return draw_text(gc, x, y, s, prop, angle, ismath=ismath, mtext=mtext)
    renderer.draw_text = record
    try:
        fig.draw(renderer)
    finally:
        del renderer.draw_text
    width, height = fig.canvas.get_width_height()
    out = []
    for text in drawn:
        if not text.get_text().strip():
            continue
        box = text.get_window_extent(renderer)
        if box.x0 < -0.5 or box.y0 < -0.5 or box.x1 > width + 0.5 or box.y1 > height + 0.5:
            out.append(text.get_text())
    return out


def wrapped(text: str, width_inches: float, fontsize: float) -> str:
    """`text` with each line broken at spaces to fit `width_inches` at `fontsize` points (a character
    taken as 0.6 of the size: wider than the default sans font's average)."""
    import textwrap
    chars = max(20, int(width_inches * 72 / (0.6 * fontsize)))
    return "\n".join(textwrap.fill(line, chars) for line in text.split("\n"))


def transfer_grid(path: str, observations: np.ndarray, columns: dict[str, np.ndarray]) -> None:
    """A labelled grid: one row per observation (its newest RGB frame), then each named column
    (uint8 RGB images (B, H, W, 3), e.g. `agent.transfer_images`)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    observations = np.asarray(observations)[..., -3:]
    names = ["observation"] + list(columns)
    rows = observations.shape[0]
    fig, axes = plt.subplots(rows, len(names), figsize=(1.9 * len(names), 1.9 * rows), squeeze=False)
    for i in range(rows):
        cells = [observations[i]] + [np.asarray(columns[name])[i] for name in columns]
        for j, cell in enumerate(cells):
            axes[i, j].imshow(cell, interpolation="nearest")
            axes[i, j].set_xticks([])
            axes[i, j].set_yticks([])
            if i == 0:
                axes[i, j].set_title(names[j], fontsize=8)
    says = {"style transfer (SR)": "style transfer (SR): row i's content with per-channel statistics (colour, "
                                   "contrast) halfway to row B-1-i's",
            "content transfer (CR)": "content transfer (CR): row B-1-i's content with row i's statistics"}
    lines = [says[name] for name in columns if name in says]   # only the branches the grid shows
    title = ";\n".join(lines) + (" (through the transfer networks being trained)" if lines else "")
    if title:
        fig.suptitle(wrapped(title, fig.get_figwidth() * 0.95, 7), fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
