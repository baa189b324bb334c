"""Preparing a run: every check that can fail before the run directory is touched, the decisions made
under its lock (a fresh start over a run, a complete run, a resume that redoes its end), the
checkpoints' room, the fresh carry, the carry it continues from (restored, or extended to a longer
run), and its compiled chunk."""
from __future__ import annotations

import os
import time
from typing import Callable

import jax
import numpy as np

from cibc_jax import envs
from cibc_jax.agent import check_agent
from cibc_jax.config import ConfigError, TrainConfig, differences
from cibc_jax.program import loop, programs, replay, seeds
from cibc_jax.program.schedule import Schedule, make_schedule
from cibc_jax.run import checkpoint_size, diskfull, extend, follower, processes, stopping
from cibc_jax.run import run_dir as rd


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


def is_complete(cfg: TrainConfig, out: str) -> bool:
    """Whether the run in `out` is complete: its final checkpoint exists and verifies (the final
    evaluation's rows and the final artefacts are written before it). Read only."""
    schedule = make_schedule(cfg)
    return os.path.isdir(out) and rd.RunDir(out).final_checkpoint(schedule.total_iterations) is not None


def prepare(cfg: TrainConfig, out: str, agent, resume: bool, devices, overwrite: bool = False):
    """Everything that can fail before the run directory is touched: the agent, devices, directory
    (a file, unwritable, or a folder that holds no run of ours), the config against the run's, the
    env and memory. What depends on the directory's checkpoints is decided under its lock (`decide`)."""
    check_agent(agent)
    used = seeds.resolve_devices(devices, cfg.seeds)
    if processes.several() and cfg.probe_every:
        raise ConfigError(f"--probe-every runs in one process only (this run has {processes.count()}); probe its "
                          f"checkpoints afterwards with python -m cibc_jax.probe")
    run = rd.RunDir(out) if processes.is_writer() else follower.FollowerView(out)
    run.check_usable()
    if resume and overwrite:
        raise ConfigError("--resume and --overwrite exclude each other")
    if resume:
        check_resumed_config(run.config_after_recovery(), cfg)
    else:
        run.check_not_foreign(overwrite)
    schedule = make_schedule(cfg)
    env = envs.make(cfg.task, **cfg.env_kwargs())
    check_replay_fits(cfg, env, used)
    return used, run, schedule, env


def check_resumed_config(saved: TrainConfig, cfg: TrainConfig) -> None:
    if not extend.extends(saved, cfg):
        diff = differences(saved, cfg)
        if diff:
            raise ConfigError("the config differs from the run's config.json: " + "; ".join(diff))
    else:
        extend.check_extension(saved, cfg)


def decide(cfg: TrainConfig, run: rd.RunDir, schedule: Schedule, resume: bool, overwrite: bool,
            say: Callable[[str], None]) -> str | None:
    """Under the lock, after recovery: refuse a fresh start over a run, and find a resumed run
    complete (returns its final checkpoint) or say that it redoes its end."""
    if resume:
        saved = run.read_config()
        check_resumed_config(saved, cfg)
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
        carry = fresh_carry(cfg, agent, env, layout_of(cfg, schedule, env), used)
    each = checkpoint_size.estimate(carry, schedule.total_iterations)
    have = 0 if replacing else len(run.checkpoints())
    free = diskfull.free_bytes(run.path)
    old = tree_bytes(run.path) if replacing else 0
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


def tree_bytes(path: str) -> int:
    """Bytes of the files under `path` (what removing it frees)."""
    return sum(os.path.getsize(os.path.join(here, f)) for here, _, files in os.walk(path) for f in files
               if not os.path.islink(os.path.join(here, f)))


def layout_of(cfg: TrainConfig, schedule: Schedule, env: envs.Env) -> loop.Layout:
    return loop.Layout(
        seeds=cfg.seeds, num_envs=cfg.num_envs, eval_episodes=cfg.eval_episodes,
        cohorts=schedule.cohorts(env.max_agent_steps),
        eval_iterations=schedule.eval_iterations, episode_steps=env.max_agent_steps,
        updates=schedule.updates_per_iteration, init_steps=cfg.init_steps,
        batch_size=cfg.batch_size, seed_loop=cfg.seed_loop, eval_colors=cfg.eval_colors,
        train_colors=cfg.train_colors)


def program_key(cfg: TrainConfig, agent, layout: loop.Layout, used) -> tuple:
    """What determines a run's programs: the agent, the task's env, the layout, the devices (programs.py)."""
    return (agent, *programs.env_key(cfg), layout, tuple(d.id for d in used))


def init_program(cfg: TrainConfig, agent, env: envs.Env, layout: loop.Layout, used):
    """The jitted fresh-carry program kept for this run (programs.py); its trace is shared by
    `checkpoint_room`'s shapes and `fresh_carry`'s build (one trace, not two)."""
    return programs.cached("init_carry", program_key(cfg, agent, layout, used) + (cfg.replay_size, cfg.seed),
                           lambda: loop.init_carry_program(agent, env, layout, cfg.replay_size, cfg.seed))


def fresh_carry(cfg: TrainConfig, agent, env: envs.Env, layout: loop.Layout, used) -> loop.Carry:
    """The run's first carry (`loop.init_carry`), from the program kept for this run (programs.py):
    what a run starts from, and what a test compares evaluation 0 with, without compiling again."""
    return init_program(cfg, agent, env, layout, used)()


def prepare_or_restore(cfg, agent, used, run, schedule, env, layout, resume, say, stop=None, fresh=None):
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
        shorter["layout"] = layout_of(was, make_schedule(was), env)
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


def compile_chunk(cfg, agent, used, env, layout, carry, say, stop=None):
    """(the carry placed on the devices, the compiled chunk, the statistics reset) for this run."""
    from jax.sharding import PartitionSpec
    if processes.several():   # each process holds every seed's values: each takes its own devices' part
        host = jax.device_get(carry)   # (not device_put: its check that every process passed the same values fails on NaN)
        carry = jax.tree.map(lambda x, s: jax.make_array_from_callback(np.shape(x), s, lambda index: np.asarray(x)[index]),
                             host, seeds.seed_shardings(host, used))
    else:
        carry = jax.device_put(carry, seeds.seed_shardings(carry, used))
    specs = seeds.seed_specs(carry)
    chunk_fn = seeds.per_device(lambda s: loop.make_chunk(agent, env, layout.for_seeds(s)), cfg.seeds, used,
                                (specs, PartitionSpec(), PartitionSpec()), specs, donate=(0,))
    # Placed like the chunk's carry (XLA would replicate zero-size leaves, which the chunk refuses).
    reset_stats = jax.jit(loop.reset_stats, donate_argnums=0, out_shardings=seeds.seed_shardings(carry, used))
    say("compiling the training program...")
    t0 = time.perf_counter()
    compiled = programs.cached("chunk", program_key(cfg, agent, layout, used) + (programs.avals(carry),),
                               lambda: stopping.in_thread(
                                   lambda: chunk_fn.lower(carry, np.int32(1), np.bool_(True)).compile(), stop=stop))
    say(f"compiled in {time.perf_counter() - t0:.0f} s")
    return carry, compiled, reset_stats
