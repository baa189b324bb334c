"""Driving a run's chunks: the host side of the chunk loop (`Host`: chunk sizes by wall time, the bar
and the time-left notes, rows, checkpoints, the final artefacts before the final checkpoint, stops),
and the train rows and the NaN check it reads from the summed statistics."""
from __future__ import annotations

import os
import time

import numpy as np

from cibc_jax.program import loop
from cibc_jax.program.schedule import Schedule
from cibc_jax.run import artefacts, diskfull, finish, processes, stopping, timeleft
from cibc_jax.run import run_dir as rd


class TrainingError(RuntimeError):
    """Training cannot go on (NaN in the physics or a loss); the message names where."""


def jsonable(value):
    """Arrays -> lists, NaN -> None (e.g. no episode ended in an interval), so rows are strict JSON."""
    arr = np.asarray(value, dtype=float)
    return np.where(np.isnan(arr), None, arr).tolist() if arr.ndim else (None if np.isnan(arr) else float(arr))



def train_row(stats, iteration: int, schedule: Schedule, seconds: float, frames_in_interval: int) -> dict:
    """The 'train' row of one logging interval from the summed statistics (host values)."""
    ran = int(stats.update_iterations)
    row = {"kind": "train", "iteration": iteration, "logged_at": iteration, "frames": schedule.frames(iteration),
           "seconds": seconds, "fps_per_seed": frames_in_interval / max(seconds, 1e-9),
           "updates": int(stats.updates)}  # per seed, in this interval
    for name, total in sorted(stats.metric_sums.items()):
        made = np.asarray(stats.metric_counts[name], float)
        with np.errstate(invalid="ignore", divide="ignore"):
            row[name] = jsonable(np.where(made > 0, np.asarray(total) / np.maximum(made, 1e-9), np.nan)) if ran else None
    episodes = np.asarray(stats.episodes)
    row["train_return"] = jsonable(np.where(episodes > 0, np.asarray(stats.return_sum) / np.maximum(episodes, 1),
                                             np.nan))
    row["train_episodes"] = episodes.tolist()
    return row


NAN_CAUSES = ("likely causes, in order: a learning rate too high (the --*-lr flags), then bfloat16 compute "
              "(run without --bf16 to check)")


LAST_METRICS = 4   # how many of the last finite train row's metrics the NaN line names


def last_finite(rows: list[dict]) -> str:
    """'the last finite train row (frames N): name value, ...' of the newest train row whose metrics
    are all finite, or '' where there is none."""
    for row in reversed(rows or []):
        if row.get("kind") != "train":
            continue
        metrics = {k: v for k, v in row.items() if k.endswith("_loss") or k in ("q_mean", "alpha", "entropy")}
        values = {k: np.asarray([np.nan if x is None else x for x in np.atleast_1d(v)], float)
                  for k, v in metrics.items() if v is not None}
        if values and all(np.isfinite(v).all() for v in values.values()):
            shown = ", ".join(f"{k} {np.mean(v):.3g}" for k, v in list(values.items())[:LAST_METRICS])
            return f"the last finite train row (frames {row['frames']}): {shown}"
    return ""


def check_finite(stats, checkpoint: str | None, rows: list[dict] | None = None) -> None:
    """Stop on NaN/inf in the physics or in a summed metric (a part that did not run sums to 0), in one
    line: where, the likely causes, the last finite train row's metrics and the newest checkpoint."""
    last = last_finite(rows)
    tail = (f"; {NAN_CAUSES}" + (f"; {last}" if last else "")
            + (f"; the newest checkpoint is {checkpoint}" if checkpoint else ""))
    finite = np.asarray(stats.physics_finite).reshape(-1)
    if not finite.all():
        raise TrainingError(f"NaN in the physics state of seed(s) {np.flatnonzero(~finite).tolist()} (the agent's "
                            f"actions were NaN: it diverged){tail}")
    for name, total in sorted(stats.metric_sums.items()):
        bad = np.flatnonzero(~np.isfinite(np.asarray(total, float)))
        if bad.size:
            raise TrainingError(f"NaN in {name} (seeds {bad.tolist()}){tail}")


