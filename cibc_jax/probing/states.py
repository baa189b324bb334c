"""The probe's states: physics along a run's deterministic policies, the content targets each state
shows, the states of several sources pooled, and their renders in default and shifted colours.

A state is what re-renders it: the physics (qpos, qvel, task state) of its frame stack's times.
Its content targets (`content_targets`) are what the camera can show of it: every drawn geom's and
site's position relative to the camera (`envs.render.visible_objects`: targets drawn as geoms or
sites, reacher's and finger turn's, included; a tracking camera's own travel is not visible, so it
drops out), the camera's height (under a tracking camera, what the floor shows of the body's), each
hinge as (cos, sin), each free or ball joint's orientation as its rotation matrix (continuous, where
a sign-fixed quaternion jumps), and qvel. Columns constant over the pooled states or an affine
function of another are dropped (`probe_stats.clean_columns`).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from cibc_jax.envs.render import visible_objects
from cibc_jax.probing.stats import SHIFT_SETTINGS, STYLE_FOLDS, STYLE_STATES, clean_columns

RENDER_BLOCK = 32    # states per render call (the default probe's counts are multiples of it)
FREE, BALL, SLIDE, HINGE = 0, 1, 2, 3   # mujoco's mjtJoint


@dataclasses.dataclass(frozen=True)
class ProbeSettings:
    states: int = 512     # per run (over its seeds)
    episodes: int = 8     # per seed
    settings: int = 32
    colors: str = "hard"
    seed: int = 0

    def __post_init__(self):
        from cibc_jax.config import ConfigError
        from cibc_jax.envs.colors import NAMES
        if self.colors not in NAMES:
            raise ConfigError(f"probe colors must be one of {', '.join(NAMES)}, got {self.colors!r}")
        if self.episodes < 2:
            raise ConfigError(f"the probe needs at least 2 episodes (some fit, some test), got {self.episodes}")
        if self.states < 2 * self.episodes:
            raise ConfigError(f"the probe needs at least 2 states per episode: --states >= {2 * self.episodes}")
        if self.settings < STYLE_FOLDS:
            raise ConfigError(f"the probe needs at least {STYLE_FOLDS} colour settings, got {self.settings}")
        if self.settings > 100:
            raise ConfigError(f"DMC-GB's sets have 100 settings; --settings {self.settings} is more")


def rotation_matrices(q: np.ndarray) -> np.ndarray:
    """(N, 9) rotation matrices of unit quaternions (N, 4) (w, x, y, z): q and -q give the same."""
    q = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), 1e-12)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                     2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                     2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1)


def content_targets(qpos: np.ndarray, qvel: np.ndarray, positions: np.ndarray, camera_height: np.ndarray,
                    joint_types, joint_qposadr) -> np.ndarray:
    """(N, P) targets of N states: the drawn objects' positions relative to the camera (`positions`
    (N, K, 3)), the camera's height (N,), each joint's orientation (hinge: cos, sin; free and ball:
    the rotation matrix; a slide moves only positions, which the positions hold), and qvel."""
    n = len(qpos)
    columns = [np.asarray(positions, float).reshape(n, -1), np.asarray(camera_height, float).reshape(n, 1)]
    for kind, at in zip(np.asarray(joint_types), np.asarray(joint_qposadr)):
        if kind == HINGE:
            columns += [np.cos(qpos[:, at:at + 1]), np.sin(qpos[:, at:at + 1])]
        elif kind == FREE:
            columns.append(rotation_matrices(qpos[:, at + 3:at + 7]))
        elif kind == BALL:
            columns.append(rotation_matrices(qpos[:, at:at + 4]))
    columns.append(np.asarray(qvel, float))
    return np.concatenate([np.asarray(c, float) for c in columns], axis=1)


class Prober:
    """A run's probe programs, built once (`prober_for`): roll out its deterministic policies in
    default colours, render chosen states in any palette row."""

    def __init__(self, cfg, agent, settings: ProbeSettings = ProbeSettings()):
        import jax
        import jax.numpy as jnp

        from cibc_jax import envs
        from cibc_jax.program import seeds

        self.cfg, self.agent, self.settings = cfg, agent, settings
        env = envs.make(cfg.task, **probe_env_kwargs(cfg, settings))
        start, count = env.color_ranges[settings.colors]
        rng = np.random.default_rng(settings.seed)
        self.rows = [int(env.color_ranges["default"][0])] + sorted(
            int(start + r) for r in rng.choice(count, settings.settings, replace=False))
        self.colours = np.asarray(env.palette)[self.rows[1:]].reshape(settings.settings, -1)
        model = env.sim.mj_model
        self.joints = (np.asarray(model.jnt_type), np.asarray(model.jnt_qposadr))
        self.env = env
        greedy = seeds.act_seeds(cfg.seed_loop, agent, deterministic=True)
        default_set = jnp.asarray(env.color_ranges["default"], jnp.int32)
        geoms, sites = visible_objects(model)
        geoms, sites, camera = jnp.asarray(geoms, jnp.int32), jnp.asarray(sites, jnp.int32), env.renderer.camera_id

        def physics(state):   # what re-renders a state, and what the camera shows of it (positions relative to it)
            d = state.data
            origin = d.cam_xpos[..., camera, :]
            shown = jnp.concatenate([d.geom_xpos[..., geoms, :], d.site_xpos[..., sites, :]], axis=-2)
            return d.qpos, d.qvel, state.info["task"], (shown - origin[..., None, :], origin[..., 2])

        @jax.jit
        def rollout(policies, keys):   # keys (S, E) -> qpos (S, E, T + 1, nq), qvel, task state, xipos
            start_state = jax.vmap(jax.vmap(lambda k: env.reset(k, default_set)))(keys)
            unused = jax.random.split(jax.random.PRNGKey(0), keys.shape[0])

            def body(state, _):
                state = jax.vmap(jax.vmap(env.step))(state, greedy(policies, state.obs, unused))
                return state, physics(state)
            _, steps = jax.lax.scan(body, start_state, None, length=env.max_agent_steps)
            return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]).swapaxes(0, 1).swapaxes(1, 2),
                                physics(start_state), steps)

        @jax.jit
        def render(qpos, qvel, task, row):   # (M, k, ...) physics of each state's stack -> uint8 (M, H, W, 3k)
            def frame(q, v, t):
                return env.render(env.data_from_state(q, v, **t), color=row)
            m, k = qpos.shape[:2]
            flat = jax.vmap(frame)(qpos.reshape((m * k,) + qpos.shape[2:]), qvel.reshape((m * k,) + qvel.shape[2:]),
                                   jax.tree.map(lambda x: x.reshape((m * k,) + x.shape[2:]), task))
            frames = flat.reshape((m, k) + flat.shape[1:])
            return jnp.concatenate([frames[:, j] for j in range(k)], axis=-1)

        self._rollout, self._render = rollout, render

    def states(self, policies, source: int = 0) -> list[dict]:
        """Per seed of `policies` (stacked by seed): `states` / seeds states of `episodes` episodes,
        each with its physics stack, raw content targets, episode (numbered apart per source and
        seed) and whether its episode is held out (the last quarter of the seed's episodes)."""
        import jax

        st = self.settings
        n_seeds = jax.tree.leaves(policies)[0].shape[0]
        per_episode = max(2, st.states // (n_seeds * st.episodes))
        keys = jax.vmap(lambda s: jax.random.split(jax.random.fold_in(jax.random.PRNGKey(st.seed + 7919), s),
                                                   st.episodes))(np.arange(n_seeds) + 1000 * source)
        qpos, qvel, task, (positions, height) = jax.device_get(self._rollout(policies, keys))
        out, steps, k = [], qpos.shape[2], self.cfg.frame_stack
        if per_episode > steps:
            from cibc_jax.config import ConfigError
            raise ConfigError(f"--states {st.states} over {n_seeds} seed(s) x {st.episodes} episodes asks {per_episode} "
                              f"states of each episode, which has {steps}; lower --states or raise --episodes")
        for s in range(n_seeds):
            rng = np.random.default_rng([st.seed, source, s])
            t = np.concatenate([np.sort(rng.choice(steps, per_episode, replace=False)) for _ in range(st.episodes)])
            e = np.repeat(np.arange(st.episodes), per_episode)
            times = np.maximum(t[:, None] - np.arange(k - 1, -1, -1)[None], 0)   # each state's stack
            tree = {"qpos": qpos, "qvel": qvel, **{f"task/{n}": v for n, v in task.items()}}
            stack = {name: np.asarray(leaf)[s][e[:, None], times] for name, leaf in tree.items()}
            targets = content_targets(stack["qpos"][:, -1], stack["qvel"][:, -1], np.asarray(positions)[s][e, t],
                                      np.asarray(height)[s][e, t], *self.joints)
            held = e >= st.episodes - max(1, st.episodes // 4)
            out.append({"stack": stack, "targets": targets, "held": held,
                        "episode": e + st.episodes * (s + 1000 * source)})
        return out

    def render(self, stack: dict, rows) -> np.ndarray:
        """uint8 (len(rows), M, H, W, 3k): the states of `stack` in each palette row, rendered in blocks
        of RENDER_BLOCK states (the last one padded), so that one program serves every count."""
        m = len(stack["qpos"])
        pad = -m % RENDER_BLOCK
        padded = {n: np.concatenate([v, np.repeat(v[:1], pad, axis=0)]) if pad else v for n, v in stack.items()}
        task = {n[len("task/"):]: v for n, v in padded.items() if n.startswith("task/")}

        def one(row):
            blocks = [np.asarray(self._render(padded["qpos"][i:i + RENDER_BLOCK], padded["qvel"][i:i + RENDER_BLOCK],
                                              {n: v[i:i + RENDER_BLOCK] for n, v in task.items()}, np.int32(row)))
                      for i in range(0, m + pad, RENDER_BLOCK)]
            return np.concatenate(blocks)[:m]
        return np.stack([one(row) for row in rows])

    def observations(self, pooled: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """uint8 observations (..., H, W, 3k) of pooled states: every state in default colours (N); the
        held-out states in the first SHIFT_SETTINGS settings (K', M); `pooled["styled"]` of them in
        every setting (K, M')."""
        stack = pooled["stack"]
        default = self.render(stack, self.rows[:1])[0]
        held = {n: v[pooled["held"]] for n, v in stack.items()}
        shifted = self.render(held, self.rows[1:1 + SHIFT_SETTINGS])
        styled = self.render({n: v[pooled["styled"]] for n, v in held.items()}, self.rows[1:])
        return default, shifted, styled


def pool(parts: list[dict], seed: int = 0) -> dict:
    """The states of several sources (runs and seeds) as one set: their stacks, episodes and held-out
    masks concatenated, the targets without constant or repeated columns, and STYLE_STATES of the
    held-out states for the style regression."""
    stack = {name: np.concatenate([p["stack"][name] for p in parts]) for name in parts[0]["stack"]}
    targets = np.concatenate([p["targets"] for p in parts])
    held = np.concatenate([p["held"] for p in parts])
    keep = clean_columns(targets)
    rng = np.random.default_rng([seed, 17])
    styled = np.sort(rng.choice(int(held.sum()), min(STYLE_STATES, int(held.sum())), replace=False))
    return {"stack": stack, "targets": targets[:, keep], "held": held, "styled": styled,
            "episode": np.concatenate([p["episode"] for p in parts]), "target_columns": int(keep.sum())}


def probe_env_kwargs(cfg, settings: ProbeSettings) -> dict:
    """The probe's env: the run's evaluation env, in default colours and the settings' colour set."""
    return {**cfg.env_kwargs(training=False), "colors": ("default", settings.colors)}


def prober_for(cfg, agent, settings: ProbeSettings) -> Prober:
    """The `Prober` of this run and settings, built once per process (programs.py): a training run's
    probe, its resume and the command on the same run share its compiled programs."""
    from cibc_jax.program import programs
    key = (agent, cfg.task, tuple(sorted(probe_env_kwargs(cfg, settings).items())), cfg.frame_stack, cfg.seed_loop,
           settings)
    return programs.cached("prober", key, lambda: Prober(cfg, agent, settings))
