"""Training end to end on device: one compiled chunk = a `lax.scan` of act -> step -> insert -> update.

    python -m cibc_jax.train --task walker_walk [--frames 500000] [--seeds 3] [--num-envs 1]
        [--no-style] [--no-content] [--augment shift] [--out runs/NAME] [--resume DIR]

Seeds are batched (envs, buffers and agents, each with its own keys). The envs of all
seeds are stepped as one batch so that auto-reset stays a real conditional; the agents
run seed after seed with `lax.map` (`agent.map_seeds`, default) or vmapped
(`agent.vmap_seeds`), always with one unbatched update counter so that the schedule's
conds stay conds. With several devices the chunk is `shard_map`ped: each device runs
this same program on its share of the seeds. The host only loops over chunks: logging,
evaluation, checkpoints.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import signal
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from cibc_jax import agent, artefacts, envs, replay
from cibc_jax.config import AgentConfig


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    task: str = "walker_walk"
    frames: int = 500_000          # env frames (control steps) per seed
    seeds: int = 1
    num_envs: int = 1              # envs per seed
    init_steps: int = 1000         # agent steps of uniform random actions (CURL)
    batch_size: int = 512          # CURL's final runs
    replay_capacity: int = 100_000  # transitions per seed (CURL)
    updates_per_step: float = 1.0  # updates per agent step (CURL: 1)
    eval_every: int = 10_000       # frames
    eval_episodes: int = 10
    ckpt_every: int = 50_000       # frames
    chunk_frames: int = 0          # frames per compiled chunk; 0 = eval_every
    height: int = 84
    width: int = 84
    frame_stack: int = 3
    action_repeat: int = 0         # 0 = the task's default
    seed: int = 0
    seed_loop: str = "map"         # how one device runs its seeds: 'map' (lax.map) or 'vmap'
    agent: AgentConfig = AgentConfig()

    def env_kwargs(self) -> dict:
        kw = dict(height=self.height, width=self.width, frame_stack=self.frame_stack)
        if self.action_repeat:
            kw["action_repeat"] = self.action_repeat
        return kw


class Carry(struct.PyTreeNode):
    """Everything a chunk reads and writes; the checkpoint is exactly this."""
    agents: agent.AgentState      # batched over seeds, step unbatched
    buffers: replay.ReplayBuffer  # batched over seeds
    env_state: envs.State         # seeds x envs flattened into one batch
    key: jax.Array                # (seeds, key)
    iteration: jax.Array          # () iterations done (same for every seed)


@dataclasses.dataclass
class Derived:
    env: envs.Env
    frames_per_iter: int
    iters_per_chunk: int
    updates_per_iter: int
    n_chunks: int


def derive(cfg: TrainConfig) -> Derived:
    env = envs.make(cfg.task, **cfg.env_kwargs())
    frames_per_iter = cfg.num_envs * env.action_repeat
    chunk_frames = cfg.chunk_frames or cfg.eval_every
    iters = max(1, chunk_frames // frames_per_iter)
    n_chunks = max(1, math.ceil(cfg.frames / (iters * frames_per_iter)))
    updates = max(1, round(cfg.num_envs * cfg.updates_per_step))
    return Derived(env, frames_per_iter, iters, updates, n_chunks)


def init_carry(cfg: TrainConfig, d: Derived) -> Carry:
    env, s, n = d.env, cfg.seeds, cfg.num_envs
    keys = jax.random.split(jax.random.PRNGKey(cfg.seed), s)
    per_seed = jax.vmap(lambda k: jax.random.split(k, 4))(keys)   # (S, 4, key)
    agents = agent.init_seeds(per_seed[:, 0], env.observation_shape, env.action_size, cfg.agent)
    batched = envs.VmapAutoReset(env, s * n)
    env_keys = jax.vmap(lambda k: jax.random.split(k, n))(per_seed[:, 1]).reshape((s * n,) + keys.shape[1:])
    env_state = jax.jit(batched.reset_from_keys)(env_keys)
    capacity = max(cfg.replay_capacity, n)
    buffer = replay.init(capacity, n, env.observation_shape[:2] + (3,), env.action_size,
                         cfg.frame_stack, env.max_agent_steps)
    first = env_state.obs[..., -3:].reshape((s, n) + env_state.obs.shape[1:3] + (3,))
    buffers = jax.vmap(lambda f: replay.start_episodes(buffer, f))(first)
    return Carry(agents=agents, buffers=buffers, env_state=env_state, key=per_seed[:, 2],
                 iteration=jnp.zeros((), jnp.int32))


def make_chunk(cfg: TrainConfig, d: Derived, seeds: int | None = None):
    """The compiled chunk: `iters_per_chunk` iterations of act -> step -> insert -> update.

    `seeds` is how many seeds this program holds (default all; fewer per device under
    `shard_map`). Each per-seed output of the summary has that leading axis.
    """
    env, n = d.env, cfg.num_envs
    s = cfg.seeds if seeds is None else seeds
    batched = envs.VmapAutoReset(env, s * n)
    lo, hi = env.action_spec

    act_seeds = agent.act_seeds(cfg.seed_loop)
    update_seeds = agent.seed_loop(cfg.seed_loop)

    def iteration(carry: Carry, _):
        keys = jax.vmap(lambda k: jax.random.split(k, 4))(carry.key)  # (S, 4, key)
        obs = carry.env_state.obs.reshape((s, n) + env.observation_shape)
        policy = act_seeds(carry.agents, obs, keys[:, 1])
        uniform = jax.vmap(lambda k: jax.random.uniform(k, (n, env.action_size), minval=lo, maxval=hi))(keys[:, 2])
        warm = carry.iteration * n < cfg.init_steps
        action = jnp.where(warm, uniform, policy)
        state = batched.step(carry.env_state, action.reshape(s * n, -1))
        ended = state.done | state.truncated

        def per_seed(x):
            return x.reshape((s, n) + x.shape[1:])

        buffers = jax.vmap(replay.insert)(
            carry.buffers, action, per_seed(state.reward), per_seed(state.info["terminal_obs"][..., -3:]),
            per_seed(state.done), per_seed(ended), per_seed(state.obs[..., -3:]))

        def do_updates(agents):
            def one(agents, k):
                ks = jax.vmap(jax.random.split)(k)
                batch = jax.vmap(lambda b, kk: replay.sample(b, kk, cfg.batch_size))(buffers, ks[:, 0])
                return update_seeds(agents, batch, ks[:, 1])
            update_keys = jax.vmap(lambda k: jax.random.split(k, d.updates_per_iter))(keys[:, 3])
            agents, metrics = jax.lax.scan(one, agents, jnp.swapaxes(update_keys, 0, 1))
            return agents, jax.tree.map(lambda m: jnp.mean(m, 0), metrics)

        def no_updates(agents):
            template = jax.eval_shape(do_updates, agents)[1]
            return agents, jax.tree.map(lambda t: jnp.zeros(t.shape, t.dtype), template)

        # `iteration` is unbatched, so this cond skips the updates during warm-up for real.
        agents, metrics = jax.lax.cond((carry.iteration + 1) * n >= cfg.init_steps, do_updates,
                                       no_updates, carry.agents)
        out = dict(metrics, episode_return=per_seed(state.info["terminal_return"]),
                   episode_ended=per_seed(ended),
                   qpos_finite=jnp.all(per_seed(jnp.isfinite(state.data.qpos)), axis=(1, 2)))
        new = carry.replace(agents=agents, buffers=buffers, env_state=state, key=keys[:, 0],
                            iteration=carry.iteration + 1)
        return new, out

    def chunk(carry: Carry):
        carry, out = jax.lax.scan(iteration, carry, length=d.iters_per_chunk)
        ended = out.pop("episode_ended")
        returns = out.pop("episode_return")
        finite = jnp.all(out.pop("qpos_finite"), axis=0)  # per seed
        summary = {k: jnp.mean(v, 0) for k, v in out.items()}  # per seed
        n_ended = jnp.sum(ended, axis=(0, 2))
        summary["train_return"] = jnp.where(n_ended > 0, jnp.sum(returns, axis=(0, 2)) / jnp.maximum(n_ended, 1),
                                            jnp.nan)
        summary["physics_finite"] = finite
        return carry, summary

    return chunk


def resolve_devices(devices: str | int, seeds: int, available: list | None = None) -> list:
    """The devices to shard seeds over: 'all' (the most that divide the seeds) or a count,
    which must divide the seeds (no padding: a padded seed would cost a device for nothing)."""
    available = jax.devices() if available is None else available
    n = len(available) if devices in ("all", 0, None) else int(devices)
    if not 1 <= n <= len(available):
        raise SystemExit(f"error: --devices {devices}: {len(available)} device(s) available")
    n = min(n, seeds) if devices in ("all", 0, None) else n
    while seeds % n:  # 'all' picks the largest count that divides the seeds
        if devices not in ("all", 0, None):
            raise SystemExit(f"error: --seeds {seeds} does not divide over --devices {n}; "
                             f"use a multiple of {n} seeds or fewer devices")
        n -= 1
    return available[:n]


def seed_specs(carry: Carry):
    """PartitionSpecs splitting every per-seed leaf along its leading axis; scalars replicate.

    Every array in the carry with a leading axis is indexed by seed (agents, buffers, keys)
    or by seed-major env (env states, seeds x envs), so splitting that axis keeps each
    seed's data, and its gradients, on one device.
    """
    from jax.sharding import PartitionSpec
    return jax.tree.map(lambda leaf: PartitionSpec("seed") if leaf.ndim else PartitionSpec(), carry)


def seed_mesh(devices: list):
    """The 1-D 'seed' mesh over `devices` that seeds are split along."""
    from jax.sharding import Mesh
    return Mesh(np.asarray(devices), ("seed",))


def seed_shardings(carry: Carry, devices: list):
    """`seed_specs` as NamedShardings over the `seed_mesh` of `devices`."""
    from jax.sharding import NamedSharding
    mesh = seed_mesh(devices)
    return jax.tree.map(lambda spec: NamedSharding(mesh, spec), seed_specs(carry))


def per_device(make, cfg: TrainConfig, d: Derived, devices: list, in_specs, out_specs, donate=()):
    """jit `make(cfg, d, seeds)` on one device, or `shard_map` it over a 'seed' mesh of `devices`.

    Under `shard_map` each device runs exactly the single-device program on its
    `seeds / len(devices)` seeds: nothing crosses devices, so gradients never mix.
    """
    if len(devices) == 1:
        return jax.jit(make(cfg, d, cfg.seeds), donate_argnums=donate)
    local = make(cfg, d, cfg.seeds // len(devices))
    return jax.jit(jax.shard_map(local, mesh=seed_mesh(devices), in_specs=in_specs, out_specs=out_specs, check_vma=False),
                   donate_argnums=donate)


def make_eval(cfg: TrainConfig, d: Derived, seeds: int | None = None):
    """`evaluate(agents, keys (seeds * eval_episodes,))` -> (mean deterministic return per seed,
    frames (1, T, H, W, 3) of the first seed's first episode)."""
    env, e = d.env, cfg.eval_episodes
    s = cfg.seeds if seeds is None else seeds
    policy = agent.act_seeds(cfg.seed_loop, deterministic=True)

    def evaluate(agents, keys):
        state = jax.vmap(env.reset)(keys)
        unused = jax.random.split(jax.random.PRNGKey(0), s)  # deterministic actions draw nothing

        def step(state, _):
            obs = state.obs.reshape((s, e) + env.observation_shape)
            action = policy(agents, obs, unused)
            state = jax.vmap(env.step)(state, action.reshape(s * e, -1))
            return state, state.obs[0, ..., -3:]

        state, frames = jax.lax.scan(step, state, length=env.max_agent_steps)
        returns = state.metrics["episode_return"].reshape(s, e).mean(1)
        return returns, frames[None]

    return evaluate


# ---------------------------------------------------------------------------------- host side

class GracefulExit:
    """Turns SIGINT/SIGTERM into a flag checked between chunks (a checkpoint is written first)."""

    def __init__(self):
        self.requested = False
        self._old = {}

    def __enter__(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame):
        self.requested = True

    def __exit__(self, *exc):
        for sig, handler in self._old.items():
            signal.signal(sig, handler)


def check_replay_fits(cfg: TrainConfig, d: Derived) -> None:
    need = cfg.seeds * replay.nbytes(cfg.replay_capacity, cfg.num_envs, (cfg.height, cfg.width, 3),
                                     d.env.action_size, d.env.max_agent_steps)
    device = jax.devices()[0]
    limit = None
    try:
        stats = device.memory_stats() or {}
        limit = stats.get("bytes_limit")
    except Exception:  # CPU backends may not report memory
        limit = None
    if limit is None and hasattr(os, "sysconf"):
        limit = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    if limit is not None and need > 0.8 * limit:
        raise SystemExit(f"error: the replay buffers need {need / 2**30:.1f} GiB ({cfg.seeds} seeds x "
                         f"{cfg.replay_capacity} transitions x {cfg.height}x{cfg.width}x3 bytes) but "
                         f"{device.platform} has {limit / 2**30:.1f} GiB; lower --replay-capacity or --seeds")


def _jsonable(value):
    """Arrays -> lists, NaN -> None (e.g. no episode ended in a chunk), so rows are strict JSON."""
    arr = np.asarray(value, dtype=float)
    out = np.where(np.isnan(arr), None, arr).tolist() if arr.ndim else (None if np.isnan(arr) else float(arr))
    return out


class Run:
    """A run directory: config, metrics, plots, videos, checkpoints."""

    def __init__(self, out: str):
        self.out = out
        self.ckpt_dir = os.path.abspath(os.path.join(out, "checkpoints"))

    def write_config(self, cfg: TrainConfig):
        with open(os.path.join(self.out, "config.json"), "w") as f:
            json.dump(dataclasses.asdict(cfg), f, indent=1)

    def log(self, row: dict):
        with open(os.path.join(self.out, "metrics.jsonl"), "a") as f:
            f.write(json.dumps(row) + "\n")

    def save(self, carry: Carry, chunk: int):
        import orbax.checkpoint as ocp
        path = os.path.join(self.ckpt_dir, f"chunk_{chunk:06d}")
        tmp = path + ".tmp"
        with ocp.StandardCheckpointer() as ckpt:
            ckpt.save(tmp, _leaves_to_save(carry), force=True)
        os.replace(tmp, path)  # a checkpoint exists whole or not at all

    def latest(self) -> tuple[str, int] | None:
        if not os.path.isdir(self.ckpt_dir):
            return None
        done = sorted(p for p in os.listdir(self.ckpt_dir) if p.startswith("chunk_") and not p.endswith(".tmp"))
        return (os.path.join(self.ckpt_dir, done[-1]), int(done[-1].split("_")[1])) if done else None

    def restore(self, template: Carry) -> tuple[Carry, int]:
        import orbax.checkpoint as ocp
        found = self.latest()
        if found is None:
            raise SystemExit(f"error: no checkpoint in {self.ckpt_dir}; nothing to resume")
        path, chunk = found
        try:
            with ocp.StandardCheckpointer() as ckpt:
                wanted = jax.tree.map(ocp.utils.to_shape_dtype_struct, _leaves_to_save(template))
                restored = ckpt.restore(path, wanted)
        except Exception as err:  # orbax raises many kinds; the user needs one line
            raise SystemExit(f"error: checkpoint {path} could not be read ({type(err).__name__}); "
                             "nothing was overwritten") from None
        leaves, treedef = jax.tree.flatten(template)
        leaves = [restored.get(f"leaf_{i:05d}", leaf) for i, leaf in enumerate(leaves)]
        return jax.tree.unflatten(treedef, leaves), chunk


def _leaves_to_save(carry) -> dict:
    """The carry's leaves by position; orbax cannot store zero-size arrays (e.g. empty `act`)."""
    return {f"leaf_{i:05d}": leaf for i, leaf in enumerate(jax.tree.leaves(carry)) if leaf.size}


def train(cfg: TrainConfig, out: str, resume: bool = False, progress: bool = True,
          max_chunks: int | None = None, devices: str | int = "all") -> list[dict]:
    """Run (or continue) training; returns the metric rows logged in this call.

    Seeds are sharded over `devices` ('all' or a count; multi-host: call
    `jax.distributed.initialize()` first and every process runs this same function).
    """
    d = derive(cfg)
    check_replay_fits(cfg, d)
    run = Run(out)
    os.makedirs(out, exist_ok=True)
    if not resume:
        run.write_config(cfg)
    carry = init_carry(cfg, d)
    start_chunk = 0
    if resume:
        carry, start_chunk = run.restore(carry)
    used = resolve_devices(devices, cfg.seeds)
    from jax.sharding import PartitionSpec
    carry = jax.device_put(carry, seed_shardings(carry, used))
    specs, by_seed = seed_specs(carry), PartitionSpec("seed")
    chunk_fn = per_device(make_chunk, cfg, d, used, (specs,), (specs, by_seed), donate=0)
    evaluate = per_device(make_eval, cfg, d, used, (specs.agents, by_seed), (by_seed, by_seed))
    accelerator = jax.devices()[0].platform != "cpu"
    if not accelerator:
        print("note: no accelerator found, running on CPU; this is slow. Shorten the run with --frames.",
              file=sys.stderr, flush=True)
    frames_per_chunk = d.iters_per_chunk * d.frames_per_iter
    eval_key = jax.random.PRNGKey(cfg.seed + 1)
    rows, last_eval = [], None
    bar = _progress(cfg.frames, start_chunk * frames_per_chunk, progress)
    end_chunk = d.n_chunks if max_chunks is None else min(d.n_chunks, start_chunk + max_chunks)
    with GracefulExit() as stop:
        for chunk in range(start_chunk, end_chunk):
            t0 = time.perf_counter()
            carry, summary = chunk_fn(carry)
            summary = _to_host(summary)
            seconds = time.perf_counter() - t0
            frames = (chunk + 1) * frames_per_chunk
            _check_finite(summary, run)
            row = {"chunk": chunk + 1, "frames": frames, "fps_per_seed": frames_per_chunk / seconds,
                   "seconds": seconds, **{k: _jsonable(v) for k, v in summary.items()
                                          if k != "physics_finite"}}
            if chunk == start_chunk and not accelerator:
                eta = seconds * (end_chunk - chunk - 1)
                print(f"note: first chunk took {seconds:.0f}s (compile included); projected "
                      f"{eta / 60:.0f} more minutes for {cfg.frames} frames", file=sys.stderr, flush=True)
            due_eval = frames // cfg.eval_every > (frames - frames_per_chunk) // cfg.eval_every
            if due_eval or chunk + 1 == d.n_chunks:
                # Keyed by the chunk index, so a resumed run evaluates exactly as an uninterrupted one.
                keys = jax.random.split(jax.random.fold_in(eval_key, chunk + 1), cfg.seeds * cfg.eval_episodes)
                t1 = time.perf_counter()
                returns, video = _to_host(evaluate(carry.agents, keys))
                video = video[0]
                last_eval = np.asarray(returns)
                row["eval_return"] = _jsonable(last_eval)
                row["eval_seconds"] = time.perf_counter() - t1
                run.log(row)
                rows.append(row)
                artefacts.learning_curve(out)
                if chunk + 1 == d.n_chunks:
                    artefacts.video(os.path.join(out, "eval.gif"), np.asarray(video))
            else:
                run.log(row)
                rows.append(row)
            due_ckpt = frames // cfg.ckpt_every > (frames - frames_per_chunk) // cfg.ckpt_every
            if due_ckpt or stop.requested or chunk + 1 == end_chunk:
                run.save(carry, chunk + 1)
            bar.update(frames_per_chunk, row.get("fps_per_seed"), last_eval)
            if stop.requested:
                print("stopped by signal; checkpoint written, continue with --resume", file=sys.stderr)
                break
    bar.close()
    if end_chunk == d.n_chunks:
        artefacts.transfer_grid(os.path.join(out, "transfer.png"), carry, cfg, d)
    return rows


def _to_host(tree):
    """Device values -> numpy; across processes (multi-host) every process gets all seeds."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils
        return multihost_utils.process_allgather(tree, tiled=True)
    return jax.device_get(tree)


def _check_finite(summary: dict, run: Run) -> None:
    finite = np.asarray(summary["physics_finite"]).reshape(-1)
    if not finite.all():
        raise SystemExit(f"error: NaN in the physics state of seed(s) {np.flatnonzero(~finite).tolist()}; "
                         f"last good checkpoint kept in {run.ckpt_dir}")
    for k, v in summary.items():
        if k in ("train_return", "physics_finite"):
            continue
        if not np.all(np.isfinite(np.asarray(v))):
            raise SystemExit(f"error: NaN in {k}; last good checkpoint kept in {run.ckpt_dir}")


class _progress:
    def __init__(self, total, initial, enabled):
        self.bar = None
        if enabled:
            from tqdm import tqdm
            self.bar = tqdm(total=total, initial=initial, unit="frame", dynamic_ncols=True)

    def update(self, n, fps, last_eval):
        if self.bar is not None:
            post = {"fps/seed": f"{fps:.0f}"}
            if last_eval is not None:
                post["eval"] = f"{float(np.mean(last_eval)):.0f}"
            self.bar.set_postfix(post)
            self.bar.update(n)

    def close(self):
        if self.bar is not None:
            self.bar.close()


# ---------------------------------------------------------------------------------- CLI

def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m cibc_jax.train",
                                description="Train CIBC on a DMC task from pixels, entirely on device.")
    p.add_argument("--task", default="walker_walk", help=f"one of: {', '.join(envs.TASKS)}")
    p.add_argument("--frames", type=int, default=500_000, help="env frames (control steps) per seed")
    p.add_argument("--seeds", type=int, default=1, help="independent seeds trained in one program")
    p.add_argument("--num-envs", type=int, default=1, help="envs per seed")
    p.add_argument("--seed", type=int, default=0, help="base PRNG seed")
    p.add_argument("--batch-size", type=int, default=512)
    p.add_argument("--replay-capacity", type=int, default=100_000, help="transitions per seed")
    p.add_argument("--init-steps", type=int, default=1000, help="agent steps of random actions")
    p.add_argument("--updates-per-step", type=float, default=1.0, help="updates per agent step")
    p.add_argument("--eval-every", type=int, default=10_000, help="frames between evaluations")
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--ckpt-every", type=int, default=50_000, help="frames between checkpoints")
    p.add_argument("--chunk-frames", type=int, default=0, help="frames per compiled chunk (0: eval-every)")
    p.add_argument("--size", type=int, default=84, help="image height and width")
    p.add_argument("--action-repeat", type=int, default=0, help="0: the task's default")
    p.add_argument("--no-style", action="store_true", help="ablation: no style transfer network")
    p.add_argument("--no-content", action="store_true", help="ablation: no content transfer network")
    p.add_argument("--augment", choices=["none", "shift"], default="none")
    p.add_argument("--hidden-dim", type=int, default=1024)
    p.add_argument("--bf16", action="store_true", help="bf16 convs and matmuls")
    p.add_argument("--seed-loop", choices=["map", "vmap"], default="map",
                   help="how a device runs its seeds: 'map' one after another (default, fast convs on "
                        "GPUs) or 'vmap' batched (grouped convs)")
    p.add_argument("--out", default=None, help="run directory (default runs/TASK)")
    p.add_argument("--resume", default=None, metavar="DIR", help="continue the run in DIR")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run directory")
    p.add_argument("--devices", default="all", help="'all' or how many devices to shard seeds over")
    p.add_argument("--no-progress", action="store_true")
    return p


def config_from_args(args, parser) -> TrainConfig:
    if args.task not in envs.TASKS:
        parser.error(f"unknown task {args.task!r}; valid tasks: {', '.join(envs.TASKS)}")
    for name in ("frames", "seeds", "num_envs", "batch_size", "replay_capacity", "eval_every",
                 "eval_episodes", "ckpt_every", "size", "hidden_dim"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.init_steps < 0 or args.updates_per_step <= 0:
        parser.error("--init-steps must be >= 0 and --updates-per-step > 0")
    agent_cfg = AgentConfig(style=not args.no_style, content=not args.no_content, augment=args.augment,
                            hidden_dim=args.hidden_dim,
                            compute_dtype="bfloat16" if args.bf16 else "float32")
    return TrainConfig(task=args.task, frames=args.frames, seeds=args.seeds, num_envs=args.num_envs,
                       init_steps=args.init_steps, batch_size=args.batch_size,
                       replay_capacity=args.replay_capacity, updates_per_step=args.updates_per_step,
                       eval_every=args.eval_every, eval_episodes=args.eval_episodes,
                       ckpt_every=args.ckpt_every, chunk_frames=args.chunk_frames, height=args.size,
                       width=args.size, action_repeat=args.action_repeat, seed=args.seed,
                       seed_loop=args.seed_loop, agent=agent_cfg)


def load_config(path: str) -> TrainConfig:
    with open(os.path.join(path, "config.json")) as f:
        raw: dict[str, Any] = json.load(f)
    raw["agent"] = AgentConfig(**raw["agent"])
    return TrainConfig(**raw)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.resume:
        if not os.path.isfile(os.path.join(args.resume, "config.json")):
            parser.error(f"--resume {args.resume}: no config.json there; is it a run directory?")
        cfg, out = load_config(args.resume), args.resume
    else:
        cfg = config_from_args(args, parser)
        out = args.out or os.path.join("runs", cfg.task)
        if os.path.exists(out) and os.listdir(out):
            if not args.overwrite:
                parser.error(f"run directory {out} exists; pass --resume {out} or --overwrite")
            import shutil
            shutil.rmtree(out)
    if args.devices != "all" and not args.devices.isdigit():
        parser.error(f"--devices must be 'all' or a positive count, got {args.devices!r}")
    rows = train(cfg, out, resume=bool(args.resume), progress=not args.no_progress,
                 devices=args.devices if args.devices == "all" else int(args.devices))
    if rows and "eval_return" in rows[-1]:
        print(f"final eval return per seed: {rows[-1]['eval_return']}  (run directory: {out})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
