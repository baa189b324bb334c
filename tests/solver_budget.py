"""The smallest MJX solver budget that passes the one-step dynamics parity test, per task.

    MUJOCO_GL=osmesa python tests/solver_budget.py hopper_hop finger_turn_easy [--iterations 1 2 3 4] [--ls 8]

For each task and each `iterations` (line-search iterations = 2 x iterations, as the tasks'
defaults 4/8, or `--ls` for all), one control step from dm_control's recorded states, against dm_control's own
step (tests/envs/test_parity.py's reference data); prints max |dqpos| and whether it is <= 1e-4.
"""
import argparse
import os
import sys

os.environ.setdefault("MUJOCO_GL", "osmesa")
sys.path.insert(0, os.path.dirname(__file__))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from cibc_jax import envs  # noqa: E402
from test_parity import dm_dynamics, one_step_from_states  # noqa: E402


def error(task: str, iterations: int, ls_iterations: int) -> float:
    env, ref = envs.make(task, iterations=iterations, ls_iterations=ls_iterations), dm_dynamics(task)

    got = np.asarray(one_step_from_states(env, ref))
    return float(np.abs(got - ref["dyn_next"]).max())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("tasks", nargs="+")
    p.add_argument("--iterations", nargs="+", type=int, default=[1, 2, 3, 4])
    p.add_argument("--ls", type=int, default=None, help="line-search iterations for every budget (default 2 x iterations)")
    args = p.parse_args(argv)
    for task in args.tasks:
        for it in args.iterations:
            ls = args.ls or 2 * it
            err = error(task, it, ls)
            print(f"{task:22s} iterations {it:2d} / ls {ls:2d}: max |dqpos| {err:.2e} "
                  f"{'pass' if err <= 1e-4 else 'FAIL'}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
