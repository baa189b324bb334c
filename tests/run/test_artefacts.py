"""Artefacts: the confidence interval by hand, labelled plots, a real-time gif, the labelled transfer grid."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from cibc_jax.run import artefacts
from cibc_jax.run import run_dir as rd
from paths import TESTS

HERE = TESTS


def test_mean_and_student_t_interval_by_hand():
    mean, half = artefacts.mean_and_ci(np.array([[1.0, 2.0, 3.0], [5.0, 5.0, 5.0]]))
    np.testing.assert_allclose(mean, [2.0, 5.0])
    # s = 1, n = 3: t_{0.975, 2} = 4.302653 -> 4.302653 / sqrt(3)
    np.testing.assert_allclose(half, [4.302653 / np.sqrt(3), 0.0], rtol=1e-6)
    mean, half = artefacts.mean_and_ci(np.array([[4.0]]))
    assert mean[0] == 4.0 and half[0] == 0.0
    mean, half = artefacts.mean_and_ci(np.array([[1.0, np.nan, 3.0]]))  # a seed without the evaluation
    np.testing.assert_allclose(mean, [2.0])
    np.testing.assert_allclose(half, [12.706205 * np.sqrt(2) / np.sqrt(2)], rtol=1e-6)


def _run(path, evals, task="walker_walk"):
    os.makedirs(path, exist_ok=True)
    with open(os.path.join(path, rd.CONFIG), "w") as f:
        json.dump({"task": task, "seeds": 3, "num_envs": 1}, f)
    with open(os.path.join(path, rd.METRICS), "w") as f:
        for frames, returns in evals:
            f.write(json.dumps({"kind": "eval", "frames": frames, "eval_return": returns}) + "\n")
    return path


def test_plot_labels_its_band_and_reports_runs_without_evaluations(tmp_path):
    a = _run(str(tmp_path / "a"), [(1000, [1.0, 2.0, 3.0]), (2000, [4.0, 5.0, 6.0])])
    empty = _run(str(tmp_path / "empty"), [])
    out = str(tmp_path / "plot.png")
    skipped = artefacts.plot_runs([a, empty], out, title="walker_walk")
    assert skipped == [empty] and os.path.getsize(out) > 0
    assert artefacts.band_label(3) == "mean ± 95% CI over 3 seeds (Student t)"
    proc = subprocess.run([sys.executable, os.path.join(HERE, "..", "experiments", "plot.py"), a, empty, "--out", out],
                          capture_output=True, text=True)
    assert proc.returncode == 0 and f"left out (no evaluation yet): {empty}" in proc.stderr


def test_video_plays_at_the_given_frame_time(tmp_path):
    frames = np.random.default_rng(0).integers(0, 255, (5, 8, 8, 3), dtype=np.uint8)
    path = str(tmp_path / "v.gif")
    artefacts.video(path, frames, frame_seconds=0.05)
    im = Image.open(path)
    assert im.n_frames == 5 and im.info["duration"] == 50


def test_transfer_grid_has_a_column_per_image_kind(tmp_path):
    obs = np.random.default_rng(1).integers(0, 255, (2, 16, 16, 9), dtype=np.uint8)
    columns = {"style (SR)": obs[..., -3:], "content (CR)": obs[..., :3]}
    path = str(tmp_path / "t.png")
    artefacts.transfer_grid(path, obs, columns)
    assert Image.open(path).size[0] > 3 * 16


@pytest.mark.parametrize("kinds", [1, 2])
def test_transfer_grid_title_fits_its_width_with_one_branch_or_both(tmp_path, monkeypatch, kinds):
    """With one branch (the style or content ablation) the grid is two columns wide; its title wraps
    to that width instead of running past both sides."""
    import matplotlib.figure
    clipped, titles, saved = [], [], matplotlib.figure.Figure.savefig

    def spy(fig, *args, **kwargs):
        clipped.extend(artefacts.clipped_text(fig))
        titles.append(fig.get_suptitle())
        return saved(fig, *args, **kwargs)
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", spy)
    obs = np.random.default_rng(1).integers(0, 255, (4, 16, 16, 9), dtype=np.uint8)
    columns = dict(list({"style transfer (SR)": obs[..., -3:], "content transfer (CR)": obs[..., :3]}.items())[:kinds])
    artefacts.transfer_grid(str(tmp_path / "t.png"), obs, columns)
    assert clipped == []
    assert "style transfer (SR)" in titles[0] and ("content transfer (CR)" in titles[0]) == (kinds == 2)


def test_clipped_text_finds_a_title_past_the_canvas():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(2, 2))
    ax.set_title("a title far wider than the two inches of this figure, cut off at both sides")
    ax.set_xlabel("frames")
    fig.tight_layout()
    assert artefacts.clipped_text(fig) == ["a title far wider than the two inches of this figure, cut off at both sides"]
    plt.close(fig)


def test_clipped_text_counts_only_what_is_drawn():
    """Tick labels beyond the axis limits, the title of hidden axes and the labels of axes turned off
    exist as artists but are never drawn: no false alarm from them."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot([0, 10000, 20000], [1, 2, 3])   # matplotlib makes ticks at -2500 and 22500, outside the view
    fig.tight_layout()
    assert artefacts.clipped_text(fig) == []
    hidden = fig.add_axes((0.9, 0.9, 0.1, 0.1))
    hidden.set_title("a title of hidden axes, far wider than the figure it would be drawn in " * 3)
    hidden.set_visible(False)
    off = fig.add_axes((0.95, 0.0, 0.1, 0.1))
    off.axis("off")
    assert artefacts.clipped_text(fig) == []
    plt.close(fig)


