"""XLA's cost analysis and size of the compiled training chunk (one iteration's program), no GPU needed.

    python experiments/chunk_cost.py [--task cartpole_balance] [--size 32] [--eval-colors hard] [--json OUT]

Builds the run's chunk (`loop.make_chunk`) as `runner.train` does, for a small walker-protocol-shaped
config (CPU-sized by default: 32 px, batch 32, 2 envs, 2 evaluation episodes), compiles it and
prints XLA's FLOPs and bytes accessed of one iteration (the loop body; XLA counts a while loop's
body once), the compiled text's size and its fusion count. Compare a run with and without
`--eval-colors` (or two commits, with PYTHONPATH at the other's tree) at the same flags.
"""
from __future__ import annotations

import argparse
import json
import re
import sys
import time


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="cartpole_balance")
    p.add_argument("--size", type=int, default=32)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--num-envs", type=int, default=2)
    p.add_argument("--eval-episodes", type=int, default=2)
    p.add_argument("--hidden-dim", type=int, default=64)
    p.add_argument("--eval-colors", action="append", default=[])
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    import jax
    import jax.numpy as jnp

    from cibc_jax import envs
    from cibc_jax.run import extend, driver as runner
    from cibc_jax.run import prepare
    from cibc_jax.program import loop
    from cibc_jax.agent import make_agent
    from cibc_jax.config import SACConfig, TrainConfig

    fields = dict(task=args.task, frames=4096, seeds=1, num_envs=args.num_envs, init_steps=64,
                  batch_size=args.batch, replay_capacity=2000, eval_every=1024, eval_episodes=args.eval_episodes,
                  height=args.size, width=args.size, agent=SACConfig(hidden_dim=args.hidden_dim))
    if args.eval_colors:   # older trees have no such field: leave it out unless asked for
        fields["eval_colors"] = tuple(args.eval_colors)
    cfg = TrainConfig(**fields)
    agent = make_agent(cfg)
    env = envs.make(cfg.task, **cfg.env_kwargs())
    layout = prepare.layout_of(cfg, prepare.make_schedule(cfg), env)
    shapes = extend.carry_shapes(agent, env, layout, cfg.replay_size, cfg.seed)
    chunk = loop.make_chunk(agent, env, layout)
    started = time.perf_counter()
    compiled = jax.jit(chunk).lower(shapes, jnp.int32(1), jnp.bool_(True)).compile()
    seconds = time.perf_counter() - started
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    text = compiled.as_text()
    out = dict(task=cfg.task, size=cfg.height, num_envs=cfg.num_envs, eval_episodes=cfg.eval_episodes,
               eval_colors=list(args.eval_colors), envs_per_seed=layout.envs_per_seed, cohorts=layout.cohorts,
               gflops=cost.get("flops", 0) / 1e9, gbytes=cost.get("bytes accessed", 0) / 1e9,
               text_kb=len(text) / 1e3, fusions=len(re.findall(r"= \S+ fusion\(", text)), compile_s=seconds)
    print(json.dumps(out))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
