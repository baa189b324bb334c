"""`python -m cibc_jax.evaluate RUN_DIR`: deterministic episodes of a run's policy from a checkpoint.

Loads the newest intact checkpoint (or `--frames F`'s), reads only the agents from it (no replay
buffer), runs `--episodes` deterministic episodes per seed with the run's task and settings, prints
the returns and writes `RUN_DIR/eval_<frames>.json`; `--video` also writes `eval_<frames>.gif`
(seed 0's first episode, at the task's control rate; `--video-size` renders it larger).
`--colors easy|hard` runs the episodes under DMC-GB's colour shifts (one of the set's 100 settings
drawn per episode) and names its files `eval_<frames>_color_<set>.*`. `--out DIR` writes the files
there instead of the run directory (a run on a read-only disk, say).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

from cibc_jax import _startup  # noqa: F401  (sets MUJOCO_GL before mujoco loads)


def build_parser() -> argparse.ArgumentParser:
    from cibc_jax.cli import OneLineParser  # bad flags: one line, as for training

    p = OneLineParser(prog="python -m cibc_jax.evaluate", description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("run", metavar="RUN_DIR", help="a run directory (holds config.json and checkpoints/)")
    p.add_argument("--frames", type=int, default=None,
                   help="evaluate the checkpoint taken at these frames per seed (default: the newest intact one)")
    p.add_argument("--episodes", type=int, default=None, help="episodes per seed (default: the run's eval_episodes)")
    p.add_argument("--seed", type=int, default=0, help="seed of the episodes' initial states")
    p.add_argument("--video", action="store_true", help="write eval_<frames>.gif: seed 0's first episode")
    p.add_argument("--video-size", type=int, default=None,
                   help="the video's height and width in pixels (default: the run's image size)")
    from cibc_jax.envs.colors import NAMES
    p.add_argument("--out", default=None, metavar="DIR",
                   help="write eval_<frames>.json (and the video) here (default: the run directory)")
    p.add_argument("--colors", choices=NAMES, default=None, metavar="SET",
                   help=f"evaluate under DMC-GB's colour shifts: {' or '.join(NAMES)} (default: dm_control's colours)")
    return p


def evaluate(run_path: str, frames: int | None = None, episodes: int | None = None, seed: int = 0,
             video: bool = False, video_size: int | None = None, say=print, colors: str | None = None,
             out: str | None = None) -> dict:
    """Run the evaluation and write its files; returns the record written to eval_<frames>.json."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from cibc_jax import artefacts, diskfull, envs, loop
    from cibc_jax import run_dir as rd
    from cibc_jax.agent import make_agent
    from cibc_jax.config import ConfigError
    from cibc_jax.schedule import make_schedule

    run = rd.RunDir(run_path)
    for line in run.recover_when_idle():   # what a kill left (a save, an --overwrite), as a start would
        say(f"note: {line}")
    if not os.path.isfile(run.file(rd.CONFIG)):
        raise rd.RunDirError(f"{run_path} has no config.json; is it a run directory?")
    cfg = run.read_config()
    if episodes is not None and episodes < 1:
        raise ConfigError(f"--episodes must be >= 1, got {episodes}")
    if video_size is not None and video_size < 16:
        raise ConfigError(f"--video-size must be >= 16, got {video_size}")
    target = out or run.path
    writable = os.path.isdir(target) and os.access(target, os.W_OK) if out is None else \
        os.access(diskfull.existing(target), os.W_OK)
    if not writable:   # before any episode runs
        raise ConfigError(f"cannot write the evaluation's record in {target}: " + (
            "the run directory is read-only; pass --out DIR to write it elsewhere" if out is None
            else "the directory is read-only; pass another --out"))
    schedule = make_schedule(cfg)
    agent = make_agent(cfg)
    env = envs.make(cfg.task, **env_kwargs(cfg, colors))
    agents, iteration = restore_agents(run, cfg, agent, env, frames, say)
    at_frames = schedule.frames(iteration)
    n = int(episodes or cfg.eval_episodes)

    rollout = episodes_program(cfg, agent, env, n, colors)
    started = time.perf_counter()
    reset_keys = jax.vmap(lambda s: jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), s), n))(
        jnp.arange(cfg.seeds))
    total, first_episode = rollout(loop.policies(agent, jax.tree.map(jnp.asarray, agents), cfg.seeds), reset_keys)
    returns = [[float(x) for x in row] for row in np.asarray(total)]
    video_frames = np.asarray(video_program(cfg, env, video_size, colors)(*first_episode)) if video else None
    record = {"run": os.path.abspath(run.path), "task": cfg.task, "frames": int(at_frames), "iteration": int(iteration),
              "episodes": n, "seed": int(seed), "colors": colors or "default", "returns": returns,
              "mean_per_seed": [float(np.mean(r)) for r in returns], "seconds": time.perf_counter() - started}
    stem = f"eval_{at_frames}" + (f"_color_{colors}" if colors else "")
    advice = "" if out else " (--out DIR writes it elsewhere)"
    with diskfull.writing(f"the evaluation's record{advice}", target):
        os.makedirs(target, exist_ok=True)
        path = os.path.join(target, f"{stem}.json")
        with open(path, "w") as f:
            json.dump(record, f, indent=1)
        record["written"] = [path]
        if video:
            gif = os.path.join(target, f"{stem}.gif")
            artefacts.video(gif, video_frames, env.control_timestep * env.action_repeat)
            record["written"].append(gif)
    return record


