"""The probe beside a run's evaluations (`--probe-every FRAMES`): rows of the representation layer's
figures, per seed, from the agents the carry holds there."""
from __future__ import annotations

import time

import numpy as np

from cibc_jax.probing.measure import measure
from cibc_jax.probing.states import ProbeSettings
from cibc_jax.probing.stats import FIGURES, figures_of

ROW_LAYER = "representation"   # the layer a training run's probe rows report


class TrainingProbe:
    """`--probe-every FRAMES` inside training: at the first evaluation point at or after each multiple
    of FRAMES (frame 0 and the end included), the probe of the agents there (their own states), as a
    row {"kind": "probe", ...} with each figure of the representation layer per seed. It reads the
    carry and nothing else: no key, no state of the run changes (the rows are the same without it)."""

    def __init__(self, cfg, agent, schedule, done_iterations=()):
        self.cfg, self.agent, self.schedule = cfg, agent, schedule
        self.done = set(done_iterations)
        self.settings = ProbeSettings(cfg.probe_states, max(2, min(8, cfg.probe_states // 2)), cfg.probe_settings,
                                      cfg.probe_colors, cfg.seed)
        every = cfg.probe_every
        points = schedule.eval_iterations
        frames = [schedule.frames(i) for i in points]
        self.due = {points[0], points[-1]} | {points[j] for j in range(len(points))
                                               if j and frames[j] // every > frames[j - 1] // every}

    def rows_at(self, iteration: int, carry) -> list[dict]:
        """[the probe's row] where `iteration` is due and not yet probed, else []."""
        if iteration not in self.due or iteration in self.done:
            return []
        started = time.perf_counter()
        _, (records,) = measure([{"cfg": self.cfg, "agent": self.agent, "agents": carry.agents}], self.settings)
        self.done.add(iteration)
        row = {"kind": "probe", "iteration": int(iteration), "frames": int(self.schedule.frames(iteration)),
               "logged_at": int(iteration), "seconds": time.perf_counter() - started}
        values = [figures_of(r[ROW_LAYER]) for r in records["trained"]]
        for name in FIGURES:
            row[name] = [None if not np.isfinite(v[name]) else float(v[name]) for v in values]
        return [row]
