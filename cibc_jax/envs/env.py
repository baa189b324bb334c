"""The functional pixel env: `reset(key)`, `step(state, action)`, in the Brax/Playground style."""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from mujoco import mjx

from cibc_jax.envs import colors as colors_lib
from cibc_jax.envs.physics import Simulator, adjust_for_mjx
from cibc_jax.envs.render import Renderer
from cibc_jax.envs.tasks import REGISTRY, TASKS, Task

EPISODE_CONTROL_STEPS = 1000  # dm_control's time limit, in control steps, for every task here
_COLOR_STREAM = 0x636F6C  # fold_in tag of the reset key's colour draw ("col"): the physics draws stay as they were


@struct.dataclass
class State:
    """One env's state. Batched envs carry a leading axis on every leaf."""
    data: mjx.Data
    obs: jax.Array        # uint8 (H, W, 3 * frame_stack), newest frame last
    reward: jax.Array     # reward of the last agent step (summed over action repeats)
    done: jax.Array       # termination
    truncated: jax.Array  # time limit reached (not a termination: bootstrap through it)
    info: dict[str, Any]
    metrics: dict[str, jax.Array]


class Env:
    """A DeepMind Control task on MJX that observes its own rendered pixels.

    One `step` is one agent step: the action is held for `action_repeat` control
    steps and their rewards are summed (PlaNet/CURL protocol). An episode is always
    `episode_length` control steps, so returns are comparable to published DMC ones.

    `colors` (DMC-GB's colour shifts, `envs/colors.py`): None renders dm_control's own colours;
    'easy' / 'hard' (DMC-GB's 100 settings each), 'default' (the model's own colours, as a
    setting) or a list of names and setting dicts builds a palette, and every reset draws one of
    its settings uniformly from the reset key (`info["color"]`, its row), which every frame of that
    episode renders with. `info["color_set"]` = (start, count) limits an env's draws to those rows:
    it is kept across auto-resets (the training loop gives each env its set).
    """

    def __init__(self, task: Task, *, height: int = 84, width: int = 84, frame_stack: int = 3,
                 action_repeat: int | None = None, episode_length: int = EPISODE_CONTROL_STEPS,
                 camera_id: int | None = None, iterations: int | None = None,
                 ls_iterations: int | None = None, colors=None):
        colors_lib.parts(colors)  # a bad spec is a ColorError before anything compiles
        if frame_stack < 1:
            raise ValueError(f"frame_stack must be >= 1, got {frame_stack}")
        self._task = task
        self.action_repeat = int(action_repeat or task.action_repeat)
        if self.action_repeat < 1:
            raise ValueError(f"action_repeat must be >= 1, got {self.action_repeat}")
        if episode_length % self.action_repeat:
            raise ValueError(f"episode_length {episode_length} is not a multiple of "
                             f"action_repeat {self.action_repeat}")
        self.episode_length = int(episode_length)
        self.max_agent_steps = self.episode_length // self.action_repeat
        self.frame_stack = int(frame_stack)
        model = task.load_model()
        task.adjust_model(model)
        adjust_for_mjx(model, iterations or task.solver_iterations,
                       ls_iterations or task.solver_ls_iterations)
        self.sim = Simulator(model, task.control_timestep)
        task.bind(self.sim)
        probe = None if colors is None else colors_lib.probe(task.load_model, task.common_assets())
        table, self.color_ranges = colors_lib.palette(colors, None if probe is None else probe.default)
        self.palette = jnp.asarray(table) if len(table) else None   # (K, 4, 3) settings, or None
        self.renderer = Renderer(model, height, width, task.camera_id if camera_id is None else camera_id,
                                 colors=probe)
        self._ctrl_lo, self._ctrl_hi = self.sim.ctrl_range

    # ------------------------------------------------------------------ properties
    @property
    def task(self) -> str:
        return self._task.task_name

    @property
    def action_size(self) -> int:
        return int(self.sim.mj_model.nu)

    @property
    def observation_shape(self) -> tuple[int, int, int]:
        return (self.renderer.height, self.renderer.width, 3 * self.frame_stack)

    @property
    def control_timestep(self) -> float:
        return self.sim.control_timestep

    @property
    def action_spec(self) -> tuple[jax.Array, jax.Array]:
        """(low, high) bounds of an action, as dm_control's `action_spec()`."""
        return jnp.asarray(self._ctrl_lo), jnp.asarray(self._ctrl_hi)

    @property
    def num_colors(self) -> int:
        """Settings in the palette (0: dm_control's own colours only)."""
        return 0 if self.palette is None else int(self.palette.shape[0])

    # ------------------------------------------------------------------ pure API
    def reset(self, key: jax.Array, color_set: jax.Array | None = None) -> State:
        """A new episode from dm_control's initial-state distribution (and, with a palette, a colour
        setting drawn uniformly from `color_set` = (start, count) rows, default all of them)."""
        return self._first_state(*self.initial_physics(key), self._draw_color(key, color_set))

    def initial_physics(self, key: jax.Array) -> tuple[mjx.Data, dict, jax.Array]:
        """`reset`'s draw without its first frame: (physics data, task state, the episode's key).
        The physics of `reset(key).data` and `reset(key).info["task"]` are these (the first frame
        only writes task state into derived quantities); the reset-distribution parity test
        samples this, which skips tracing and compiling the render."""
        key, k_init = jax.random.split(key)
        qpos, qvel, task_state, settle = self._task.initialize(k_init)
        task_state = {**self._task.default_task_state(), **task_state}
        data = self.sim.make_data(qpos, qvel)
        if settle:
            data = self.sim.sync(self.sim.physics_steps(data, settle)).replace(time=jnp.zeros(()))
        return data, task_state, key

    def reset_to(self, qpos: jax.Array, qvel: jax.Array, *, key: jax.Array | None = None,
                 color_set: jax.Array | None = None, **task_state: jax.Array) -> State:
        """An episode starting from a given physics state (e.g. one taken from dm_control).

        Task state that dm_control keeps in its model (reacher: `target_pos`) is passed
        as keywords; see `task_state_keys`. With a palette, the colour setting is drawn from `key`
        as in `reset`.
        """
        data, full_task_state = self._data_and_task_state(qpos, qvel, None, task_state)
        key = jax.random.PRNGKey(0) if key is None else key
        return self._first_state(data, full_task_state, key, self._draw_color(key, color_set))

    def data_from_state(self, qpos: jax.Array, qvel: jax.Array, ctrl: jax.Array | None = None,
                        act: jax.Array | None = None, **task_state: jax.Array) -> mjx.Data:
        """Physics data at (qpos, qvel[, ctrl][, act]) with every derived quantity computed, as
        dm_control's physics holds it after a step; `act` is the actuators' activation state
        (quadruped's filtered actuators); task state as in `reset_to`."""
        return self._data_and_task_state(qpos, qvel, ctrl, task_state, act)[0]

    def _data_and_task_state(self, qpos, qvel, ctrl, task_state, act=None):
        defaults = self._task.default_task_state()
        unknown = set(task_state) - set(defaults)
        if unknown:
            raise ValueError(f"unknown task state {sorted(unknown)} for {self.task}; "
                             f"expected a subset of {sorted(defaults)}")
        qpos, qvel = jnp.asarray(qpos), jnp.asarray(qvel)
        nq, nv = self.sim.mj_model.nq, self.sim.mj_model.nv
        if qpos.shape != (nq,) or qvel.shape != (nv,):
            raise ValueError(f"{self.task} expects qpos ({nq},) and qvel ({nv},), "
                             f"got {qpos.shape} and {qvel.shape}")
        task_state = {**defaults, **{k: jnp.asarray(v, jnp.float32) for k, v in task_state.items()}}
        data = self.sim.make_data(qpos, qvel)
        if ctrl is not None:
            data = data.replace(ctrl=jnp.asarray(ctrl, data.ctrl.dtype).reshape(data.ctrl.shape))
        if act is not None:
            data = data.replace(act=jnp.asarray(act, data.act.dtype).reshape(data.act.shape))
        return self._task.apply_task_state(data, task_state), task_state

    @property
    def task_state_keys(self) -> tuple[str, ...]:
        return tuple(self._task.default_task_state())

    @property
    def task_state_source(self) -> dict[str, tuple[str, str]]:
        """Where dm_control keeps each task-state entry: (model field, element name)."""
        return dict(self._task.task_state_source)

    def step(self, state: State, action: jax.Array) -> State:
        """One agent step: `action_repeat` control steps with the (clipped) action held.

        A NaN action is refused where the action is a concrete value; inside `jit`/`vmap` it
        cannot raise and makes the physics NaN (the training loop checks the physics for NaN
        at every evaluation point and stops, naming the seed).
        """
        concrete = _concrete(action)
        if concrete is not None and not np.all(np.isfinite(concrete)):
            raise ValueError(f"{self.task}: the action holds NaN or inf: {concrete.tolist()}")
        action = jnp.asarray(action)
        if action.shape != (self.action_size,):
            raise ValueError(f"{self.task} expects an action of shape ({self.action_size},), got "
                             f"{action.shape}; use jax.vmap(env.step) for batches")
        action = jnp.clip(action, self._ctrl_lo, self._ctrl_hi).astype(state.data.ctrl.dtype)
        task_state = state.info["task"]

        def control_step(data, _):
            data = self._task.apply_task_state(self.sim.control_step(data, action), task_state)
            reward, terms = self._task.reward(data)
            return data, (reward, terms)

        data, (rewards, terms) = jax.lax.scan(control_step, state.data, length=self.action_repeat)
        reward = jnp.sum(rewards)
        frame = self.renderer.rgb(data, self.setting_of(state))
        obs = jnp.concatenate([state.obs[..., 3:], frame], axis=-1)
        steps = state.info["step"] + 1
        metrics = {name: jnp.mean(value) for name, value in terms.items()}
        metrics["episode_return"] = state.metrics["episode_return"] + reward
        metrics["episode_length"] = state.metrics["episode_length"] + 1
        return state.replace(
            data=data, obs=obs, reward=reward,
            done=self._task.terminated(data),
            truncated=steps >= self.max_agent_steps,
            info={**state.info, "step": steps}, metrics=metrics)

    def reward(self, data: mjx.Data) -> jax.Array:
        """The task reward of a post-step physics state (`data.ctrl` = the applied action).

        Equals dm_control's `task.get_reward(physics)` for the same state.
        """
        return self._task.reward(data)[0]

    def render(self, data: mjx.Data, color: jax.Array | int | None = None) -> jax.Array:
        """The task camera's image of `data`: uint8 (H, W, 3), in the palette's setting `color`
        (a row index) where given, else in dm_control's own colours."""
        if color is not None and self.palette is None:
            raise ValueError(f"{self.task}: this env has no colour palette (make it with colors=...)")
        return self.renderer.rgb(data, None if color is None else self.palette[color])

    def setting_of(self, state: State) -> jax.Array | None:
        """The (4, 3) colour setting `state`'s episode renders with, or None without a palette."""
        return None if self.palette is None else self.palette[state.info["color"]]

    def render_segmentation(self, data: mjx.Data) -> jax.Array:
        """Geom id per pixel, -1 for background/sky: int32 (H, W)."""
        return self.renderer.segmentation(data)

    # ------------------------------------------------------------------ internals
    def _draw_color(self, key: jax.Array, color_set: jax.Array | None):
        """(row, color_set) of the episode's colour setting, drawn from the reset key; None without a palette."""
        if self.palette is None:
            if color_set is not None:
                raise ValueError(f"{self.task}: color_set needs an env with a colour palette (colors=...)")
            return None
        color_set = jnp.asarray([0, self.num_colors] if color_set is None else color_set, jnp.int32)
        row = color_set[0] + jax.random.randint(jax.random.fold_in(key, _COLOR_STREAM), (), 0, color_set[1])
        return row.astype(jnp.int32), color_set

    def _first_state(self, data: mjx.Data, task_state: dict, key: jax.Array, color=None) -> State:
        data = self._task.apply_task_state(data, task_state)
        frame = self.renderer.rgb(data, None if color is None else self.palette[color[0]])
        zero = jnp.zeros(())
        metrics = {name: zero for name in self._task.reward_terms}
        metrics.update(episode_return=zero, episode_length=jnp.zeros((), jnp.int32))
        return State(
            data=data, obs=jnp.tile(frame, (1, 1, self.frame_stack)), reward=zero,
            done=jnp.array(False), truncated=jnp.array(False),
            info={"rng": key, "step": jnp.zeros((), jnp.int32), "task": task_state,
                  **({} if color is None else {"color": color[0], "color_set": color[1]})},
            metrics=metrics)


def _concrete(x) -> np.ndarray | None:
    """`x` as a NumPy array, or None inside a trace (where values cannot be inspected)."""
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def make(task: str, **overrides: Any) -> Env:
    """The env for `task` (a name in `TASKS`, e.g. 'walker_walk'); keywords override `Env` defaults
    (`colors='hard'`: DMC-GB's colour shifts, one setting per episode)."""
    if task not in REGISTRY:
        raise ValueError(f"unknown task {task!r}; valid tasks: {', '.join(TASKS)}")
    return Env(REGISTRY[task](), **overrides)
