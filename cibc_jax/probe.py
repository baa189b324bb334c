"""`python -m cibc_jax.probe RUN_DIR`: how much an encoder's features follow style, and how much content.

CIBC's thesis is that pixel encoders in RL lean on style (texture, colour) rather than content (the
agent's shape and pose), and that CIBC lowers the lean. This probe measures it on the features the
agent's heads read (`policy_features`), from a checkpoint of any agent, on a CPU or a GPU:

- states: `--states` physics states (default 512) along the run's own deterministic policy in
  default colours, over `--episodes` episodes per seed (the run's task and image settings);
- style changes: the states of a quarter of the episodes rendered again, from the same physics,
  under 8 DMC-GB settings of `--colors` (hard or easy), and 32 of them under all `--settings`
  (default 32; the style regression needs more settings than the 12 colour numbers it predicts):
  only the pixels change;
- content changes: pairs of different states in default colours.

Figures, per seed and as mean ± 95% interval over seeds (Student t), for the trained encoder and a
freshly initialised one of the same agent on the same states (the untrained baseline):

- style sensitivity: the mean squared feature distance between a state and itself in another
  setting over that between two different states (0: the features ignore style; 1: a colour change
  moves them as far as a new state does);
- content R² (default / shifted): ridge regression from features to the standardised physics state
  as it shows (the bodies' world positions, which a hinge's full turns leave as they are, and
  qvel), fitted on the states of some episodes in default colours, R² on the other episodes'
  states in default colours and in the shifted settings;
- style R²: ridge regression from features to the setting's colours (floor, body, sky RGB),
  fitted on some settings' renders, R² on held-out settings (4 folds over the settings).

A linear probe sees only what is linearly decodable; the R² figures are out of sample, against the
training targets' mean (a model no better than that mean scores 0 or below). Writes
`RUN_DIR/probe_<frames>.json` (or under `--out DIR`) and prints one short table.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import numpy as np

from cibc_jax import _startup  # noqa: F401  (sets MUJOCO_GL before mujoco loads)

from cibc_jax.probe_stats import METRICS, SHIFT_SETTINGS, STYLE_FOLDS, STYLE_STATES, figures, summary

LABELS = {"style_sensitivity": "style sensitivity", "content_r2_default": "content R² (default colours)",
          "content_r2_shifted": "content R² (shifted colours)", "style_r2": "style R² (held-out settings)"}


@dataclasses.dataclass(frozen=True)
class ProbeSettings:
    states: int = 512
    episodes: int = 8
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


# ------------------------------------------------------------------------------------ the programs

RENDER_BLOCK = 32    # states per render call (the default probe's counts are multiples of it)
FEATURE_CHUNK = 256  # observations per feature call


def probe_env_kwargs(cfg, settings: "ProbeSettings") -> dict:
    """The probe's env: the run's evaluation env, in default colours and the settings' colour set."""
    return {**cfg.env_kwargs(training=False), "colors": ("default", settings.colors)}


def prober_for(cfg, agent, settings: "ProbeSettings") -> "Prober":
    """The `Prober` of this run and settings, built once per process (programs.py): a training run's
    probe, its resume and the command on the same run share its compiled programs."""
    from cibc_jax import programs
    key = (agent, cfg.task, tuple(sorted(probe_env_kwargs(cfg, settings).items())), cfg.frame_stack, cfg.seed_loop,
           settings)
    return programs.cached("prober", key, lambda: Prober(cfg, agent, settings))


