"""quadruped's one-step dynamics against dm_control on many contact states, and MuJoCo's own spread.

    MUJOCO_GL=osmesa python experiments/quadruped_parity.py [--task quadruped_run] [--states 160]
        [--seeds 1000 1001 1002 1003] [--budgets 6/12 8/16 100/50] [--x64] [--out FILE.json]

States come from dm_control rollouts with uniform random actions (task seeds `--seeds`, not the
parity test's), one every `--every` agent steps while something touches. For each state one control step is
taken by:
  * dm_control itself, at the model's own solver settings (Newton, 100 iterations, 50 line-search
    iterations, tolerance 1e-8): the reference;
  * MuJoCo's C engine at each `--budgets` iterations/line-search iterations (its own spread: how far
    the reference moves when only the solver's budget changes);
  * MJX (float32, or float64 with `--x64`) at each budget.
Prints, per budget, the largest |dqpos| and the states behind it (contacts, their kinds, actuator
activations), and writes every number to JSON.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

os.environ.setdefault("MUJOCO_GL", "osmesa")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="quadruped_run")
    p.add_argument("--states", type=int, default=160)
    p.add_argument("--seeds", nargs="+", type=int, default=[1000, 1001, 1002, 1003])
    p.add_argument("--every", type=int, default=10, help="agent steps between states taken (whole episodes)")
    p.add_argument("--landings", action="store_true",
                   help="instead, the first 3 contact states after each reset (the body's first touch-downs)")
    p.add_argument("--budgets", nargs="+", default=["6/12", "8/16", "100/50"])
    p.add_argument("--x64", action="store_true", help="MJX in float64 (jax_enable_x64)")
    p.add_argument("--out", default="bench_results/quadruped_parity.json")
    return p.parse_args(argv)


def landing_states(task: str, seeds, n: int):
    """(qpos, qvel, act, action, ncon) of the first 3 contact states after each of many resets."""
    import numpy as np
    from dm_control import suite
    domain, name = task.split("_", 1)
    out, per_seed = [], -(-n // len(seeds))
    for seed in seeds:
        env = suite.load(domain, name, task_kwargs={"random": seed})
        spec, rng, found = env.action_spec(), np.random.default_rng(seed), 0
        while found < per_seed:
            env.reset()
            taken = 0
            for _ in range(200):
                env.step(rng.uniform(spec.minimum, spec.maximum))
                p = env.physics
                if p.data.ncon > 0:
                    out.append((p.data.qpos.copy(), p.data.qvel.copy(), p.data.act.copy(),
                                rng.uniform(spec.minimum, spec.maximum), int(p.data.ncon)))
                    found, taken = found + 1, taken + 1
                    if taken == 3 or found >= per_seed:
                        break
    return out[:n]


def contact_states(task: str, seeds, n: int, every: int = 10):
    """(qpos, qvel, act, action, ncon) of contact states from random rollouts of dm_control, one
    every `every` agent steps while something touches, spread over whole episodes."""
    import numpy as np
    from dm_control import suite
    domain, name = task.split("_", 1)
    out = []
    per_seed = -(-n // len(seeds))
    for seed in seeds:
        env = suite.load(domain, name, task_kwargs={"random": seed})
        spec, rng, found = env.action_spec(), np.random.default_rng(seed), 0
        env.reset()
        for t in range(20000):
            if found >= per_seed:
                break
            ts = env.step(rng.uniform(spec.minimum, spec.maximum))
            if ts.last():
                env.reset()
            p = env.physics
            if p.data.ncon > 0 and t % every == 0:
                out.append((p.data.qpos.copy(), p.data.qvel.copy(), p.data.act.copy(),
                            rng.uniform(spec.minimum, spec.maximum), int(p.data.ncon)))
                found += 1
    return out[:n]


def c_step(model, states, n_sub: int, iterations: int | None = None, ls: int | None = None):
    """qpos after one control step of MuJoCo's C engine from each state (its solver budget changed if given)."""
    import mujoco
    import numpy as np
    m = mujoco.MjModel.from_xml_string("<mujoco/>") if model is None else model
    if iterations is not None:
        m.opt.iterations, m.opt.ls_iterations = iterations, ls
    d = mujoco.MjData(m)
    nexts = []
    for qpos, qvel, act, action, _ in states:
        mujoco.mj_resetData(m, d)
        d.qpos[:], d.qvel[:], d.act[:] = qpos, qvel, act
        mujoco.mj_forward(m, d)
        d.ctrl[:] = action
        for _ in range(n_sub):
            mujoco.mj_step(m, d)
        nexts.append(d.qpos.copy())
    return np.asarray(nexts)


