"""The host side of training: `train(cfg, out)` prepares a run (`prepare`), drives the compiled program
chunk by chunk (`chunks`) and finishes it (`finish`).

The host only decides chunk lengths (by wall time, never across an evaluation, checkpoint
or the end), logs rows, writes checkpoints and artefacts, and answers signals. Everything
else runs on the device (`cibc_jax.program.loop`).
"""
from __future__ import annotations

import os
import sys
from typing import Callable

from cibc_jax.agent import make_agent
from cibc_jax.config import TrainConfig
from cibc_jax.run import chunks, diskfull, finish, prepare, processes, stopping
from cibc_jax.run import tensorboard as tb
from cibc_jax.run.chunks import TrainingError  # noqa: F401  (re-exported: the library's error)
from cibc_jax.run.finish import TrainResult  # noqa: F401  (re-exported)


def _say(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def train(cfg: TrainConfig, out: str, *, agent=None, resume: bool = False, progress: bool = True,
          devices: str | int = "all", stop_after_iterations: int | None = None, overwrite: bool = False,
          say: Callable[[str], None] = _say, tensorboard: bool = True,
          ignore_disk_space: bool = False) -> finish.TrainResult:
    """Train (or continue) the run in `out`; returns what this call logged and where it stopped.

    Seeds are sharded over `devices` ('all' or a count). Several processes (`processes.initialize`
    first, e.g. the CLI's --coordinator): every process calls this same function; process 0 writes
    the run directory, the others read it (`processes`).
    `stop_after_iterations` ends the call (with a checkpoint) after that many iterations.
    `overwrite` replaces a run of this project already in `out` (refused for a folder that holds
    none): it is set aside in one rename once every check has passed, and removed at this run's
    first whole checkpoint; a run that ends before that puts it back.
    `tensorboard` also writes TensorBoard events under `out/tb/` (where tensorboardX is installed).
    `ignore_disk_space` runs even where the checkpoints' estimate does not fit the free space.
    Raises ConfigError, RunDirError, CheckpointError or TrainingError with a one-line
    message; nothing is written before the config, devices, memory, disk space and directory
    check out (the directory's lock aside, taken before the build and removed on a refusal). A
    full disk, an unwritable place or a vanished directory later is a `diskfull.WriteError` (one line).
    """
    agent = agent or make_agent(cfg)
    gate = processes.Gate(note=processes.config_token(cfg))   # the others must have process 0's config
    gate.wait()   # a process other than 0: until process 0 has prepared the run directory (or says why not)
    try:
        result = _train(cfg, out, agent, resume, progress, devices, stop_after_iterations, overwrite, say,
                        tensorboard, ignore_disk_space, gate)
    except BaseException as err:
        gate.fail(err)   # process 0 before the others could start: they stop with its line
        raise
    gate.open()
    return result


def _train(cfg, out, agent, resume, progress, devices, stop_after_iterations, overwrite, say, tensorboard,
           ignore_disk_space, gate) -> finish.TrainResult:
    used, run, schedule, env = prepare.prepare(cfg, out, agent, resume, devices, overwrite)
    if not processes.is_writer():
        say = lambda _: None   # noqa: E731  (process 0 says it all)
    if used[0].platform == "cpu":
        say("note: no accelerator found, running on CPU; this is slow (shorten the run with --frames)")
    if cfg.replay_size < cfg.replay_capacity:
        say(f"note: the replay buffers hold {cfg.replay_size} transitions per seed, all this run stores "
            f"(--replay-capacity {cfg.replay_capacity} would be memory for nothing)")
    # From here on signals are answered (stopping.py): before the first chunk a stop is final at once
    # (the CLI's one line), so no Ctrl-C lands between the lock, the build, the checks and the run as a traceback.
    with stopping.StopRequests(message=None) as stop:
        run.lock()   # before the build: a second process is refused at once
        try:
            return _train_under_lock(cfg, agent, used, run, schedule, env, resume, overwrite, progress,
                                     stop_after_iterations, say, tensorboard, ignore_disk_space, stop, gate)
        finally:
            if run.holds_aside():   # ended before its first checkpoint: the run it was to replace comes back
                finish.put_back(run, say)
            run.unlock()


def _train_under_lock(cfg, agent, used, run, schedule, env, resume, overwrite, progress, stop_after_iterations, say,
                      tensorboard, ignore_disk_space, stop, gate) -> finish.TrainResult:
    """The directory locked: recovery, the decisions that read it, the build, the room, the run."""
    try:
        for line in run.recover():
            say(f"note: {line}")
        if overwrite:   # again under the lock: what the recovery left is what is replaced
            run.check_not_foreign(overwrite)
        final = prepare.decide(cfg, run, schedule, resume, overwrite, say)
        if final is not None:
            end = schedule.total_iterations
            return finish.TrainResult(out=run.path, rows=[], stopped=None, complete=True, frames=schedule.frames(end),
                               checkpoint=final, already_complete=True)
        say("building the agents, replay buffers and envs...")
        # The fresh carry: the room check's sample and the run's start (or a restore's template). Nothing is written.
        try:
            fresh = stopping.in_thread(lambda: prepare.fresh_carry(cfg, agent, env, prepare.layout_of(cfg, schedule, env), used),
                                       stop=stop)
        except stopping.Abandoned:
            return finish.abandoned(run, schedule, resume, stop)
        replacing = overwrite and run.is_ours()
        room = prepare.checkpoint_room(cfg, agent, env, run, schedule, used, ignore_disk_space or not run.writes,
                                       replacing=replacing, carry=fresh)
    except BaseException:
        run.give_up()   # refused: what this start made (its lock file, folders) goes again
        raise
    if replacing:
        run.set_aside()
        say(f"note: the run in {run.path} is set aside as {run.aside} until this run's first checkpoint")
    say(room)
    return _train_locked(cfg, agent, used, run, schedule, env, resume, progress, stop_after_iterations, say,
                         tensorboard, stop, fresh, gate)


def _train_locked(cfg, agent, used, run, schedule, env, resume, progress, stop_after_iterations, say, tensorboard,
                  stop, fresh=None, gate=None):
    events = None
    if tensorboard and tb.available() and run.writes:
        with diskfull.writing("TensorBoard events", os.path.join(run.path, "tb"), root=run.path):
            events = tb.EventWriter(run.path, cfg.seeds)
    elif tensorboard:
        say("note: tensorboardX is not installed: no TensorBoard events (metrics.jsonl has every row)")
    try:
        return _train_answering_signals(cfg, agent, used, run, schedule, env, resume, progress,
                                        stop_after_iterations, say, stop, events, fresh, gate,
                                        video_events=bool(tensorboard and tb.available()))
    finally:
        if events is not None:
            events.close()


def _train_answering_signals(cfg, agent, used, run, schedule, env, resume, progress, stop_after_iterations, say,
                             stop, events=None, fresh=None, gate=None, video_events=False):
    """A run's whole life, as named steps: prepare or restore the carry, compile the chunk, run chunks
    until the end, a stop or `stop_after_iterations`, then the final artefacts."""
    for note in schedule.notes:
        say(f"note: {note}")
    for warning in schedule.warnings:
        say(f"warning: {warning}")
    layout = prepare.layout_of(cfg, schedule, env)
    try:
        stop.message = None   # a stop now is final at once: the CLI's stop line is the only one
        carry, checkpoint = prepare.prepare_or_restore(cfg, agent, used, run, schedule, env, layout, resume, say, stop, fresh)
        if gate is not None:
            gate.open()   # the directory is ready (recovered, the config written, the carry read): the others read it now
        carry, compiled, reset_stats = prepare.compile_chunk(cfg, agent, used, env, layout, carry, say, stop)
        processes.meet("compiled")   # all here before the first collective (gloo's context waits 30 s at most)
    except stopping.Abandoned:   # a stop during the restore or the compile: nothing ran, nothing to save
        return finish.abandoned(run, schedule, resume, stop)
    finally:
        stop.message = stopping.StopRequests.MESSAGE
    host = chunks.Host(cfg, schedule, env, run, used, say, stop, events, carry, checkpoint,
                       progress and run.writes, stop_after_iterations, agent, video_events=video_events)
    if stop.requested:  # between the build and the first chunk: nothing ran
        return host.result(complete=False)
    try:
        while host.chunk(compiled, reset_stats):
            pass
    finally:
        host.bar.close()
    return host.result()
