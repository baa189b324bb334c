"""The agents of a run's checkpoint, read alone (no replay buffer): what `evaluate` and the probe run."""
from __future__ import annotations


def restore_agents(run, cfg, agent, env, frames: int | None = None, say=print):
    """(the agents of every seed, the iteration) of the run's checkpoint at `frames` (default: the newest
    intact one), read alone (no replay buffer); CheckpointError naming those there are where none is."""
    import jax
    import numpy as np

    from cibc_jax.run import checkpoints as ck
    from cibc_jax.run import extend
    from cibc_jax.run import run_dir as rd
    from cibc_jax.program import seeds
    from cibc_jax.config import ConfigError, TrainConfig
    from cibc_jax.program.schedule import make_schedule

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