def main(argv=None) -> int:
    args = parse_args(argv)
    import jax
    if args.x64:
        jax.config.update("jax_enable_x64", True)
    import copy

    import jax.numpy as jnp
    import mujoco
    import numpy as np
    from dm_control import suite

    from cibc_jax import envs

    domain, name = args.task.split("_", 1)
    physics = suite.load(domain, name, task_kwargs={"random": 0}).physics
    reference_model = physics.model.ptr                      # dm_control's own model and solver settings
    n_sub = int(round(suite.load(domain, name).control_timestep() / reference_model.opt.timestep))
    states = (landing_states(args.task, args.seeds, args.states) if args.landings
              else contact_states(args.task, args.seeds, args.states, args.every))
    print(f"{len(states)} contact states of {args.task} (seeds {args.seeds}); reference: C at "
          f"{reference_model.opt.iterations}/{reference_model.opt.ls_iterations}, tolerance "
          f"{reference_model.opt.tolerance:g}, solver {int(reference_model.opt.solver)}, cone "
          f"{int(reference_model.opt.cone)}", flush=True)
    ref = c_step(copy.copy(reference_model), states, n_sub)
    ncon = np.asarray([s[4] for s in states])
    record = dict(task=args.task, seeds=args.seeds, states=len(states), x64=args.x64, contacts=ncon.tolist(), rows=[])
    dtype = np.float64 if args.x64 else np.float32
    for budget in args.budgets:
        it, ls = (int(x) for x in budget.split("/"))
        c_err = np.abs(c_step(copy.copy(reference_model), states, n_sub, it, ls) - ref).max(1)
        env = envs.make(args.task, height=32, width=32, iterations=it, ls_iterations=ls)

        @jax.jit
        @jax.vmap
        def step(qpos, qvel, act, action):
            return env.sim.control_step(env.data_from_state(qpos, qvel, act=act), action).qpos

        got = []
        for lo in range(0, len(states), 8):
            part = states[lo:lo + 8]
            pad = 8 - len(part)
            part = part + [part[0]] * pad
            cols = [jnp.asarray(np.stack([s[i] for s in part]), dtype) for i in range(4)]
            got.append(np.asarray(step(*cols))[:8 - pad])
        mjx_err = np.abs(np.concatenate(got) - ref).max(1)
        worst = np.argsort(-mjx_err)[:5]
        row = dict(budget=budget, c_max=float(c_err.max()), mjx_max=float(mjx_err.max()),
                   c_err=c_err.tolist(), mjx_err=mjx_err.tolist(), worst=worst.tolist(),
                   mjx_over_1e4=int((mjx_err > 1e-4).sum()), c_over_1e4=int((c_err > 1e-4).sum()))
        record["rows"].append(row)
        print(f"budget {budget:7s}: C max |dqpos| {c_err.max():.2e} ({row['c_over_1e4']} states > 1e-4); "
              f"MJX ({'f64' if args.x64 else 'f32'}) max {mjx_err.max():.2e} ({row['mjx_over_1e4']} > 1e-4); "
              f"worst states {worst.tolist()} with contacts {ncon[worst].tolist()}, C there "
              f"{[f'{c_err[i]:.1e}' for i in worst]}", flush=True)
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(record, f, indent=1)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
