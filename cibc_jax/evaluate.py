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
    from cibc_jax.command_line import OneLineParser  # bad flags: one line, as for training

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

    from cibc_jax import envs
    from cibc_jax.program import loop
    from cibc_jax.program.episodes import env_kwargs, episodes_program, video_program
    from cibc_jax.run import artefacts, diskfull
    from cibc_jax.run import run_dir as rd
    from cibc_jax.run.restore import restore_agents
    from cibc_jax.agent import make_agent
    from cibc_jax.config import ConfigError
    from cibc_jax.program.schedule import make_schedule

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


def main(argv=None) -> int:
    from cibc_jax.run import diskfull
    from cibc_jax import xla_flags
    from cibc_jax.run import run_dir as rd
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
