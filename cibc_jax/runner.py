"""The host side of training: `train(cfg, out)` drives the compiled program chunk by chunk.

The host only decides chunk lengths (by wall time, never across an evaluation, checkpoint
or the end), logs rows, writes checkpoints and artefacts, and answers signals. Everything
else runs on the device (`cibc_jax.loop`).
"""
from __future__ import annotations

import dataclasses
import os
import sys
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from cibc_jax import artefacts, checkpoint_size, diskfull, envs, extend, loop, programs, replay, seeds, stopping, timeleft
from cibc_jax import tensorboard as tb
from cibc_jax import run_dir as rd
from cibc_jax.agent import check_agent, make_agent
from cibc_jax.config import ConfigError, TrainConfig, differences
from cibc_jax.schedule import Schedule, make_schedule


class TrainingError(RuntimeError):
    """Training cannot go on (NaN in the physics or a loss); the message names where."""


@dataclasses.dataclass
class TrainResult:
    out: str
    rows: list            # the rows this call logged
    stopped: str | None   # the signal that stopped the run early, if one did
    complete: bool        # every frame trained and every evaluation logged
    frames: int           # frames per seed trained so far
    checkpoint: str | None  # the newest checkpoint
    abandoned: bool = False  # stopped while building or compiling: that work still runs in a daemon thread
    already_complete: bool = False  # a resume of a run whose final checkpoint was already whole: nothing ran


def check_replay_fits(cfg: TrainConfig, env: envs.Env, devices: list) -> None:
    """Each device holds the buffers of its own seeds; refuse a run whose buffers cannot fit."""
    per_seed = replay.nbytes(cfg.replay_size, cfg.num_envs, (cfg.height, cfg.width, 3), env.action_size,
                             cfg.frame_stack, env.max_agent_steps)
    device = devices[0]
    limit = None
    try:
        limit = (device.memory_stats() or {}).get("bytes_limit")
    except Exception:  # CPU backends may not report memory
        limit = None
    if limit is None:  # host memory, shared by every CPU device
        seeds_here, limit = cfg.seeds, os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
        where = "host memory"
    else:
        seeds_here, where = cfg.seeds // len(devices), f"{device.platform} device memory"
    need = seeds_here * per_seed
    if need > 0.8 * limit:
        raise ConfigError(f"the replay buffers need {need / 2**30:.1f} GiB ({seeds_here} seed(s) x "
                          f"{cfg.replay_size} transitions of {cfg.height}x{cfg.width}x3 bytes) but the "
                          f"{where} is {limit / 2**30:.1f} GiB; lower --replay-capacity or --seeds")


def _jsonable(value):
    """Arrays -> lists, NaN -> None (e.g. no episode ended in an interval), so rows are strict JSON."""
    arr = np.asarray(value, dtype=float)
    return np.where(np.isnan(arr), None, arr).tolist() if arr.ndim else (None if np.isnan(arr) else float(arr))


