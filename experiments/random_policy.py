"""The return of uniformly random actions on a task: the floor a learning run must clear.

    python experiments/random_policy.py --task cartpole_balance [--size 32] [--action-repeat 8]
        [--episodes 30] [--json results/cpu/cartpole_balance/random.json]

Episodes are whole (1000 control steps); each action is drawn uniformly from the action spec
and held for the action repeat, as during the training loop's warm-up. Prints the mean and a
Student-t 95% interval over episodes.
"""
from __future__ import annotations

import argparse
import json
import os
import sys


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="cartpole_balance")
    p.add_argument("--size", type=int, default=32)
    p.add_argument("--action-repeat", type=int, default=0, help="0: the task's default")
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    import jax
    import numpy as np

    from cibc_jax.run import artefacts
    from cibc_jax import envs

    kwargs = dict(height=args.size, width=args.size)
    if args.action_repeat:
        kwargs["action_repeat"] = args.action_repeat
    env = envs.make(args.task, **kwargs)
    lo, hi = env.action_spec

    @jax.jit
    def rollout(key):
        keys = jax.random.split(key, args.episodes + 1)
        state = jax.vmap(env.reset)(keys[1:])

        def step(carry, k):
            state = carry
            action = jax.random.uniform(k, (args.episodes, env.action_size), minval=lo, maxval=hi)
            return jax.vmap(env.step)(state, action), None

        state, _ = jax.lax.scan(step, state, jax.random.split(keys[0], env.max_agent_steps))
        return state.metrics["episode_return"]

    returns = np.asarray(rollout(jax.random.PRNGKey(args.seed)), float)
    mean, half = artefacts.mean_and_ci(returns[None])
    summary = dict(task=args.task, size=args.size, action_repeat=env.action_repeat, episodes=args.episodes,
                   mean=float(mean[0]), ci95=float(half[0]), returns=returns.tolist())
    print(f"{args.task}: random policy return {summary['mean']:.1f} ± {summary['ci95']:.1f} "
          f"(95% CI, {args.episodes} episodes, action repeat {env.action_repeat})")
    if args.json:
        os.makedirs(os.path.dirname(args.json) or ".", exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(summary, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