def restore_agents(run, cfg, agent, env, frames: int | None = None, say=print):
    """(the agents of every seed, the iteration) of the run's checkpoint at `frames` (default: the newest
    intact one), read alone (no replay buffer); CheckpointError naming those there are where none is."""
    import jax
    import numpy as np

    from cibc_jax import checkpoints as ck
    from cibc_jax import extend
    from cibc_jax import run_dir as rd
    from cibc_jax import seeds
    from cibc_jax.config import ConfigError, TrainConfig
    from cibc_jax.schedule import make_schedule

    iteration = None
    if frames is not None:
        schedule = make_schedule(cfg)
        available = {schedule.frames(i): i for i, _ in run.checkpoints()}
        if frames not in available:
            raise rd.CheckpointError(f"no checkpoint at {frames} frames in {run.checkpoint_dir}; there are: "
                                     + (", ".join(str(f) for f in sorted(available)) or "none"))
        iteration = available[frames]
    keys = jax.random.split(jax.random.PRNGKey(cfg.seed), cfg.seeds)
    template = jax.eval_shape(lambda k: seeds.init_seeds(agent, k, env.observation_shape, env.action_size), keys)
    template = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), template)

    def shorter(saved: dict):   # a checkpoint of the shorter run this one extends: the same agents
        try:
            was = TrainConfig.from_dict(saved)
        except (ConfigError, TypeError, KeyError):
            return None
        return (template, was) if extend.extends(was, cfg) else None
    tree, it, _ = ck.restore(run.checkpoint_dir, template, cfg, say, part="agents", iteration=iteration,
                             quarantine=False, older=shorter)
    return tree, it


def env_kwargs(cfg, colors: str | None = None) -> dict:
    """The evaluation env's keywords: the run's settings, in dm_control's colours or under `colors`."""
    return {**cfg.env_kwargs(training=False), **({"colors": colors} if colors else {})}


