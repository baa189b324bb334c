"""On-device circular replay buffer of uint8 frames, each stored once; stacks rebuilt at sample time.

Layout for `num_envs` envs stepped together (one `insert` per env step, all envs at once):
slot `i` of env `e` holds one transition of that env, `(action, reward, terminal, last)`,
and the frame it led to (the true next frame, also where the episode ended). An episode's
first frame (the reset frame) is kept once in a small ring `starts`, indexed by the
episode's number. A transition's observation at episode time `p` stacks the frames of
times `p-k+1 .. p`, clamped at 0 like the env's reset stack, so no stack ever spans an
episode boundary. Truncation (`last` without `terminal`) is bootstrapped through.

n-step batches (`sample(..., n_step=n)`) draw windows of n consecutive transitions of one
episode: the reward is the discounted sum over the window, `next_obs` the observation n steps
on, `discount` gamma^n. A window that reaches a termination ends there (discount 0); one that
would run past a time limit or past the newest transition is never drawn (DrQ-v2's replay).
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct


class ReplayBuffer(struct.PyTreeNode):
    frames: jax.Array        # uint8 (N, C, H, W, 3): the frame each transition led to
    starts: jax.Array        # uint8 (N, E, H, W, 3): reset frame of episode e % E
    action: jax.Array        # (N, C, A)
    reward: jax.Array        # (N, C)
    terminal: jax.Array      # bool (N, C): true termination (no bootstrap)
    episode_time: jax.Array  # int32 (N, C): the transition's time in its episode (0 = first)
    episode: jax.Array       # int32 (N, C): its episode number (per env)
    current_time: jax.Array  # int32 (N,): time of the next transition
    current_episode: jax.Array  # int32 (N,)
    inserted: jax.Array      # int32 (): transitions inserted per env so far
    frame_stack: int = struct.field(pytree_node=False)

    @property
    def capacity_per_env(self) -> int:
        return self.frames.shape[1]

    @property
    def num_envs(self) -> int:
        return self.frames.shape[0]


def nbytes(capacity: int, num_envs: int, frame_shape: tuple[int, int, int], action_size: int,
           frame_stack: int, episode_steps: int) -> int:
    """Bytes `init` will allocate for these arguments (its layout, read off `jax.eval_shape`)."""
    shapes = jax.eval_shape(lambda: init(capacity, num_envs, frame_shape, action_size, frame_stack, episode_steps))
    return int(sum(math.prod(leaf.shape) * leaf.dtype.itemsize for leaf in jax.tree.leaves(shapes)))


def _start_slots(per_env: int, episode_steps: int) -> int:
    # Episodes of `episode_steps` transitions: at most per_env / episode_steps + 2 overlap the buffer.
    return per_env // max(episode_steps, 1) + 2


def init(capacity: int, num_envs: int, frame_shape: tuple[int, int, int], action_size: int,
         frame_stack: int, episode_steps: int) -> ReplayBuffer:
    """An empty buffer of `capacity` transitions in all (split evenly over the envs)."""
    if capacity < num_envs:
        raise ValueError(f"replay capacity {capacity} is smaller than the number of envs {num_envs}")
    per_env = math.ceil(capacity / num_envs)
    n_starts = _start_slots(per_env, episode_steps)
    h, w, c = frame_shape
    return ReplayBuffer(
        frames=jnp.zeros((num_envs, per_env, h, w, c), jnp.uint8),
        starts=jnp.zeros((num_envs, n_starts, h, w, c), jnp.uint8),
        action=jnp.zeros((num_envs, per_env, action_size), jnp.float32),
        reward=jnp.zeros((num_envs, per_env), jnp.float32),
        terminal=jnp.zeros((num_envs, per_env), bool),
        episode_time=jnp.zeros((num_envs, per_env), jnp.int32),
        episode=jnp.full((num_envs, per_env), -1, jnp.int32),
        current_time=jnp.zeros((num_envs,), jnp.int32),
        current_episode=jnp.zeros((num_envs,), jnp.int32),
        inserted=jnp.zeros((), jnp.int32),
        frame_stack=int(frame_stack))


def start_episodes(buffer: ReplayBuffer, reset_frames: jax.Array) -> ReplayBuffer:
    """Record the first frame (N, H, W, 3) of every env's current episode."""
    slot = buffer.current_episode % buffer.starts.shape[1]
    starts = buffer.starts.at[jnp.arange(buffer.num_envs), slot].set(reset_frames)
    return buffer.replace(starts=starts)


