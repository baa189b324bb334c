"""Deterministic episodes of every seed's policy and a video of one, as compiled programs kept for
the process: `evaluate`'s from a checkpoint, acting as the training program's evaluation does."""
from __future__ import annotations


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

    from cibc_jax.program import programs, seeds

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

    from cibc_jax import envs
    from cibc_jax.program import programs

    def build():
        render_env = env if not video_size else envs.make(cfg.task, **{**env_kwargs(cfg, colors), "height": video_size,
                                                                        "width": video_size})
        if render_env.palette is None:
            return jax.jit(lambda physics, color: jax.lax.map(render_env.render, physics))
        return jax.jit(lambda physics, color: jax.lax.map(lambda d: render_env.render(d, color), physics))

    return programs.cached("video", (*programs.env_key(cfg), video_size, colors), build)
