"""DeepMind Control Suite tasks on MuJoCo MJX that observe on-device rendered pixels.

    env = cibc_jax.envs.make("walker_walk")
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    state = jax.jit(env.step)(state, jnp.zeros(env.action_size))
"""
from cibc_jax.envs.env import EPISODE_CONTROL_STEPS, Env, State, make
from cibc_jax.envs.rewards import tolerance
from cibc_jax.envs.tasks import TASKS
from cibc_jax.envs.wrappers import VmapAutoReset

__all__ = ["EPISODE_CONTROL_STEPS", "Env", "State", "TASKS", "VmapAutoReset", "make", "tolerance"]