class Host:
    """The host side of the chunk loop: chunk sizes by wall time, the bar and the time-left notes,
    rows, checkpoints and stops. `chunk` runs one chunk and says whether another follows."""

    def __init__(self, cfg, schedule, env, run, used, say, stop, events, carry, checkpoint, progress,
                 stop_after_iterations, agent=None, video_events=None):
        self.cfg, self.schedule, self.env, self.run, self.say, self.stop, self.events = (
            cfg, schedule, env, run, say, stop, events)
        self.agent = agent
        # Whether evaluation videos go to TensorBoard: the same in every process (their gathers are collectives).
        self.video_events = events is not None if video_events is None else video_events
        self.carry, self.checkpoint = carry, checkpoint
        self.accelerator = used[0].platform != "cpu"
        self.device_label = f"{used[0].platform} {used[0].device_kind}" + (f" x{len(used)}" if len(used) > 1 else "")
        self.iteration = self.start_iteration = int(carry.iteration)
        self.warm_end = -(-cfg.init_steps // cfg.num_envs) - 1  # the first iteration that updates
        self.logged = {r["eval"] for r in run.read_rows("eval")}
        self.rows, self.last_eval, self.estimate, self.size = [], None, None, 1
        self.interval_start, self.interval_iteration, self.projected = time.perf_counter(), self.iteration, False
        self.noted = []  # the lower bound said while the first iteration of updates runs
        self.bar = timeleft.Bar(schedule.frames(schedule.total_iterations), schedule.frames(self.iteration), progress)
        self.end = schedule.total_iterations if stop_after_iterations is None else min(
            schedule.total_iterations, self.iteration + stop_after_iterations)
        self.probing = None
        self.stopped = False   # a stop asked of any process of the run (`processes.agree`), seen after a chunk
        if cfg.probe_every and agent is not None:   # the style-bias probe beside the evaluations
            from cibc_jax.probing.training import TrainingProbe
            self.probing = TrainingProbe(cfg, agent, schedule, {r["iteration"] for r in run.read_rows("probe")})

    def complete(self) -> bool:
        return self.iteration == self.schedule.total_iterations and not loop.evaluations_in_flight(self.carry)

    def result(self, complete: bool | None = None) -> finish.TrainResult:
        stopped = self.stop.name or ("SIGTERM" if self.stopped else None)   # asked of another process: as SIGTERM
        return finish.TrainResult(out=self.run.path, rows=self.rows, stopped=stopped,
                           complete=self.complete() if complete is None else complete,
                           frames=self.schedule.frames(self.iteration), checkpoint=self.checkpoint)

    def chunk(self, compiled, reset_stats) -> bool:
        """One chunk: run it, say how it went, log its rows, checkpoint where due. False: the run ends here."""
        training = self.iteration < self.end
        if self.probing is not None:   # the policies this point's evaluation freezes
            self._write_rows(self.probing.rows_at(self.iteration, self.carry))
        if not training and not (self.iteration == self.schedule.total_iterations
                                 and loop.evaluations_in_flight(self.carry)):
            return False
        n, _ = processes.agree(self._chunk_size(training), False)   # process 0's clock sets every process's chunk
        t0 = time.perf_counter()
        self.carry = compiled(self.carry, np.int32(n), np.bool_(training))
        first_updates = training and not self.projected and self.iteration >= self.warm_end
        stopping.wait(self.carry.iteration,
                      on_poll=(lambda _: self._slow_first(t0, self.iteration)) if first_updates else None)
        seconds = time.perf_counter() - t0
        self.size, self.estimate = n, seconds / n
        _, self.stopped = processes.agree(n, self.stop.requested)   # a stop of any process: all stop here
        if training:
            self._trained(n, seconds)
        self._log_rows(training, reset_stats)
        self._checkpoint_if_due(training)
        return not self.stopped

    def _chunk_size(self, training: bool) -> int:
        """Iterations in the next chunk: never across an evaluation, checkpoint, the warm-up's end or the
        end; about `chunk_seconds` long once timed; at most 4x the last (so a slower chunk is seen soon)."""
        if training:
            limit = min(self.schedule.next_stop(self.iteration), self.end)
            if self.iteration < self.warm_end:  # updates start here: a new speed, so a new estimate
                limit = min(limit, self.warm_end)
            n = limit - self.iteration
        else:  # the final evaluation still runs: step only its envs
            n = self.env.max_agent_steps + 2
        timed = self.size if self.estimate is None else max(1, int(self.cfg.chunk_seconds / self.estimate))
        return max(1, min(n, timed, 4 * self.size))

    def _slow_first(self, t0: float, at: int) -> None:
        """While the first iteration of updates runs past FIRST_UPDATE_NOTE_SECONDS (a slow CPU or
        large sizes), a lower bound on the time left, said once."""
        elapsed = time.perf_counter() - t0
        if self.noted or elapsed < timeleft.FIRST_UPDATE_NOTE_SECONDS:
            return
        self.noted.append(elapsed)
        s = self.schedule
        self.say(timeleft.first_update_note(elapsed, s.total_iterations - at, s.frames(s.total_iterations),
                                            self.accelerator))

    def _trained(self, n: int, seconds: float) -> None:
        """The bar after a training chunk, the warm-up's end, and the projection from the first chunk of updates."""
        s, per_iteration = self.schedule, self.schedule.frames_per_iteration
        self.iteration += n
        if self.iteration == self.warm_end:
            self.size, self.estimate = 1, None
        warming = self.iteration <= self.warm_end
        left = None if warming or self.estimate is None else (s.total_iterations - self.iteration) * self.estimate
        self.bar.update(n * per_iteration, n * per_iteration / seconds, self.last_eval,
                        "warm-up" if warming else "train", left)
        if warming and self.iteration == self.warm_end and not self.accelerator:
            self.say(f"note: warm-up done at frame {s.frames(self.iteration)}; timing the first iteration of "
                     f"updates for a projection")
        # The projection from the first timed chunk of updates (one iteration: the warm-up's speed says nothing).
        if not self.projected and not warming and self.iteration > self.start_iteration:
            self.say(f"note: {n * per_iteration / seconds:.3g} frames/s per seed over the first {n} iteration(s) "
                     f"with updates ({seconds:.0f} s); projected {left / 60:.1f} more minutes to "
                     f"{s.frames(s.total_iterations)} frames")
            if not self.accelerator and left > timeleft.CPU_HOURS_WARNING * 3600 and not self.noted:
                self.say(f"note: that is {left / 3600:.0f} hours on this CPU. {timeleft.CPU_SIZED_ADVICE}")
            self.projected = True

    def _eval_rows(self) -> list:
        """A row for each evaluation that finished since the last look (its returns per seed, under each
        colour shift too); the video of the newest one to TensorBoard."""
        carry, s, rows = self.carry, self.schedule, []
        done, results = (np.asarray(x) for x in finish.to_host((carry.evals.done, carry.evals.results)))
        shifted = None if carry.evals.shifted is None else np.asarray(finish.to_host(carry.evals.shifted))
        for index in np.flatnonzero(done[0]):
            if int(index) in self.logged:
                continue
            at = s.eval_iterations[int(index)]
            rows.append({"kind": "eval", "eval": int(index), "iteration": at, "frames": s.frames(at),
                         "logged_at": self.iteration, "eval_return": jsonable(results[:, index]),
                         **{f"eval_return_color_{name}": jsonable(shifted[:, index, m])
                            for m, name in enumerate(self.cfg.eval_colors)}})
            self.logged.add(int(index))
            self.last_eval = (float(np.nanmean(results[:, index])), s.frames(at))
            # (the gathers are collectives: every process makes them, whether it writes TensorBoard or not)
            if self.video_events and int(np.asarray(finish.to_host(carry.evals.video_index))[0]) == int(index):
                video = np.asarray(finish.to_host(carry.evals.video))[0]
                if self.events is not None:
                    with diskfull.writing("TensorBoard events", os.path.join(self.run.path, "tb"), root=self.run.path):
                        self.events.episode(video, s.frames(at))
        return rows

    def _log_rows(self, training: bool, reset_stats) -> None:
        """The evaluations that finished, and at each evaluation point the interval's train row."""
        new_rows = self._eval_rows()
        if training and self.iteration in self.schedule.eval_iterations:
            stats = finish.to_host(self.carry.stats)
            now = time.perf_counter()
            row = train_row(stats, self.iteration, self.schedule, now - self.interval_start,
                            (self.iteration - self.interval_iteration) * self.schedule.frames_per_iteration)
            row["device"] = self.device_label
            check_finite(stats, self.checkpoint, self.rows)
            new_rows.insert(0, row)
            self.carry = reset_stats(self.carry)
            self.interval_start, self.interval_iteration = now, self.iteration
        self._write_rows(new_rows)

    def _write_rows(self, new_rows: list) -> None:
        """Rows to metrics.jsonl, TensorBoard and this call's list; the curve redrawn after an evaluation or a probe."""
        if not new_rows:
            return
        self.run.append_rows(new_rows)
        if self.events is not None:
            with diskfull.writing("TensorBoard events", os.path.join(self.run.path, "tb"), root=self.run.path):
                self.events.rows(new_rows)
        self.rows += new_rows
        if self.run.writes and any(r["kind"] in ("eval", "probe") for r in new_rows):
            with diskfull.writing(rd.CURVE, self.run.path):
                artefacts.learning_curve(self.run.path)

    def _checkpoint_if_due(self, training: bool) -> None:
        """A checkpoint on the grid, on a stop, at the end, and where `stop_after_iterations` pauses the run."""
        s = self.schedule
        due = training and self.iteration in s.checkpoint_iterations and self.iteration < s.total_iterations
        paused = training and self.iteration == self.end < s.total_iterations
        if due or self.stopped or self.complete() or paused:
            if self.complete():   # before the final checkpoint: a run whose final checkpoint is whole has them
                self.write_final_artefacts()
            meta = {"config": self.cfg.to_dict(), "frames": s.frames(self.iteration)}
            # Several processes: every seed gathered to the host, process 0 writes, the others hear how it went.
            tree = finish.to_host(self.carry) if processes.several() else self.carry
            with processes.writer_first():
                self.checkpoint = self.run.save(tree, self.iteration, meta, self.cfg.keep_checkpoints)


    def write_final_artefacts(self) -> None:
        """eval.gif and transfer.png (CIBC) of the final carry, the transfer picture to TensorBoard too."""
        run = self.run
        with diskfull.writing(f"the final artefacts ({rd.VIDEO}, {rd.TRANSFER})", run.path):
            finish.final_artefacts(self.cfg, self.agent, self.env, self.carry, run)
        if self.events is not None and run.writes and os.path.isfile(run.file(rd.TRANSFER)):
            from PIL import Image
            with diskfull.writing("TensorBoard events", os.path.join(run.path, "tb"), root=run.path):
                self.events.image("transfer", np.asarray(Image.open(run.file(rd.TRANSFER)).convert("RGB")),
                                  self.schedule.frames(self.iteration))
