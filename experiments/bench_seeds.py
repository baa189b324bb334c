"""Several seeds on one device: ms per lockstep update of all seeds, by seed loop and conv form,
and the replay sampler's cost.

    python experiments/bench_seeds.py [--seeds 5] [--batch 512] [--dtypes bfloat16]
        [--forms map/xla vmap/xla vmap/seedwise vmap/patches] [--layout auto] [--profile DIR]

`map` runs the single-seed program once per seed (`lax.map`); `vmap` batches the seeds,
which turns every `xla` conv into a grouped conv (one group per seed), `seedwise` convs stay
one plain conv per seed (`networks.conv`), and `patches` convs (patch extraction + matmul,
`SACConfig.conv_impl`) vmap into batched matmuls; `--layout` is every form's `conv_layout`
(networks.tensor_cores).
One timed call is a jitted `lax.scan` over `transfer_every` updates (the full schedule,
like bench_update.py); 1 seed with the same form is timed too, for the ratio S seeds / 1.
The sampler rows time drawing `batch` transitions per seed from buffers of `--capacity`
transitions (8 envs): the binary search in `replay.sample_indices` vs a masked
`jax.random.categorical`. Writes JSON (default bench_results/bench_seeds.json).
"""
from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
import timing  # noqa: E402


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--batch", type=int, default=512)
    p.add_argument("--dtypes", nargs="+", default=["bfloat16"], choices=["float32", "bfloat16"])
    p.add_argument("--forms", nargs="+", default=["map/xla", "vmap/xla", "vmap/seedwise", "vmap/patches"])
    p.add_argument("--seed-counts", nargs="+", type=int, default=None,
                   help="seed counts per form (default: 1 and --seeds)")
    p.add_argument("--profile", default=None,
                   help="also trace one timed call of each form and seed count into DIR/<form>_S<seeds>")
    p.add_argument("--layout", default="auto", choices=["auto", "plain", "pad", "s2d"])
    p.add_argument("--size", type=int, default=84)
    p.add_argument("--capacity", type=int, default=100_000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--hidden-dim", type=int, default=1024)
    p.add_argument("--no-sampler", action="store_true")
    p.add_argument("--out", default="bench_results/bench_seeds.json")
    return p.parse_args(argv)


def update_cycle(kind: str, agent, seeds_count: int, cycle: int):
    """`run(states, batches, key)`: `cycle` lockstep updates of every seed; batches are an argument
    (not a captured constant)."""
    import jax

    from cibc_jax.program import seeds
    step = seeds.update_seeds(kind, agent)

    def run(states, batches, key):
        def body(st, kk):
            st, m = step(st, batches, jax.random.split(kk, seeds_count))
            return st, m["critic_loss"]
        return jax.lax.scan(body, states, jax.random.split(key, cycle))
    return run


def main(argv=None):
    args = parse_args(argv)
    import jax
    import jax.numpy as jnp

    from cibc_jax import agent
    from cibc_jax.program import replay, seeds

    print(f"device: {timing.device_label()}; jax {jax.__version__}", flush=True)
    b, a = args.batch, 6
    obs_shape = (args.size, args.size, 9)
    rows = []

    def batches_for(s):
        k = jax.random.split(jax.random.PRNGKey(0), 4)
        return dict(obs=jax.random.randint(k[0], (s, b) + obs_shape, 0, 256).astype(jnp.uint8),
                    next_obs=jax.random.randint(k[1], (s, b) + obs_shape, 0, 256).astype(jnp.uint8),
                    action=jax.random.uniform(k[2], (s, b, a), minval=-1, maxval=1),
                    reward=jax.random.uniform(k[3], (s, b)), terminal=jnp.zeros((s, b)))

    for dtype in args.dtypes:
        for form in args.forms:
            loop, conv = form.split("/")
            cibc = agent.CIBC(agent.SAC(agent.SACConfig(hidden_dim=args.hidden_dim, compute_dtype=dtype,
                                                        conv_impl=conv, conv_layout=args.layout)),
                              agent.CIBCConfig())
            cycle = cibc.config.transfer_every
            for s in sorted(set(args.seed_counts or {1, args.seeds})):
                states = seeds.init_seeds(cibc, jax.random.split(jax.random.PRNGKey(1), s), obs_shape, a)
                batches = batches_for(s)
                run = jax.jit(update_cycle(loop, cibc, s, cycle))
                sec, first, _ = timing.time_call(run, states, batches, jax.random.PRNGKey(2), repeats=args.repeats)
                ms = 1e3 * sec / cycle
                rows.append(dict(kind="update", loop=loop, conv=conv, layout=args.layout, dtype=dtype, seeds=s, batch=b,
                                 ms_per_update_all_seeds=ms, ms_per_seed=ms / s, compile_plus_first_s=first))
                print(f"update {form:13s} {dtype:9s} S={s} B={b}: {ms:8.3f} ms for all seeds "
                      f"({ms / s:.3f} ms/seed; compile {first:.0f}s)", flush=True)
                if args.profile:
                    trace = os.path.join(args.profile, f"{form.replace('/', '_')}_S{s}")
                    with jax.profiler.trace(trace, create_perfetto_trace=True):
                        jax.block_until_ready(run(states, batches, jax.random.PRNGKey(3)))
                timing.save(args.out, dict(seeds=args.seeds, batch=b, rows=rows))
    if args.no_sampler:
        return
    n_envs, s = 8, args.seeds
    buf = replay.init(args.capacity, n_envs, (args.size, args.size, 3), a, 3, 500)
    frame = jnp.zeros((n_envs, args.size, args.size, 3), jnp.uint8)
    buf = replay.start_episodes(buf, frame)

    @jax.jit
    def fill(buf):  # 600 steps of 8 envs (episodes of 500), the rest of the capacity empty
        def body(bb, t):
            last = jnp.full((n_envs,), t % 500 == 499)
            return replay.insert(bb, jnp.zeros((n_envs, a)), jnp.ones((n_envs,)), frame, last & False, last,
                                 frame), None
        return jax.lax.scan(body, buf, jnp.arange(600))[0]

    buffers = jax.tree.map(lambda x: jnp.stack([x] * s), fill(buf))
    keys = jax.random.split(jax.random.PRNGKey(5), s)

    @jax.jit
    def binary(buffers, keys):
        return jax.vmap(lambda bb, kk: replay.sample(bb, kk, b))(buffers, keys)

    @jax.jit
    def categorical(buffers, keys):
        def one(bb, kk):
            logits = jnp.where(replay.valid_mask(bb).reshape(-1), 0.0, -jnp.inf)
            flat = jax.random.categorical(kk, logits, shape=(b,))
            return replay.gather(bb, *jnp.divmod(flat, bb.capacity_per_env))
        return jax.vmap(one)(buffers, keys)

    for name, fn in (("binary_search", binary), ("categorical", categorical)):
        sec, first, _ = timing.time_call(fn, buffers, keys, repeats=max(args.repeats, 10))
        rows.append(dict(kind="sample", sampler=name, seeds=s, batch=b, capacity=args.capacity,
                         ms_all_seeds=1e3 * sec, compile_plus_first_s=first))
        print(f"sample {name:13s} S={s} B={b} capacity {args.capacity}: {1e3 * sec:8.3f} ms", flush=True)
        timing.save(args.out, dict(seeds=args.seeds, batch=b, rows=rows))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    sys.exit(main())
