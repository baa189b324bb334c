"""TensorBoard event files beside `metrics.jsonl` (which stays the source of truth).

`RUN/tb/seed_K/` holds seed K's scalars (every numeric metric of the train rows as `train/NAME`,
the evaluation return as `eval/return`, all at their frames), so TensorBoard overlays the seeds;
`RUN/tb/seed_0/` also holds images: frames of each evaluation's first episode (`eval/episode`)
and, at the end, the transfer picture where the agent has one. Written with tensorboardX (a
dependency of the package; where it is missing, e.g. a bare GPU image, the run says so once and
writes no events).
"""
from __future__ import annotations

import os

import numpy as np

SKIP = {"kind", "iteration", "logged_at", "frames", "eval", "device"}


def available() -> bool:
    try:
        import tensorboardX  # noqa: F401
    except ImportError:
        return False
    return True


class EventWriter:
    """Per-seed `tensorboardX.SummaryWriter`s under `RUN/tb/`."""

    def __init__(self, run_path: str, seeds: int):
        from tensorboardX import SummaryWriter
        self.writers = [SummaryWriter(os.path.join(run_path, "tb", f"seed_{s}"), flush_secs=30) for s in range(seeds)]

    def rows(self, rows) -> None:
        for row in rows:
            step = int(row["frames"])
            for name, value in row.items():
                if name in SKIP:
                    continue
                tag = ("eval/" + name[len("eval_"):] if name.startswith("eval_return") else f"{row['kind']}/{name}")
                values = value if isinstance(value, list) else [value] * len(self.writers)
                for writer, v in zip(self.writers, values):
                    if isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v):
                        writer.add_scalar(tag, float(v), step)

    def image(self, tag: str, image: np.ndarray, frames: int) -> None:
        """An (H, W, 3) uint8 image in seed 0's events."""
        self.writers[0].add_image(tag, np.asarray(image), int(frames), dataformats="HWC")

    def episode(self, video: np.ndarray, frames: int, shown: int = 8) -> None:
        """`shown` evenly spaced frames of an episode (T, H, W, 3), side by side."""
        video = np.asarray(video)
        picks = np.linspace(0, len(video) - 1, min(shown, len(video))).round().astype(int)
        self.image("eval/episode", np.concatenate(list(video[picks]), axis=1), frames)

    def close(self) -> None:
        for writer in self.writers:
            writer.close()
