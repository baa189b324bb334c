"""A run's schedule in iterations: how many, and after which ones to evaluate, log and checkpoint.

One iteration steps every env of a seed once: `num_envs * action_repeat` frames per seed.
Numbers of frames are honoured where they are multiples of that; otherwise they are
rounded once, here, and `notes` says how (the loop prints the notes before it starts).
The evaluation grid lives here whole: its points, how many cohorts of evaluation envs it
needs (`cohorts`), and whether a longer run keeps a shorter one's grid (`extension_problem`).
"""
from __future__ import annotations

import dataclasses
import math
from fractions import Fraction

from cibc_jax.config import TrainConfig


@dataclasses.dataclass(frozen=True)
class Schedule:
    frames_per_iteration: int       # per seed
    total_iterations: int
    eval_iterations: tuple          # after which iterations an evaluation starts: 0 (before training, as CURL
                                    # and DrQ-v2 evaluate), then every eval_every frames, the last at the end
    checkpoint_iterations: tuple    # after which iterations a checkpoint is due (the last is the end)
    updates_per_iteration: Fraction  # per seed: num_envs x updates_per_step, exactly
    notes: tuple = ()
    warnings: tuple = ()             # what makes the run not do what its user most likely wants

    def frames(self, iteration: int) -> int:
        return iteration * self.frames_per_iteration

    def cohorts(self, episode_steps: int) -> int:
        """The fewest cohort slots of evaluation envs such that evaluation i + K starts after
        evaluation i has finished (episodes of `episode_steps` agent steps).

        An evaluation that starts after iteration s restarts its envs in iteration s + 1 and
        ends its episodes in iteration s + 1 + T, so its slot is free for one starting after
        iteration s + 1 + T.
        """
        points = list(self.eval_iterations)
        for k in range(1, len(points) + 1):
            if all(points[i + k] - points[i] >= episode_steps + 1 for i in range(len(points) - k)):
                return k
        return max(1, len(points))

    def extension_problem(self, longer: "Schedule") -> str | None:
        """Why the run of `longer` cannot continue this (shorter) one, in the user's words; None if it can:
        the longer run must evaluate at every point this one did, on the same grid."""
        old, new = self.eval_iterations, longer.eval_iterations
        if longer.frames_per_iteration != self.frames_per_iteration or longer.total_iterations <= self.total_iterations:
            return "the longer run must keep the run's iterations and add to them"
        if new[:len(old)] != old:
            last = self.frames(old[-1])
            return (f"the run's final evaluation, at {last} frames, is not on the evaluation grid of the longer "
                    f"run (every {self.frames(old[1]) if len(old) > 1 else last} frames), so its curve would "
                    "mix two grids; extend a run whose --frames is a multiple of --eval-every")
        return None

    def next_stop(self, iteration: int) -> int:
        """The first evaluation, checkpoint or end after `iteration`: chunks never cross one."""
        later = [p for p in self.eval_iterations + self.checkpoint_iterations if p > iteration]
        return min(later, default=self.total_iterations)


def _points(every_frames: int, frames_per_iteration: int, total: int) -> list[int]:
    """The first iteration boundary at or after each multiple of `every_frames`, and the end."""
    points = {min(total, math.ceil(k * every_frames / frames_per_iteration))
              for k in range(1, total * frames_per_iteration // every_frames + 1)}
    return sorted(points | {total})


def make_schedule(cfg: TrainConfig) -> Schedule:
    per_iteration = cfg.num_envs * cfg.resolved_action_repeat
    total = math.ceil(cfg.frames / per_iteration)
    notes = []
    unit = f"{cfg.num_envs} env(s) x action repeat {cfg.resolved_action_repeat} = {per_iteration} frames"
    if cfg.frames % per_iteration:
        notes.append(f"--frames {cfg.frames} is not a multiple of one iteration ({unit}): running "
                     f"{total * per_iteration} frames")
    if cfg.eval_every % per_iteration:
        notes.append(f"--eval-every {cfg.eval_every} is not a multiple of one iteration ({unit}): each evaluation "
                     f"starts at the first iteration boundary after a multiple of {cfg.eval_every} frames")
    rate = Fraction(cfg.updates_per_step).limit_denominator(1000)
    if not math.isclose(float(rate), cfg.updates_per_step, rel_tol=1e-9):
        notes.append(f"--updates-per-step {cfg.updates_per_step} runs as {rate} (the nearest fraction with a "
                     f"denominator of at most 1000)")
    updates = rate * cfg.num_envs
    warnings = []
    agent_steps = total * cfg.num_envs
    if agent_steps <= cfg.init_steps:
        warnings.append(f"this run trains nothing: its {agent_steps} agent steps per seed (--frames {cfg.frames} / "
                        f"action repeat {cfg.resolved_action_repeat}) do not exceed the {cfg.init_steps} of random "
                        f"warm-up; lower --init-steps or raise --frames")
    return Schedule(frames_per_iteration=per_iteration, total_iterations=total,
                    eval_iterations=(0,) + tuple(_points(cfg.eval_every, per_iteration, total)),
                    checkpoint_iterations=tuple(_points(cfg.ckpt_every, per_iteration, total)),
                    updates_per_iteration=updates, notes=tuple(notes), warnings=tuple(warnings))
