"""`python -m cibc_jax.evaluate RUN_DIR`: deterministic episodes of a run's policy from a checkpoint.

Loads the newest intact checkpoint (or `--frames F`'s), reads only the agents from it (no replay
buffer), runs `--episodes` deterministic episodes per seed with the run's task and settings, prints
the returns and writes `RUN_DIR/eval_<frames>.json`; `--video` also writes `eval_<frames>.gif`
(seed 0's first episode, at the task's control rate; `--video-size` renders it larger).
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
    return p


def evaluate(run_path: str, frames: int | None = None, episodes: int | None = None, seed: int = 0,
             video: bool = False, video_size: int | None = None, say=print) -> dict:
    """Run the evaluation and write its files; returns the record written to eval_<frames>.json."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from cibc_jax import artefacts, envs, seeds
    from cibc_jax import run_dir as rd
    from cibc_jax.agent import make_agent
    from cibc_jax.config import ConfigError
    from cibc_jax.schedule import make_schedule

    run = rd.RunDir(run_path)
    if not os.path.isfile(run.file(rd.CONFIG)):
        raise rd.RunDirError(f"{run_path} has no config.json; is it a run directory?")
    cfg = run.read_config()
    if episodes is not None and episodes < 1:
        raise ConfigError(f"--episodes must be >= 1, got {episodes}")
    if video_size is not None and video_size < 16:
        raise ConfigError(f"--video-size must be >= 16, got {video_size}")
    schedule = make_schedule(cfg)
    iteration = None
    if frames is not None:
        available = {schedule.frames(i): i for i, _ in run.checkpoints()}
        if frames not in available:
            raise rd.CheckpointError(f"no checkpoint at {frames} frames in {run.checkpoint_dir}; there are: "
                                     + (", ".join(str(f) for f in sorted(available)) or "none"))
        iteration = available[frames]
    agent = make_agent(cfg)
    env = envs.make(cfg.task, **cfg.env_kwargs())
    keys = jax.random.split(jax.random.PRNGKey(cfg.seed), cfg.seeds)
    template = jax.eval_shape(lambda k: seeds.init_seeds(agent, k, env.observation_shape, env.action_size), keys)
    template = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), template)
    agents, iteration = run.restore(template, cfg, warn=say, part="agents", iteration=iteration,
                                    quarantine=False)
    at_frames = schedule.frames(iteration)
    axes = agent.shared_axes(agents)
    n = int(episodes or cfg.eval_episodes)
    render_env = env if not video_size else envs.make(cfg.task, **{**cfg.env_kwargs(), "height": video_size,
                                                                    "width": video_size})

    def picture(state):
        """The first episode's frame for the video (nothing is rendered without --video)."""
        return render_env.render(jax.tree.map(lambda x: x[0], state.data)) if video else None

    @jax.jit
    def rollout(policy, key):
        """n deterministic episodes: (returns (n,), with --video the first episode's frames (T + 1, H, W, 3))."""
        start = jax.vmap(env.reset)(jax.random.split(key, n))

        def body(carry, _):
            state, total, ended = carry
            action = agent.act(policy, state.obs, jax.random.PRNGKey(0), deterministic=True)
            state = jax.vmap(env.step)(state, action)
            total = total + jnp.where(ended, 0.0, state.reward)
            ended = ended | state.done | state.truncated
            return (state, total, ended), picture(state)

        (_, total, _), frames_ = jax.lax.scan(body, (start, jnp.zeros(n), jnp.zeros(n, bool)), None,
                                              length=env.max_agent_steps)
        return total, (jnp.concatenate([picture(start)[None], frames_]) if video else None)

    started = time.perf_counter()
    returns, video_frames = [], None
    for s in range(cfg.seeds):
        state = seeds.seed_at(agents, axes, s)
        total, pictures = rollout(agent.policy_params(jax.tree.map(jnp.asarray, state)),
                                  jax.random.fold_in(jax.random.PRNGKey(seed), s))
        returns.append([float(x) for x in np.asarray(total)])
        if s == 0 and video:
            video_frames = np.asarray(pictures)
    record = {"run": os.path.abspath(run.path), "task": cfg.task, "frames": int(at_frames), "iteration": int(iteration),
              "episodes": n, "seed": int(seed), "returns": returns,
              "mean_per_seed": [float(np.mean(r)) for r in returns], "seconds": time.perf_counter() - started}
    path = run.file(f"eval_{at_frames}.json")
    with open(path, "w") as f:
        json.dump(record, f, indent=1)
    record["written"] = [path]
    if video:
        gif = run.file(f"eval_{at_frames}.gif")
        artefacts.video(gif, video_frames, env.control_timestep * env.action_repeat)
        record["written"].append(gif)
    return record


def main(argv=None) -> int:
    from cibc_jax import run_dir as rd
    from cibc_jax.config import ConfigError

    args = build_parser().parse_args(argv)
    try:
        record = evaluate(args.run, args.frames, args.episodes, args.seed, args.video, args.video_size,
                          say=lambda m: print(m, file=sys.stderr))
    except (ConfigError, rd.RunDirError, rd.CheckpointError) as err:  # nothing to evaluate from
        print(f"error: {err}", file=sys.stderr)
        return 2
    for s, r in enumerate(record["mean_per_seed"]):
        print(f"seed {s}: mean return {r:.1f} over {record['episodes']} episodes "
              f"(min {min(record['returns'][s]):.1f}, max {max(record['returns'][s]):.1f})")
    print(f"{record['task']} at {record['frames']} frames: wrote " + ", ".join(record["written"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