def _to_host(tree):
    """Device values -> numpy; across processes (multi-host) every process gets all seeds."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils
        return multihost_utils.process_allgather(tree, tiled=True)
    return jax.device_get(tree)


def train_row(stats, iteration: int, schedule: Schedule, seconds: float, frames_in_interval: int) -> dict:
    """The 'train' row of one logging interval from the summed statistics (host values)."""
    ran = int(stats.update_iterations)
    row = {"kind": "train", "iteration": iteration, "logged_at": iteration, "frames": schedule.frames(iteration),
           "seconds": seconds, "fps_per_seed": frames_in_interval / max(seconds, 1e-9),
           "updates": int(stats.updates)}  # per seed, in this interval
    for name, total in sorted(stats.metric_sums.items()):
        made = np.asarray(stats.metric_counts[name], float)
        with np.errstate(invalid="ignore", divide="ignore"):
            row[name] = _jsonable(np.where(made > 0, np.asarray(total) / np.maximum(made, 1e-9), np.nan)) if ran else None
    episodes = np.asarray(stats.episodes)
    row["train_return"] = _jsonable(np.where(episodes > 0, np.asarray(stats.return_sum) / np.maximum(episodes, 1),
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


def _say(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def is_complete(cfg: TrainConfig, out: str) -> bool:
    """Whether the run in `out` is complete: its final checkpoint exists and verifies (the final
    evaluation's rows and the final artefacts are written before it). Read only."""
    schedule = make_schedule(cfg)
    return os.path.isdir(out) and rd.RunDir(out).final_checkpoint(schedule.total_iterations) is not None


def prepare(cfg: TrainConfig, out: str, agent, resume: bool, devices, overwrite: bool = False):
    """Everything that can fail before the run directory is touched: the agent, devices, directory
    (a file, unwritable, or a folder that holds no run of ours), the config against the run's, the
    env and memory. What depends on the directory's checkpoints is decided under its lock (`_decide`)."""
    check_agent(agent)
    used = seeds.resolve_devices(devices, cfg.seeds)
    run = rd.RunDir(out)
    run.check_usable()
    if resume and overwrite:
        raise ConfigError("--resume and --overwrite exclude each other")
    if resume:
        _check_resumed_config(run.config_after_recovery(), cfg)
    else:
        run.check_not_foreign(overwrite)
    schedule = make_schedule(cfg)
    env = envs.make(cfg.task, **cfg.env_kwargs())
    check_replay_fits(cfg, env, used)
    return used, run, schedule, env


def _check_resumed_config(saved: TrainConfig, cfg: TrainConfig) -> None:
    if not extend.extends(saved, cfg):
        diff = differences(saved, cfg)
        if diff:
            raise ConfigError("the config differs from the run's config.json: " + "; ".join(diff))
    else:
        extend.check_extension(saved, cfg)


def _decide(cfg: TrainConfig, run: rd.RunDir, schedule: Schedule, resume: bool, overwrite: bool,
            say: Callable[[str], None]) -> str | None:
    """Under the lock, after recovery: refuse a fresh start over a run, and find a resumed run
    complete (returns its final checkpoint) or say that it redoes its end."""
    if resume:
        saved = run.read_config()
        _check_resumed_config(saved, cfg)
        if extend.extends(saved, cfg):
            return None
        final = run.final_checkpoint(schedule.total_iterations)
        if final is not None:
            return final
        end = schedule.frames(schedule.total_iterations)
        if any(r.get("frames") == end for r in run.read_rows("eval")):
            found = run.checkpoints()
            since = f"frame {schedule.frames(found[-1][0])}" if found else "the beginning"
            say(f"note: {run.path} logged its final evaluation but its final checkpoint is missing (a kill or a "
                f"full disk during the last save): redoing the end from {since}; the rows logged since are "
                f"logged again (the earlier ones move to {rd.DROPPED})")
    elif run.started() and not overwrite:
        raise rd.RunDirError(f"run directory {run.path} holds a run; pass --resume {run.path} or --overwrite")
    return None


def checkpoint_room(cfg: TrainConfig, agent, env: envs.Env, run: rd.RunDir, schedule: Schedule, used,
                    ignore_disk_space: bool = False, replacing: bool = False, carry=None) -> str:
    """The checkpoints' estimate against the free space under the run directory, as the line a run
    says before it writes anything; ConfigError (one line) where the checkpoints cannot fit, unless
    `ignore_disk_space`. A checkpoint's size is `checkpoint_size.estimate` of the run's fresh `carry`
    (built here where not given) with its replay buffers as full as the run's end leaves them; the
    newest `keep` and one being written must fit. `replacing`: the run there is to be replaced
    (--overwrite); it stays, set aside, until this run's first checkpoint is whole, so that one must
    fit beside it, and the rest in the room it then frees."""
    if carry is None:
        carry = fresh_carry(cfg, agent, env, _layout(cfg, schedule, env), used)
    each = checkpoint_size.estimate(carry, schedule.total_iterations)
    have = 0 if replacing else len(run.checkpoints())
    free = diskfull.free_bytes(run.path)
    old = _tree_bytes(run.path) if replacing else 0
    need = max(each if replacing else 0, each * max(0, cfg.keep_checkpoints + 1 - have) - old)
    line = (f"checkpoints: about {diskfull.human(each)} each (compressed; the replay buffers as full as the "
            f"run leaves them), keeping {cfg.keep_checkpoints}; "
            f"{diskfull.human(free)} free under {run.path}")
    if need > free and not ignore_disk_space:
        beside = " (the first beside the run it replaces)" if replacing else ""
        raise ConfigError(f"{line}: the checkpoints may need {diskfull.human(need)} more (the newest "
                          f"{cfg.keep_checkpoints} and one being written{beside}); free space, lower "
                          f"--keep-checkpoints or --replay-capacity, or pass --ignore-disk-space to run anyway")
    return line


def _tree_bytes(path: str) -> int:
    """Bytes of the files under `path` (what removing it frees)."""
    return sum(os.path.getsize(os.path.join(here, f)) for here, _, files in os.walk(path) for f in files
               if not os.path.islink(os.path.join(here, f)))


def train(cfg: TrainConfig, out: str, *, agent=None, resume: bool = False, progress: bool = True,
          devices: str | int = "all", stop_after_iterations: int | None = None, overwrite: bool = False,
          say: Callable[[str], None] = _say, tensorboard: bool = True,
          ignore_disk_space: bool = False) -> TrainResult:
    """Train (or continue) the run in `out`; returns what this call logged and where it stopped.

    Seeds are sharded over `devices` ('all' or a count; multi-host: call
    `jax.distributed.initialize()` first and every process runs this same function).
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
    used, run, schedule, env = prepare(cfg, out, agent, resume, devices, overwrite)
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
                                     stop_after_iterations, say, tensorboard, ignore_disk_space, stop)
        finally:
            if run.holds_aside():   # ended before its first checkpoint: the run it was to replace comes back
                _put_back(run, say)
            run.unlock()


def _put_back(run: rd.RunDir, say: Callable[[str], None]) -> None:
    try:
        if run.has_whole_checkpoint():   # a save that ended while it removed the old run: the new one stands
            run.drop_aside()
            return
        run.put_back()
        say(f"note: this run ended before its first checkpoint; the run it was to replace is back in {run.path}")
    except (OSError, rd.RunDirError) as err:   # e.g. the file system went away under the run
        say(f"note: this run ended before its first checkpoint; the run it was to replace is kept in {run.aside} "
            f"({getattr(err, 'strerror', None) or err}); the next start with this --out puts it back")


def _train_under_lock(cfg, agent, used, run, schedule, env, resume, overwrite, progress, stop_after_iterations, say,
                      tensorboard, ignore_disk_space, stop) -> TrainResult:
    """The directory locked: recovery, the decisions that read it, the build, the room, the run."""
    try:
        for line in run.recover():
            say(f"note: {line}")
        if overwrite:   # again under the lock: what the recovery left is what is replaced
            run.check_not_foreign(overwrite)
        final = _decide(cfg, run, schedule, resume, overwrite, say)
        if final is not None:
            end = schedule.total_iterations
            return TrainResult(out=run.path, rows=[], stopped=None, complete=True, frames=schedule.frames(end),
                               checkpoint=final, already_complete=True)
        say("building the agents, replay buffers and envs...")
        # The fresh carry: the room check's sample and the run's start (or a restore's template). Nothing is written.
        try:
            fresh = stopping.in_thread(lambda: fresh_carry(cfg, agent, env, _layout(cfg, schedule, env), used),
                                       stop=stop)
        except stopping.Abandoned:
            return _abandoned(run, schedule, resume, stop)
        replacing = overwrite and run.is_ours()
        room = checkpoint_room(cfg, agent, env, run, schedule, used, ignore_disk_space, replacing=replacing,
                               carry=fresh)
    except BaseException:
        run.give_up()   # refused: what this start made (its lock file, folders) goes again
        raise
    if replacing:
        run.set_aside()
        say(f"note: the run in {run.path} is set aside as {run.aside} until this run's first checkpoint")
    say(room)
    return _train_locked(cfg, agent, used, run, schedule, env, resume, progress, stop_after_iterations, say,
                         tensorboard, stop, fresh)


def _train_locked(cfg, agent, used, run, schedule, env, resume, progress, stop_after_iterations, say, tensorboard,
                  stop, fresh=None):
    events = None
    if tensorboard and tb.available():
        with diskfull.writing("TensorBoard events", os.path.join(run.path, "tb"), root=run.path):
            events = tb.EventWriter(run.path, cfg.seeds)
    elif tensorboard:
        say("note: tensorboardX is not installed: no TensorBoard events (metrics.jsonl has every row)")
    try:
        return _train_answering_signals(cfg, agent, used, run, schedule, env, resume, progress,
                                        stop_after_iterations, say, stop, events, fresh)
    finally:
        if events is not None:
            events.close()


def _layout(cfg: TrainConfig, schedule: Schedule, env: envs.Env) -> loop.Layout:
    return loop.Layout(
        seeds=cfg.seeds, num_envs=cfg.num_envs, eval_episodes=cfg.eval_episodes,
        cohorts=schedule.cohorts(env.max_agent_steps),
        eval_iterations=schedule.eval_iterations, episode_steps=env.max_agent_steps,
        updates=schedule.updates_per_iteration, init_steps=cfg.init_steps,
        batch_size=cfg.batch_size, seed_loop=cfg.seed_loop, eval_colors=cfg.eval_colors,
        train_colors=cfg.train_colors)


def _program_key(cfg: TrainConfig, agent, layout: loop.Layout, used) -> tuple:
    """What determines a run's programs: the agent, the task's env, the layout, the devices (programs.py)."""
    return (agent, *programs.env_key(cfg), layout, tuple(d.id for d in used))


def init_program(cfg: TrainConfig, agent, env: envs.Env, layout: loop.Layout, used):
    """The jitted fresh-carry program kept for this run (programs.py); its trace is shared by
    `checkpoint_room`'s shapes and `fresh_carry`'s build (one trace, not two)."""
    return programs.cached("init_carry", _program_key(cfg, agent, layout, used) + (cfg.replay_size, cfg.seed),
                           lambda: loop.init_carry_program(agent, env, layout, cfg.replay_size, cfg.seed))


def fresh_carry(cfg: TrainConfig, agent, env: envs.Env, layout: loop.Layout, used) -> loop.Carry:
    """The run's first carry (`loop.init_carry`), from the program kept for this run (programs.py):
    what a run starts from, and what a test compares evaluation 0 with, without compiling again."""
    return init_program(cfg, agent, env, layout, used)()


def _abandoned(run: rd.RunDir, schedule: Schedule, resume: bool, stop: stopping.StopRequests) -> TrainResult:
    """A stop before the first chunk: the build or compile is left to its thread; the newest
    checkpoint (a resumed run's) stays the place to go on from."""
    found = run.checkpoints() if resume and run.exists() else []
    iteration, checkpoint = found[-1] if found else (0, None)
    return TrainResult(out=run.path, rows=[], stopped=stop.name, complete=False,
                       frames=schedule.frames(iteration), checkpoint=checkpoint, abandoned=True)


def _train_answering_signals(cfg, agent, used, run, schedule, env, resume, progress, stop_after_iterations, say,
                             stop, events=None, fresh=None):
    """A run's whole life, as named steps: prepare or restore the carry, compile the chunk, run chunks
    until the end, a stop or `stop_after_iterations`, then the final artefacts."""
    for note in schedule.notes:
        say(f"note: {note}")
    for warning in schedule.warnings:
        say(f"warning: {warning}")
    layout = _layout(cfg, schedule, env)
    try:
        stop.message = None   # a stop now is final at once: the CLI's stop line is the only one
        carry, checkpoint = _prepare_or_restore(cfg, agent, used, run, schedule, env, layout, resume, say, stop, fresh)
        carry, compiled, reset_stats = _compile(cfg, agent, used, env, layout, carry, say, stop)
    except stopping.Abandoned:   # a stop during the restore or the compile: nothing ran, nothing to save
        return _abandoned(run, schedule, resume, stop)
    finally:
        stop.message = stopping.StopRequests.MESSAGE
    host = _Host(cfg, schedule, env, run, used, say, stop, events, carry, checkpoint, progress, stop_after_iterations,
                 agent)
    if stop.requested:  # between the build and the first chunk: nothing ran
        return host.result(complete=False)
    try:
        while host.chunk(compiled, reset_stats):
            pass
    finally:
        host.bar.close()
    return host.result()


def _prepare_or_restore(cfg, agent, used, run, schedule, env, layout, resume, say, stop=None, fresh=None):
    """(the carry the run continues from, its checkpoint or None): the fresh carry, or the newest intact
    checkpoint (a shorter run's, extended to this one's layout), its later rows set aside."""
    if not resume or not os.path.isfile(run.file(rd.CONFIG)):
        run.write_config(cfg)
    saved = run.read_config() if resume and os.path.isfile(run.file(rd.CONFIG)) else cfg
    if saved != cfg and not run.started():
        run.write_config(cfg)  # nothing to continue from: the longer run starts afresh
    carry = fresh if fresh is not None else stopping.in_thread(lambda: fresh_carry(cfg, agent, env, layout, used),
                                                              stop=stop)
    if not (run.started() and resume):
        if resume:
            say(f"note: {run.path} has no checkpoint yet; starting from the beginning")
        run.drop_rows_after(-1)  # rows of an attempt that never reached a checkpoint
        return carry, None
    shorter = {}

    def older(saved_dict):  # a checkpoint of the shorter run this one extends: its own shapes
        try:
            was = TrainConfig.from_dict(saved_dict)
        except (ConfigError, TypeError, KeyError):
            return None
        if not extend.extends(was, cfg) or make_schedule(was).extension_problem(schedule):
            return None
        shorter["layout"] = _layout(was, make_schedule(was), env)
        return extend.carry_shapes(agent, env, shorter["layout"], was.replay_size, cfg.seed), was

    restored, iteration, read_with = run.restore_extending(carry, cfg, older, warn=say)
    checkpoint = run.checkpoints()[-1][1]
    if read_with != cfg:  # the longer run continues from here; its config and checkpoints say so from now on
        carry = extend.extended_carry(restored, shorter["layout"], layout, carry)
        # The config first: a kill between the two leaves the longer config beside the shorter run's
        # checkpoints, which a resume extends again and evaluate and the probe read (never the reverse).
        run.write_config(cfg)
        checkpoint = run.save(carry, iteration, {"config": cfg.to_dict(), "frames": schedule.frames(iteration)},
                              cfg.keep_checkpoints)
        say(f"extending {run.path} from {read_with.frames} to {cfg.frames} frames")
    else:
        carry = restored
    dropped = run.drop_rows_after(iteration)
    say(f"resuming {run.path} at frame {schedule.frames(iteration)} (checkpoint {checkpoint})"
        + (f"; {dropped} row(s) logged after it moved to {rd.DROPPED}" if dropped else ""))
    return carry, checkpoint


def _compile(cfg, agent, used, env, layout, carry, say, stop=None):
    """(the carry placed on the devices, the compiled chunk, the statistics reset) for this run."""
    from jax.sharding import PartitionSpec
    carry = jax.device_put(carry, seeds.seed_shardings(carry, used))
    specs = seeds.seed_specs(carry)
    chunk_fn = seeds.per_device(lambda s: loop.make_chunk(agent, env, layout.for_seeds(s)), cfg.seeds, used,
                                (specs, PartitionSpec(), PartitionSpec()), specs, donate=(0,))
    # Placed like the chunk's carry (XLA would replicate zero-size leaves, which the chunk refuses).
    reset_stats = jax.jit(loop.reset_stats, donate_argnums=0, out_shardings=seeds.seed_shardings(carry, used))
    say("compiling the training program...")
    t0 = time.perf_counter()
    compiled = programs.cached("chunk", _program_key(cfg, agent, layout, used) + (programs.avals(carry),),
                               lambda: stopping.in_thread(
                                   lambda: chunk_fn.lower(carry, jnp.int32(1), jnp.bool_(True)).compile(), stop=stop))
    say(f"compiled in {time.perf_counter() - t0:.0f} s")
    return carry, compiled, reset_stats


class _Host:
    """The host side of the chunk loop: chunk sizes by wall time, the bar and the time-left notes,
    rows, checkpoints and stops. `chunk` runs one chunk and says whether another follows."""

    def __init__(self, cfg, schedule, env, run, used, say, stop, events, carry, checkpoint, progress,
                 stop_after_iterations, agent=None):
        self.cfg, self.schedule, self.env, self.run, self.say, self.stop, self.events = (
            cfg, schedule, env, run, say, stop, events)
        self.agent = agent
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
        if cfg.probe_every and agent is not None:   # the style-bias probe beside the evaluations
            from cibc_jax.probe import TrainingProbe
            self.probing = TrainingProbe(cfg, agent, schedule, {r["iteration"] for r in run.read_rows("probe")})

    def complete(self) -> bool:
        return self.iteration == self.schedule.total_iterations and not loop.evaluations_in_flight(self.carry)

    def result(self, complete: bool | None = None) -> TrainResult:
        return TrainResult(out=self.run.path, rows=self.rows, stopped=self.stop.name,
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
        n = self._chunk_size(training)
        t0 = time.perf_counter()
        self.carry = compiled(self.carry, jnp.int32(n), jnp.bool_(training))
        first_updates = training and not self.projected and self.iteration >= self.warm_end
        stopping.wait(self.carry.iteration,
                      on_poll=(lambda _: self._slow_first(t0, self.iteration)) if first_updates else None)
        seconds = time.perf_counter() - t0
        self.size, self.estimate = n, seconds / n
        if training:
            self._trained(n, seconds)
        self._log_rows(training, reset_stats)
        self._checkpoint_if_due(training)
        return not self.stop.requested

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
        done, results = (np.asarray(x) for x in _to_host((carry.evals.done, carry.evals.results)))
        shifted = None if carry.evals.shifted is None else np.asarray(_to_host(carry.evals.shifted))
        for index in np.flatnonzero(done[0]):
            if int(index) in self.logged:
                continue
            at = s.eval_iterations[int(index)]
            rows.append({"kind": "eval", "eval": int(index), "iteration": at, "frames": s.frames(at),
                         "logged_at": self.iteration, "eval_return": _jsonable(results[:, index]),
                         **{f"eval_return_color_{name}": _jsonable(shifted[:, index, m])
                            for m, name in enumerate(self.cfg.eval_colors)}})
            self.logged.add(int(index))
            self.last_eval = (float(np.nanmean(results[:, index])), s.frames(at))
            if self.events is not None and int(np.asarray(_to_host(carry.evals.video_index))[0]) == int(index):
                with diskfull.writing("TensorBoard events", os.path.join(self.run.path, "tb"), root=self.run.path):
                    self.events.episode(np.asarray(_to_host(carry.evals.video))[0], s.frames(at))
        return rows

    def _log_rows(self, training: bool, reset_stats) -> None:
        """The evaluations that finished, and at each evaluation point the interval's train row."""
        new_rows = self._eval_rows()
        if training and self.iteration in self.schedule.eval_iterations:
            stats = _to_host(self.carry.stats)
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
        if any(r["kind"] in ("eval", "probe") for r in new_rows):
            with diskfull.writing(rd.CURVE, self.run.path):
                artefacts.learning_curve(self.run.path)

    def _checkpoint_if_due(self, training: bool) -> None:
        """A checkpoint on the grid, on a stop, at the end, and where `stop_after_iterations` pauses the run."""
        s = self.schedule
        due = training and self.iteration in s.checkpoint_iterations and self.iteration < s.total_iterations
        paused = training and self.iteration == self.end < s.total_iterations
        if due or self.stop.requested or self.complete() or paused:
            if self.complete():   # before the final checkpoint: a run whose final checkpoint is whole has them
                self._final_artefacts()
            self.checkpoint = self.run.save(self.carry, self.iteration,
                                            {"config": self.cfg.to_dict(), "frames": s.frames(self.iteration)},
                                            self.cfg.keep_checkpoints)


    def _final_artefacts(self) -> None:
        """eval.gif and transfer.png (CIBC) of the final carry, the transfer picture to TensorBoard too."""
        run = self.run
        with diskfull.writing(f"the final artefacts ({rd.VIDEO}, {rd.TRANSFER})", run.path):
            _final_artefacts(self.cfg, self.agent, self.env, self.carry, run)
        if self.events is not None and os.path.isfile(run.file(rd.TRANSFER)):
            from PIL import Image
            with diskfull.writing("TensorBoard events", os.path.join(run.path, "tb"), root=run.path):
                self.events.image("transfer", np.asarray(Image.open(run.file(rd.TRANSFER)).convert("RGB")),
                                  self.schedule.frames(self.iteration))


def _final_artefacts(cfg: TrainConfig, agent, env, carry, run: rd.RunDir) -> None:
    evals = _to_host(carry.evals)
    artefacts.video(run.file(rd.VIDEO), np.asarray(evals.video)[0], env.control_timestep * env.action_repeat)
    if not hasattr(agent, "pictures"):  # the optional picture hook (CIBC's transfer images)
        return
    first = seeds.first_seed(_to_host(carry.agents), agent.shared_axes(carry.agents))
    obs = np.asarray(_to_host(carry.env_state.obs))[:4]
    columns = {name: np.asarray(image) for name, image in agent.pictures(first, jnp.asarray(obs)).items()}
    artefacts.transfer_grid(run.file(rd.TRANSFER), obs, columns)
