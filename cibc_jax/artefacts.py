"""Run artefacts: the learning curve, the eval video, and the transfer-network picture."""
from __future__ import annotations

import json
import os

import numpy as np


def read_metrics(run_dir: str) -> list[dict]:
    path = os.path.join(run_dir, "metrics.jsonl")
    if not os.path.isfile(path):
        return []
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def eval_curve(run_dir: str) -> tuple[np.ndarray, np.ndarray]:
    """(frames (T,), eval returns (T, seeds)) from a run's metrics.jsonl."""
    rows = [r for r in read_metrics(run_dir) if "eval_return" in r]
    if not rows:
        return np.zeros(0), np.zeros((0, 0))
    return np.array([r["frames"] for r in rows]), np.array([r["eval_return"] for r in rows], float)


def mean_and_ci(returns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean over seeds and the half-width of a normal 95% confidence interval (0 for one seed)."""
    mean = returns.mean(1)
    if returns.shape[1] < 2:
        return mean, np.zeros_like(mean)
    return mean, 1.96 * returns.std(1, ddof=1) / np.sqrt(returns.shape[1])


def plot_runs(run_dirs: list[str], path: str, labels: list[str] | None = None, title: str = "") -> None:
    """Overlay the eval curves (mean and 95% CI over seeds) of several runs."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for i, run_dir in enumerate(run_dirs):
        frames, returns = eval_curve(run_dir)
        if len(frames) == 0:
            continue
        mean, ci = mean_and_ci(returns)
        label = labels[i] if labels else os.path.basename(os.path.normpath(run_dir))
        ax.plot(frames, mean, label=f"{label} ({returns.shape[1]} seeds)")
        ax.fill_between(frames, mean - ci, mean + ci, alpha=0.25)
    ax.set_xlabel("env frames")
    ax.set_ylabel("eval return")
    ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def learning_curve(run_dir: str) -> None:
    with open(os.path.join(run_dir, "config.json")) as f:
        task = json.load(f)["task"]
    plot_runs([run_dir], os.path.join(run_dir, "curve.png"), labels=[task], title=task)


def video(path: str, frames: np.ndarray, fps: int = 30) -> None:
    """Frames (T, H, W, 3) uint8 -> an animated gif."""
    import imageio.v2 as imageio
    imageio.mimsave(path, list(np.asarray(frames, np.uint8)), duration=1.0 / fps, loop=0)


def _to_image(x: np.ndarray) -> np.ndarray:
    """A map (H, W, C>=3) -> uint8 RGB of its newest frame, min-max scaled for display."""
    x = np.asarray(x, np.float32)[..., -3:]
    lo, hi = x.min(), x.max()
    return ((x - lo) / max(hi - lo, 1e-8) * 255).astype(np.uint8)


def transfer_grid(path: str, carry, cfg, derived) -> None:
    """Rows of (observation, style-transferred map, content-transferred map) for a few observations."""
    import imageio.v2 as imageio
    import jax
    import jax.numpy as jnp

    from cibc_jax.agent.contrastive import content_randomize, style_randomize
    from cibc_jax.agent.losses import to_unit

    agents = jax.tree.map(lambda x: x[0] if getattr(x, "ndim", 0) else x, carry.agents)
    m = agents.modules
    obs = np.asarray(carry.env_state.obs[: min(4, carry.env_state.obs.shape[0])])
    images = to_unit(jnp.asarray(obs))
    source = images[::-1]  # each row takes its style/content from another observation
    rows = []
    for i in range(obs.shape[0]):
        cells = [obs[i][..., -3:]]
        if agents.style is not None:
            y = m.transfer.apply({"params": agents.style["net"]}, images[i:i + 1])
            y_src = m.transfer.apply({"params": agents.style["net"]}, source[i:i + 1])
            cells.append(_to_image(style_randomize(y, y_src, 0.5)[0]))
        if agents.content is not None:
            y = m.transfer.apply({"params": agents.content["net"]}, images[i:i + 1])
            y_src = m.transfer.apply({"params": agents.content["net"]}, source[i:i + 1])
            cells.append(_to_image(content_randomize(y, y_src)[0]))
        rows.append(np.concatenate(cells, 1))
    grid = np.concatenate(rows, 0)
    imageio.imwrite(path, np.repeat(np.repeat(grid, 2, 0), 2, 1))