def insert(buffer: ReplayBuffer, action: jax.Array, reward: jax.Array, next_frame: jax.Array,
           terminal: jax.Array, last: jax.Array, reset_frame: jax.Array) -> ReplayBuffer:
    """Append one transition per env.

    Args:
      action (N, A), reward (N,): what was done and earned.
      next_frame (N, H, W, 3): the frame the transition led to (the final frame where it ended).
      terminal (N,): true termination; last (N,): the episode ended (termination or time limit).
      reset_frame (N, H, W, 3): the next episode's first frame, used where `last`.
    """
    n = buffer.num_envs
    envs = jnp.arange(n)
    slot = buffer.inserted % buffer.capacity_per_env
    buffer = buffer.replace(
        frames=buffer.frames.at[:, slot].set(next_frame),
        action=buffer.action.at[:, slot].set(action),
        reward=buffer.reward.at[:, slot].set(reward),
        terminal=buffer.terminal.at[:, slot].set(terminal),
        episode_time=buffer.episode_time.at[:, slot].set(buffer.current_time),
        episode=buffer.episode.at[:, slot].set(buffer.current_episode),
        inserted=buffer.inserted + 1)
    new_episode = buffer.current_episode + last.astype(jnp.int32)
    start_slot = new_episode % buffer.starts.shape[1]
    # Only envs whose episode ended overwrite a start frame (others write back their own).
    starts = buffer.starts.at[envs, start_slot].set(
        jnp.where(last[:, None, None, None], reset_frame, buffer.starts[envs, start_slot]))
    return buffer.replace(starts=starts, current_episode=new_episode,
                          current_time=jnp.where(last, 0, buffer.current_time + 1))


def valid_mask(buffer: ReplayBuffer, n_step: int = 1) -> jax.Array:
    """(N, C) bool: slots whose transition (and n-step window) and whole frame stacks are in the buffer."""
    cap, k = buffer.capacity_per_env, buffer.frame_stack
    slots = jnp.arange(cap)
    newest = buffer.inserted - 1
    # Absolute insertion index of each slot (the most recent write to it).
    absolute = newest - ((newest - slots) % cap)
    filled = (absolute >= 0) & (buffer.inserted > 0)
    oldest = jnp.maximum(buffer.inserted - cap, 0)
    # Frames of episode times >= 1 live in earlier slots: the stack reaches back min(p, k) slots.
    reach = jnp.minimum(buffer.episode_time, k)
    frames_kept = (absolute[None, :] - reach) >= oldest
    start_kept = buffer.episode > (buffer.current_episode[:, None] - buffer.starts.shape[1])
    valid = filled[None, :] & frames_kept & start_kept & (buffer.episode >= 0)
    ended = jnp.zeros_like(valid)  # a termination already inside the window: it ends there
    for j in range(1, n_step):
        ended = ended | jnp.roll(buffer.terminal, -(j - 1), axis=1)
        written = (absolute + j <= newest)[None, :]
        same = jnp.roll(buffer.episode, -j, axis=1) == buffer.episode
        valid = valid & (ended | (written & same))
    return valid


def _frame_at(buffer: ReplayBuffer, env, slot, time_in_episode, episode_time):
    """The frame seen at episode time `q` for the transition at `slot` (time `p`)."""
    cap = buffer.capacity_per_env
    q = jnp.maximum(time_in_episode, 0)
    earlier_slot = (slot - episode_time + q - 1) % cap
    start = buffer.starts[env, buffer.episode[env, slot] % buffer.starts.shape[1]]
    return jnp.where(q == 0, start, buffer.frames[env, earlier_slot])


