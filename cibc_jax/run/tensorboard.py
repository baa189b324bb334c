"""TensorBoard event files beside `metrics.jsonl` (which stays the source of truth).

`RUN/tb/seed_K/` holds seed K's scalars (every numeric metric of the train rows as `train/NAME`,
the evaluation return as `eval/return` and under each colour shift as `eval/return_color_SET`, all
at their frames), so TensorBoard overlays the seeds;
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
    """Per-seed `tensorboardX.SummaryWriter`s under `RUN/tb/`, each made at its first event (so a
    resumed run that logs nothing new leaves no empty event file).

    tensorboardX writes from its own thread; an error there (a full disk) would print a traceback
    and stop that thread's writes. Each writer's file writer is wrapped so that the error is caught
    in that thread and raised by the next `rows` or `image` call, in the caller's thread (where
    `diskfull.writing` turns it into one line). Nothing process-wide (`threading.excepthook`) changes."""

    def __init__(self, run_path: str, seeds: int):
        import tensorboardX  # noqa: F401  (fails here, not at the first row, where it is missing)
        self.run_path, self.failure = run_path, None
        self.writers: list = [None] * seeds

    def _writer(self, seed: int):
        if self.writers[seed] is None:
            from tensorboardX import SummaryWriter
            writer = SummaryWriter(os.path.join(self.run_path, "tb", f"seed_{seed}"), flush_secs=30)
            # tensorboardX 2.6's writer thread calls its EventsWriter's write_event and flush.
            events_writer = getattr(getattr(getattr(writer, "file_writer", None), "event_writer", None), "_ev_writer", None)
            if events_writer is not None:
                self._guard(events_writer)
            self.writers[seed] = writer
        return self.writers[seed]

    def _guard(self, events_writer) -> None:
        """The writer thread's calls (`write_event`, `flush`) keep their first error for the caller."""
        for name in ("write_event", "flush"):
            method = getattr(events_writer, name)

            def guarded(*args, _method=method, **kwargs):
                try:
                    return _method(*args, **kwargs)
                except Exception as err:   # in tensorboardX's thread: kept, raised in ours
                    self.failure = self.failure or err
            setattr(events_writer, name, guarded)

    def _raise_failure(self) -> None:
        if self.failure is not None:
            raise self.failure

    def rows(self, rows) -> None:
        self._raise_failure()
        for row in rows:
            step = int(row["frames"])
            for name, value in row.items():
                if name in SKIP:
                    continue
                tag = ("eval/" + name[len("eval_"):] if name.startswith("eval_return") else f"{row['kind']}/{name}")
                values = value if isinstance(value, list) else [value] * len(self.writers)
                for seed, v in enumerate(values[:len(self.writers)]):
                    if isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v):
                        self._writer(seed).add_scalar(tag, float(v), step)

    def image(self, tag: str, image: np.ndarray, frames: int) -> None:
        """An (H, W, 3) uint8 image in seed 0's events."""
        self._raise_failure()
        self._writer(0).add_image(tag, np.asarray(image), int(frames), dataformats="HWC")

    def episode(self, video: np.ndarray, frames: int, shown: int = 8) -> None:
        """`shown` evenly spaced frames of an episode (T, H, W, 3), side by side."""
        video = np.asarray(video)
        picks = np.linspace(0, len(video) - 1, min(shown, len(video))).round().astype(int)
        self.image("eval/episode", np.concatenate(list(video[picks]), axis=1), frames)

    def close(self) -> None:
        """Close every writer; after a failure (a full disk) their last flushes fail quietly."""
        for writer in self.writers:
            if writer is None:
                continue
            try:
                writer.close()
            except OSError:
                if self.failure is None:
                    raise