class Prober:
    """A run's probe, its programs built once (`measure` may be called at every evaluation): roll
    out the policies in default colours, render chosen states again in each setting, read features."""

    def __init__(self, cfg, agent, settings: ProbeSettings = ProbeSettings()):
        import jax
        import jax.numpy as jnp

        from cibc_jax import envs, seeds

        self.cfg, self.agent, self.settings = cfg, agent, settings
        env = envs.make(cfg.task, **probe_env_kwargs(cfg, settings))
        start, count = env.color_ranges[settings.colors]
        rng = np.random.default_rng(settings.seed)
        self.rows = [int(env.color_ranges["default"][0])] + sorted(
            int(start + r) for r in rng.choice(count, settings.settings, replace=False))
        self.colours = np.asarray(env.palette)[self.rows[1:]].reshape(settings.settings, -1)
        self.env, self.per_episode = env, settings.states // settings.episodes
        greedy = seeds.act_seeds(cfg.seed_loop, agent, deterministic=True)
        default_set = jnp.asarray(env.color_ranges["default"], jnp.int32)

        def physics(state):   # what re-renders a state, and its bodies' world positions (the targets)
            xpos = state.data.xpos[..., 1:, :]   # (S, E, bodies but the world, 3)
            return state.data.qpos, state.data.qvel, state.info["task"], xpos.reshape(xpos.shape[:-2] + (-1,))

        @jax.jit
        def rollout(policies, keys):   # keys (S, E) -> qpos (S, E, T + 1, nq), qvel, task state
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
        self._features = jax.jit(agent.policy_features)

    def _stacks(self, tree, s: int, e: np.ndarray, t: np.ndarray):
        """Each chosen state's stack of physics (times t - k + 1 .. t, clamped at the episode's start)."""
        k = self.cfg.frame_stack
        times = np.maximum(t[:, None] - np.arange(k - 1, -1, -1)[None], 0)   # (N, k)
        return {name: np.asarray(leaf)[s][e[:, None], times] for name, leaf in tree.items()}

    def states(self, policies) -> list[dict]:
        """Per seed: the chosen states' physics stacks, the content targets (the bodies' world positions
        and qvel) and episodes."""
        import jax

        st = self.settings
        seeds_count = jax.tree.leaves(policies)[0].shape[0]
        keys = jax.vmap(lambda s: jax.random.split(jax.random.fold_in(jax.random.PRNGKey(st.seed + 7919), s),
                                                   st.episodes))(np.arange(seeds_count))
        qpos, qvel, task, xpos = jax.device_get(self._rollout(policies, keys))
        out, steps = [], qpos.shape[2]
        for s in range(seeds_count):
            rng = np.random.default_rng([st.seed, s])
            t = np.concatenate([np.sort(rng.choice(steps, self.per_episode, replace=False)) for _ in range(st.episodes)])
            e = np.repeat(np.arange(st.episodes), self.per_episode)
            stack = self._stacks({"qpos": qpos, "qvel": qvel, **{f"task/{n}": v for n, v in task.items()}}, s, e, t)
            where = np.asarray(xpos)[s][e, t]
            held = np.isin(e, np.arange(st.episodes)[-max(1, st.episodes // 4):])   # the last quarter's episodes
            styled = np.sort(rng.choice(int(held.sum()), min(STYLE_STATES, int(held.sum())), replace=False))
            out.append({"stack": stack, "episode": e, "held": held, "styled": styled,
                        "physics": np.concatenate([where, stack["qvel"][:, -1]], axis=-1)})
        return out

    def _renders(self, stack: dict, rows) -> np.ndarray:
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

    def observations(self, state: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """uint8 observations (..., H, W, 3k): every state in default colours (N); the held-out states
        (`state["held"]`) in the first SHIFT_SETTINGS settings (K', M); `state["styled"]` of them in
        every setting (K, M')."""
        stack = state["stack"]
        default = self._renders(stack, self.rows[:1])[0]
        held = {n: v[state["held"]] for n, v in stack.items()}
        shifted = self._renders(held, self.rows[1:1 + SHIFT_SETTINGS])
        styled = self._renders({n: v[state["styled"]] for n, v in held.items()}, self.rows[1:])
        return default, shifted, styled

    def features(self, policy, obs: np.ndarray, chunk: int = FEATURE_CHUNK) -> np.ndarray:
        """float (..., D) features of uint8 observations (..., H, W, C), in chunks of `chunk` (the last
        one padded: one program for every count)."""
        flat = obs.reshape((-1,) + obs.shape[-3:])
        n, pad = len(flat), -len(flat) % chunk
        if pad:
            flat = np.concatenate([flat, np.zeros((pad,) + flat.shape[1:], flat.dtype)])
        parts = [np.asarray(self._features(policy, flat[i:i + chunk])) for i in range(0, len(flat), chunk)]
        return np.concatenate(parts)[:n].reshape(obs.shape[:-3] + (-1,)).astype(np.float64)

    def measure(self, policies, untrained=None) -> dict:
        """{"trained": [figures per seed], "untrained": [...] where `untrained` policies are given}."""
        import jax

        out = {"trained": []} if untrained is None else {"trained": [], "untrained": []}
        for s, state in enumerate(self.states(policies)):
            observed = self.observations(state)
            for kind, stacked in (("trained", policies), ("untrained", untrained)):
                if stacked is None:
                    continue
                policy = jax.tree.map(lambda x: x[s], stacked)
                out[kind].append(figures(*[self.features(policy, o) for o in observed], state["physics"],
                                         self.colours, state["held"], np.random.default_rng([self.settings.seed, s, 1])))
        return out


def untrained_policies(cfg, agent, env, seeds_count: int):
    """Freshly initialised policies of `agent`, one per seed (the probe's baseline)."""
    import jax

    from cibc_jax import loop, seeds
    keys = jax.random.split(jax.random.PRNGKey(cfg.seed + 104729), seeds_count)
    # One program, not op by op (on a CPU, op by op compiles each op apart: ~25 s for the tiny agent).
    init = jax.jit(lambda k: seeds.init_seeds(agent, k, env.observation_shape, env.action_size))
    return loop.policies(agent, init(keys), seeds_count)


class TrainingProbe:
    """`--probe-every FRAMES` inside training: at the first evaluation point at or after each multiple
    of FRAMES (frame 0 and the end included), the probe of the policies the evaluation freezes
    there, as a row {"kind": "probe", ...} with each figure per seed. It reads the carry and nothing
    else: no key, no state of the run changes (the rows are the same without it)."""

    def __init__(self, cfg, agent, schedule, done_iterations=()):
        self.cfg, self.agent, self.schedule = cfg, agent, schedule
        self.done = set(done_iterations)
        self.settings = ProbeSettings(cfg.probe_states, max(2, min(8, cfg.probe_states // 2)), cfg.probe_settings,
                                      cfg.probe_colors, cfg.seed)
        self.prober = None
        every = cfg.probe_every
        points = schedule.eval_iterations
        frames = [schedule.frames(i) for i in points]
        self.due = {points[0], points[-1]} | {points[j] for j in range(len(points))
                                               if j and frames[j] // every > frames[j - 1] // every}

    def rows_at(self, iteration: int, carry) -> list[dict]:
        """[the probe's row] where `iteration` is due and not yet probed, else []."""
        from cibc_jax import loop
        if iteration not in self.due or iteration in self.done:
            return []
        if self.prober is None:
            self.prober = prober_for(self.cfg, self.agent, self.settings)
        started = time.perf_counter()
        measured = self.prober.measure(loop.policies(self.agent, carry.agents, self.cfg.seeds))["trained"]
        self.done.add(iteration)
        row = {"kind": "probe", "iteration": int(iteration), "frames": int(self.schedule.frames(iteration)),
               "logged_at": int(iteration), "seconds": time.perf_counter() - started}
        for name in METRICS:
            row[name] = [None if not np.isfinite(m[name]) else float(m[name]) for m in measured]
        return [row]


# ------------------------------------------------------------------------------------ the command

def probe_run(run_path: str, frames: int | None = None, settings: ProbeSettings = ProbeSettings(),
              out: str | None = None, say=print) -> dict:
    """Probe the run's checkpoint at `frames` (default: the newest intact one) and write
    probe_<frames>.json; returns its record."""
    import jax
    import jax.numpy as jnp

    from cibc_jax import diskfull, envs, loop
    from cibc_jax import run_dir as rd
    from cibc_jax.agent import make_agent
    from cibc_jax.evaluate import restore_agents
    from cibc_jax.schedule import make_schedule

    run = rd.RunDir(run_path)
    for line in run.recover_when_idle():   # what a kill left (a save, an --overwrite), as a start would
        say(f"note: {line}")
    if not os.path.isfile(run.file(rd.CONFIG)):
        raise rd.RunDirError(f"{run_path} has no config.json; is it a run directory?")
    cfg = run.read_config()
    schedule = make_schedule(cfg)
    agent = make_agent(cfg)
    if not hasattr(agent, "policy_features"):
        raise TypeError(f"{type(agent).__name__} has no policy_features(policy, obs): nothing to probe")
    env = envs.make(cfg.task, **cfg.env_kwargs(training=False))
    agents, iteration = restore_agents(run, cfg, agent, env, frames, say)
    started = time.perf_counter()
    prober = prober_for(cfg, agent, settings)
    per_seed = prober.measure(loop.policies(agent, jax.tree.map(jnp.asarray, agents), cfg.seeds),
                              untrained_policies(cfg, agent, env, cfg.seeds))
    at = int(schedule.frames(iteration))
    record = {"run": run.path, "task": cfg.task, "agent": cfg.agent_name,
              "cibc": None if cfg.cibc is None else {"style": cfg.cibc.style, "content": cfg.cibc.content},
              "frames": at, "iteration": int(iteration), **dataclasses.asdict(settings),
              "per_seed": per_seed, "summary": {k: summary(v) for k, v in per_seed.items()},
              "seconds": time.perf_counter() - started}
    target = out or run.path
    with diskfull.writing("the probe's record", target):
        os.makedirs(target, exist_ok=True)
        path = os.path.join(target, f"probe_{at}.json")
        with open(path, "w") as f:
            json.dump(record, f, indent=1)
    record["written"] = path
    return record


def table(record: dict) -> str:
    """The record's summary as a few aligned lines."""
    kinds = list(record["summary"])
    head = (f"probe of {record['task']} ({record['agent']}{' + CIBC' if record['cibc'] else ''}) at "
            f"{record['frames']} frames: {len(record['per_seed'][kinds[0]])} seed(s), {record['states']} states, "
            f"{record['settings']} {record['colors']} settings; mean ± 95% CI over seeds")
    lines = [head, f"{'':32s}" + "".join(f"{k:>20s}" for k in kinds)]
    for name in METRICS:
        cells = []
        for k in kinds:
            m = record["summary"][k][name]
            cells.append(f"{m['mean']:8.3f} ± {m['ci95']:<8.3f}" if m["n"] > 1 else f"{m['mean']:8.3f} (1 seed)  ")
        lines.append(f"{LABELS[name]:32s}" + "".join(f"{c:>20s}" for c in cells))
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    from cibc_jax.cli import OneLineParser
    from cibc_jax.envs.colors import NAMES

    d = ProbeSettings()
    p = OneLineParser(prog="python -m cibc_jax.probe", description=__doc__.splitlines()[0],
                      formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("run", metavar="RUN_DIR", help="a run directory (holds config.json and checkpoints/)")
    p.add_argument("--checkpoint", type=int, default=None, metavar="FRAMES",
                   help="probe the checkpoint taken at these frames per seed (default: the newest intact one)")
    p.add_argument("--states", type=int, default=d.states, help="physics states per seed")
    p.add_argument("--episodes", type=int, default=d.episodes, help="episodes per seed the states are drawn from")
    p.add_argument("--settings", type=int, default=d.settings, help="DMC-GB colour settings each state is rendered in")
    p.add_argument("--colors", choices=NAMES, default=d.colors, help="the DMC-GB set the settings come from")
    p.add_argument("--seed", type=int, default=d.seed, help="seed of the episodes, the states and the settings")
    p.add_argument("--out", default=None, metavar="DIR", help="write probe_<frames>.json here (default: the run)")
    return p


def main(argv=None) -> int:
    from cibc_jax import diskfull, xla_flags
    from cibc_jax import run_dir as rd
    from cibc_jax.config import ConfigError

    xla_flags.apply_gpu_defaults()
    args = build_parser().parse_args(argv)
    try:
        settings = ProbeSettings(args.states, args.episodes, args.settings, args.colors, args.seed)
        record = probe_run(args.run, args.checkpoint, settings, args.out, say=lambda m: print(m, file=sys.stderr))
    except (ConfigError, rd.RunDirError, rd.CheckpointError, diskfull.WriteError, TypeError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(table(record))
    print(f"wrote {record['written']} ({record['seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
