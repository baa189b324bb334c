"""How many kernels one seed-batched update is, by seed loop and conv form, from the compiled program.

    python experiments/seed_program_size.py [--seeds 5] [--batch 32] [--size 84]

XLA's compiled text of one CIBC update of `--seeds` seeds (`seeds.update_seeds`), counted: fusions,
convolutions and while loops, and XLA's FLOPs. Under `map` the program holds one seed's update run
once per seed (launches = seeds x its fusions); under `vmap` it holds all seeds at once. Needs no
GPU (the counts are the CPU backend's fusions, a proxy for a GPU's kernels).
"""
from __future__ import annotations

import argparse
import re
import sys


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--size", type=int, default=84)
    p.add_argument("--forms", nargs="+", default=["map/xla", "vmap/seedwise", "vmap/xla"])
    args = p.parse_args(argv)
    import jax
    import jax.numpy as jnp

    from cibc_jax import agent
    from cibc_jax.program import seeds

    s, b, obs_shape, a = args.seeds, args.batch, (args.size, args.size, 9), 6
    batches = dict(obs=jnp.zeros((s, b) + obs_shape, jnp.uint8), next_obs=jnp.zeros((s, b) + obs_shape, jnp.uint8),
                   action=jnp.zeros((s, b, a)), reward=jnp.zeros((s, b)), terminal=jnp.zeros((s, b)))
    keys = jax.random.split(jax.random.PRNGKey(2), s)
    for form in args.forms:
        loop, conv = form.split("/")
        cibc = agent.CIBC(agent.SAC(agent.SACConfig(conv_impl=conv, compute_dtype="bfloat16")), agent.CIBCConfig())
        states = jax.eval_shape(lambda: seeds.init_seeds(cibc, jax.random.split(jax.random.PRNGKey(1), s), obs_shape, a))
        compiled = jax.jit(seeds.update_seeds(loop, cibc)).lower(states, batches, keys).compile()
        text = compiled.as_text()
        cost = compiled.cost_analysis()
        cost = cost[0] if isinstance(cost, (list, tuple)) else cost
        fusions = len(re.findall(r"= \S+ fusion\(", text))
        convs = len(re.findall(r"convolution\(", text))
        per_update = fusions * (s if loop == "map" else 1)
        print(f"{form:14s} S={s} B={b}: {fusions} fusions, {convs} convolutions, {text.count(' while(')} while loops "
              f"in the program; ~{per_update} fusion launches per {s}-seed update; "
              f"{cost.get('flops', 0) / 1e9:.1f} GFLOP", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