def _axes_of(monkeypatch):
    """Capture the matplotlib axes plot_runs draws on."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    drawn = []
    real = plt.subplots

    def spy(*a, **k):
        fig, ax = real(*a, **k)
        drawn.append(ax)
        return fig, ax
    monkeypatch.setattr(plt, "subplots", spy)
    return drawn


def test_a_one_evaluation_curve_draws_a_marker_and_the_band_stays_in_the_return_range(tmp_path, monkeypatch):
    drawn = _axes_of(monkeypatch)
    one = _run(str(tmp_path / "one"), [(1000, [5.0, 400.0, 995.0])])
    artefacts.plot_runs([one], str(tmp_path / "one.png"))
    ax = drawn[-1]
    assert ax.lines[0].get_marker() == "o" and len(ax.lines[0].get_xdata()) == 1
    low = _run(str(tmp_path / "low"), [(1000, [0.0, 10.0, 900.0]), (2000, [1.0, 5.0, 999.0])])
    artefacts.plot_runs([low], str(tmp_path / "low.png"))
    band = drawn[-1].collections[0].get_paths()[0].vertices[:, 1]
    # unclipped the 95% band would reach about -1100 and +1700
    assert band.min() >= 0.0 and band.max() <= 1000.0


def test_plot_refuses_runs_of_different_tasks_unless_asked(tmp_path):
    a = _run(str(tmp_path / "a"), [(1000, [1.0, 2.0, 3.0])])
    b = _run(str(tmp_path / "b"), [(1000, [1.0, 2.0, 3.0])], task="cheetah_run")
    script = os.path.join(HERE, "..", "experiments", "plot.py")
    out = str(tmp_path / "x.png")
    refused = subprocess.run([sys.executable, script, a, b, "--out", out], capture_output=True, text=True)
    assert refused.returncode == 2 and "different tasks" in refused.stderr and "--mixed-tasks" in refused.stderr
    assert not os.path.exists(out)
    mixed = subprocess.run([sys.executable, script, a, b, "--out", out, "--mixed-tasks"], capture_output=True,
                           text=True)
    assert mixed.returncode == 0 and os.path.exists(out), mixed.stderr


def test_a_flat_curve_is_drawn_flat(tmp_path, monkeypatch):
    """The y axis spans at least 100 (a return of 327 to 329 does not fill the height), inside 0..1000."""
    assert artefacts.y_limits(327.0, 329.0) == (278.0, 378.0)
    assert artefacts.y_limits(0.0, 3.0) == (0.0, 100.0) and artefacts.y_limits(990.0, 1000.0) == (900.0, 1000.0)
    assert artefacts.y_limits(100.0, 700.0) == (100.0, 700.0)
    drawn = _axes_of(monkeypatch)
    flat = _run(str(tmp_path / "flat"), [(1000, [327.0, 328.0, 329.0]), (2000, [328.0, 328.5, 329.0])])
    artefacts.plot_runs([flat], str(tmp_path / "flat.png"))
    low, high = drawn[-1].get_ylim()
    assert high - low >= 100.0 and low <= 327.0 and high >= 329.0
