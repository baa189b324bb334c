"""What a run tells its user about time: the progress bar, its clock, and the notes on how long
the run will take (the first iteration of updates' lower bound, the CPU-sized advice).

The time left is ours, from the speed of iterations with updates (`runner` times them): the random
warm-up runs far faster than the updates that follow, so its speed says nothing of the run's length.
"""
from __future__ import annotations

import sys
import time


def clock(seconds: float) -> str:
    """A duration as H:MM:SS, with whole days in front past one ('14d 12:02:07'): a CPU run's time
    left is weeks, and a plain clock wraps at 24 hours."""
    days, rest = divmod(int(round(seconds)), 86400)
    text = time.strftime("%H:%M:%S", time.gmtime(rest))
    return f"{days}d {text}" if days else text


class Bar:
    """The progress bar. Its time left is ours, from the speed of update iterations: tqdm's own
    would average in the random warm-up, which runs far faster than the updates that follow."""

    def __init__(self, total: int, initial: int, enabled: bool):
        self.bar = None
        if enabled:
            from tqdm import tqdm
            self.bar = tqdm(total=total, initial=initial, unit="frame", dynamic_ncols=True, file=sys.stderr,
                            bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}{postfix}]")

    def update(self, frames: int, fps: float | None, last_eval: tuple[float, int] | None, phase: str,
               left_seconds: float | None = None):
        """Advance by `frames`; `last_eval` is (the newest evaluation's mean return, its frame)."""
        if self.bar is None:
            return
        post = {"phase": phase}
        if fps:
            post["fps/seed"] = f"{fps:.3g}"
        if last_eval is not None:
            post["eval"] = eval_label(*last_eval)
        post["left"] = "after warm-up" if phase == "warm-up" else (
            clock(left_seconds) if left_seconds is not None else "timing")
        self.bar.set_postfix(post)
        self.bar.update(frames)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def short_frames(frames: int) -> str:
    """20000 -> '20k', 1500000 -> '1.5M', 512 -> '512'."""
    for unit, size in (("M", 1_000_000), ("k", 1_000)):
        if frames >= size:
            return f"{frames / size:.4g}{unit}"
    return str(frames)


def eval_label(mean_return: float, frames: int) -> str:
    """The bar's evaluation: its mean return and the frame it was taken at, 'eval 489 @ 20k'."""
    return f"{mean_return:.0f} @ {short_frames(int(frames))}"


# Where no accelerator is found and the projection exceeds this, the run names CPU-sized flags.
CPU_HOURS_WARNING = 3
CPU_SIZED_FLAGS = ("--task cartpole_balance --action-repeat 8 --size 32 --frames 20000 --batch-size 32 "
                   "--hidden-dim 128 --conv-impl patches")
CPU_SIZED_ADVICE = f"A CPU-sized run that finishes in minutes: {CPU_SIZED_FLAGS} (README: 'How long things take')"


# The first iteration of updates says a lower bound on the time left once it has run this long.
FIRST_UPDATE_NOTE_SECONDS = 40.0


def first_update_note(elapsed: float, iterations_left: int, total_frames: int, accelerator: bool) -> str:
    """What is known `elapsed` seconds into the first iteration of updates, with `iterations_left`
    iterations (that one included) to go: each takes at least as long, so the rest at least that many times."""
    bound = elapsed * iterations_left
    when = f"{bound / 3600:.1f} hours" if bound >= 3600 else f"{bound / 60:.0f} minutes"
    note = (f"note: the first iteration of updates is still running after {elapsed:.0f} s; if each of the "
            f"{iterations_left} left takes as long, at least {when} more to {total_frames} frames "
            f"(the projection follows when it ends)")
    if not accelerator and bound > CPU_HOURS_WARNING * 3600:
        note += f". {CPU_SIZED_ADVICE}"
    return note
