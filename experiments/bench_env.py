"""Env throughput: agent steps/s, physics only and physics+render, over batch sizes.

    python experiments/bench_env.py [--tasks walker_walk cheetah_run] [--envs 1 16 256 1024]
                                    [--steps 20] [--iterations N] [--command-buffer]

Each timing is one jitted `lax.scan` over `--steps` agent steps of `vmap`-ed envs
(warmed up first, median of `--repeats` runs), so no host round trips are timed.
"physics" runs the env's action-repeated control steps without rendering; "render"
is the full `Env.step` (physics, 84x84 render, frame stack). Prints a table and
writes JSON (default bench_results/bench_env.json).
"""
from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
import timing  # noqa: E402


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=["walker_walk", "cheetah_run"])
    p.add_argument("--envs", nargs="+", type=int, default=[1, 16, 256, 1024])
    p.add_argument("--steps", type=int, default=20, help="agent steps per timed scan")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--size", type=int, default=84, help="image height and width")
    p.add_argument("--iterations", type=int, default=None, help="MJX solver iterations (task default)")
    p.add_argument("--ls-iterations", type=int, default=None)
    p.add_argument("--modes", nargs="+", default=["physics", "render"], choices=["physics", "render"])
    p.add_argument("--command-buffer", action="store_true",
                   help="XLA_FLAGS --xla_gpu_enable_command_buffer incl. WHILE/CONDITIONAL")
    p.add_argument("--out", default="bench_results/bench_env.json")
    return p.parse_args(argv)


def rollout_function(env, mode: str, n: int, steps: int):
    """`rollout(states, key) -> states`: `steps` agent steps of `n` envs under random actions, with
    rendering (`mode='render'`, the full `Env.step`) or physics alone. The states are an argument."""
    import jax

    def physics_step(state, action):
        def control(data, _):
            return env.sim.control_step(data, action), None
        data, _ = jax.lax.scan(control, state.data, length=env.action_repeat)
        return state.replace(data=data)

    step = jax.vmap(physics_step if mode == "physics" else env.step)

    def rollout(s, key):
        def body(carry, k):
            a = jax.random.uniform(k, (n, env.action_size), minval=-1, maxval=1)
            return step(carry, a), None
        s, _ = jax.lax.scan(body, s, jax.random.split(key, steps))
        return s
    return rollout


def main(argv=None):
    args = parse_args(argv)
    if args.command_buffer:  # must be set before jax initialises its backend
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_gpu_enable_command_buffer="
                                   "FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL").strip()
    import jax

    from cibc_jax import envs

    print(f"device: {timing.device_label()}; jax {jax.__version__}", flush=True)
    rows = []

    def save():
        timing.save(args.out, dict(xla_flags=os.environ.get("XLA_FLAGS", ""), size=args.size, steps=args.steps,
                                   rows=rows))

    for task in args.tasks:
        env = envs.make(task, height=args.size, width=args.size, iterations=args.iterations,
                        ls_iterations=args.ls_iterations)

        for n in args.envs:
            states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), n))
            for mode in args.modes:
                rollout = jax.jit(rollout_function(env, mode, n, args.steps))
                t, compile_s, _ = timing.time_call(lambda s: rollout(s, jax.random.PRNGKey(1)), states,
                                                   repeats=args.repeats, donate=True)
                agent_sps = n * args.steps / t
                row = dict(task=task, num_envs=n, mode=mode, agent_steps_per_s=agent_sps,
                           control_steps_per_s=agent_sps * env.action_repeat,
                           ms_per_control_step=1e3 * t / (args.steps * env.action_repeat),
                           compile_plus_first_s=compile_s, action_repeat=env.action_repeat,
                           iterations=int(env.sim.mj_model.opt.iterations),
                           ls_iterations=int(env.sim.mj_model.opt.ls_iterations))
                rows.append(row)
                print(f"{task:14s} N={n:5d} {mode:8s} {agent_sps:12.0f} agent steps/s "
                      f"{row['control_steps_per_s']:12.0f} control steps/s "
                      f"{row['ms_per_control_step']:8.2f} ms/control step (compile {compile_s:.0f}s)", flush=True)
                save()  # after every row: a run cut short keeps what it measured
    print(f"wrote {args.out}")


if __name__ == "__main__":
    sys.exit(main())