def gather(buffer: ReplayBuffer, env: jax.Array, slot: jax.Array, n_step: int = 1, discount: float = 0.99) -> dict:
    """The transitions at (env, slot) with rebuilt stacks: obs/next_obs uint8 (B, H, W, 3k).

    With `n_step` > 1 each is the window of `n_step` transitions from (env, slot) (valid windows
    only: `valid_mask(buffer, n_step)`): reward sum_j gamma^j r_j up to a termination, next_obs
    the stack after the window, terminal 1.0 where it ended in a termination; `discount` is
    gamma^n (0 after a termination) for every n."""
    k = buffer.frame_stack
    if n_step == 1:
        def one(e, s):
            p = buffer.episode_time[e, s]
            obs = [_frame_at(buffer, e, s, p - j, p) for j in range(k - 1, -1, -1)]
            nxt = obs[1:] + [buffer.frames[e, s]]
            return jnp.concatenate(obs, -1), jnp.concatenate(nxt, -1)

        obs, next_obs = jax.vmap(one)(env, slot)
        terminal = buffer.terminal[env, slot].astype(jnp.float32)
        return dict(obs=obs, next_obs=next_obs, action=buffer.action[env, slot],
                    reward=buffer.reward[env, slot], terminal=terminal, discount=discount * (1.0 - terminal))

    cap = buffer.capacity_per_env

    def window(e, s):
        p = buffer.episode_time[e, s]
        alive, total, length, gain = jnp.ones(()), jnp.zeros(()), jnp.zeros((), jnp.int32), jnp.ones(())
        for j in range(n_step):
            slot_j = (s + j) % cap
            total = total + alive * gain * buffer.reward[e, slot_j]
            length = length + alive.astype(jnp.int32)
            gain = gain * discount
            alive = alive * (1.0 - buffer.terminal[e, slot_j].astype(jnp.float32))
        obs = [_frame_at(buffer, e, s, p - j, p) for j in range(k - 1, -1, -1)]
        end = p + length  # the episode time after the window
        nxt = [_frame_at(buffer, e, s, end - j, p) for j in range(k - 1, -1, -1)]
        return (jnp.concatenate(obs, -1), jnp.concatenate(nxt, -1), total, 1.0 - alive,
                (discount ** length.astype(jnp.float32)) * alive)

    obs, next_obs, reward, terminal, factor = jax.vmap(window)(env, slot)
    return dict(obs=obs, next_obs=next_obs, action=buffer.action[env, slot], reward=reward,
                terminal=terminal, discount=factor)


def sample_indices(buffer: ReplayBuffer, key: jax.Array, batch_size: int,
                   n_step: int = 1) -> tuple[jax.Array, jax.Array]:
    """(env, slot) of `batch_size` transitions drawn uniformly, with replacement, from the valid entries.

    The r-th valid entry (r uniform in [0, count)) is found by a binary search in the running
    count of valid entries: O(N*C + B log(N*C)) work, where `jax.random.categorical` over
    N*C masked logits would draw B*N*C Gumbel numbers per batch.
    """
    mask = valid_mask(buffer, n_step).reshape(-1)
    running = jnp.cumsum(mask.astype(jnp.int32))
    rank = jax.random.randint(key, (batch_size,), 0, jnp.maximum(running[-1], 1))
    flat = jnp.searchsorted(running, rank, side="right")  # first entry whose count exceeds rank
    return jnp.divmod(flat, buffer.capacity_per_env)


def sample(buffer: ReplayBuffer, key: jax.Array, batch_size: int, n_step: int = 1, discount: float = 0.99) -> dict:
    """`batch_size` transitions (n-step windows) drawn uniformly, with replacement, from the valid ones."""
    env, slot = sample_indices(buffer, key, batch_size, n_step)
    return gather(buffer, env, slot, n_step, discount)