def episodes_program(cfg, agent, env, n: int, colors: str | None = None):
    """The compiled `rollout(policies, reset_keys)`: n deterministic episodes per seed of every seed's
    `policy_params` (stacked by seed, `loop.policies`) from reset keys (S, n), acting through the
    run's seed loop as its training program's evaluation does (`env` made with `env_kwargs(cfg,
    colors)`: under a colour set each episode draws its setting from its reset key, as the training
    program's shifted evaluation episodes do). Returns (returns (S, n), (seed 0's first episode's
    physics states (T + 1, ...), its colour row or -1)): what `video_program` renders.

    One program with or without a video (the returns cannot depend on it), kept per process
    (programs.py): every evaluation of the same settings and episode count shares it (`evaluate`
    called again; the test that checks the in-loop evaluation with it).
    """
    import jax
    import jax.numpy as jnp

    from cibc_jax import programs, seeds

    def build():
        greedy = seeds.act_seeds(cfg.seed_loop, agent, deterministic=True)
        step = jax.vmap(jax.vmap(env.step))

        def first(state):
            return jax.tree.map(lambda x: x[0, 0], state.data)

        def first_color(state):
            return state.info["color"][0, 0] if "color" in state.info else jnp.int32(-1)

        @jax.jit
        def rollout(policies, reset_keys):
            start = jax.vmap(jax.vmap(env.reset))(reset_keys)
            unused = jax.random.split(jax.random.PRNGKey(0), reset_keys.shape[0])  # greedy actions draw nothing
            shape = reset_keys.shape[:2]

            def body(carry, _):
                state, total, ended = carry
                state = step(state, greedy(policies, state.obs, unused))
                total = total + jnp.where(ended, 0.0, state.reward)
                ended = ended | state.done | state.truncated
                return (state, total, ended), first(state)

            (_, total, _), physics = jax.lax.scan(body, (start, jnp.zeros(shape), jnp.zeros(shape, bool)), None,
                                                  length=env.max_agent_steps)
            episode = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first(start), physics)
            return total, (episode, first_color(start))
        return rollout

    key = (agent, *programs.env_key(cfg), cfg.seed_loop, n, colors)
    return programs.cached("evaluate", key, build)


def video_program(cfg, env, video_size: int | None = None, colors: str | None = None):
    """The compiled `frames(physics, color)`: the task camera's images (T + 1, H, W, 3) of physics
    states (T + 1, ...) in the episode's colour row (-1: dm_control's colours), one frame at a time
    (`lax.map`: a whole episode's rays at once would not fit a GPU at --video-size 256), at
    `video_size` pixels if given, else the run's."""
    import jax

    from cibc_jax import envs, programs

    def build():
        render_env = env if not video_size else envs.make(cfg.task, **{**env_kwargs(cfg, colors), "height": video_size,
                                                                        "width": video_size})
        if render_env.palette is None:
            return jax.jit(lambda physics, color: jax.lax.map(render_env.render, physics))
        return jax.jit(lambda physics, color: jax.lax.map(lambda d: render_env.render(d, color), physics))

    return programs.cached("video", (*programs.env_key(cfg), video_size, colors), build)


def main(argv=None) -> int:
    from cibc_jax import diskfull, xla_flags
    from cibc_jax import run_dir as rd
    from cibc_jax.config import ConfigError

    xla_flags.apply_gpu_defaults()   # before any backend starts
    args = build_parser().parse_args(argv)
    try:
        record = evaluate(args.run, args.frames, args.episodes, args.seed, args.video, args.video_size,
                          say=lambda m: print(m, file=sys.stderr), colors=args.colors, out=args.out)
    except (ConfigError, rd.RunDirError, rd.CheckpointError, diskfull.WriteError) as err:  # nothing to evaluate from
        print(f"error: {err}", file=sys.stderr)
        return 2
    for s, r in enumerate(record["mean_per_seed"]):
        print(f"seed {s}: mean return {r:.1f} over {record['episodes']} episodes "
              f"(min {min(record['returns'][s]):.1f}, max {max(record['returns'][s]):.1f})")
    shift = "" if record["colors"] == "default" else f" under DMC-GB color_{record['colors']}"
    print(f"{record['task']} at {record['frames']} frames{shift}: wrote " + ", ".join(record["written"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
