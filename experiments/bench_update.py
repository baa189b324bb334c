"""Agent update cost: ms per update, amortised over the CIBC schedule.

    python experiments/bench_update.py [--batch 256 512] [--variants baseline style content full]
                                       [--dtypes float32 bfloat16] [--cycles 2]

One timed call is a jitted `lax.scan` over `transfer_every` (T_s = 100) updates on
random 84x84x9 uint8 batches (walker's 6-dim actions), so the style/content/adversarial
steps that run once per cycle are included at their real rate. Warmed up first; the
median over `--repeats` calls is reported. Writes JSON (default bench_results/bench_update.json).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

VARIANTS = {"baseline": dict(style=False, content=False), "style": dict(style=True, content=False),
            "content": dict(style=False, content=True), "full": dict(style=True, content=True)}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", nargs="+", type=int, default=[256, 512])
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"], choices=["float32", "bfloat16"])
    p.add_argument("--size", type=int, default=84)
    p.add_argument("--frame-stack", type=int, default=3)
    p.add_argument("--action-size", type=int, default=6)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--hidden-dim", type=int, default=1024)
    p.add_argument("--out", default="bench_results/bench_update.json")
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    import jax
    import jax.numpy as jnp
    import numpy as np

    from cibc_jax import agent

    device = jax.devices()[0]
    print(f"device: {device.platform} {device.device_kind}; jax {jax.__version__}", flush=True)
    obs_shape = (args.size, args.size, 3 * args.frame_stack)
    rows = []

    def save():
        os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(dict(device=f"{device.platform} {device.device_kind}", jax=jax.__version__,
                           obs_shape=obs_shape, rows=rows, date=time.strftime("%Y-%m-%d")), f, indent=1)

    for b in args.batch:
        k = jax.random.split(jax.random.PRNGKey(0), 4)
        batch = dict(obs=jax.random.randint(k[0], (b,) + obs_shape, 0, 256).astype(jnp.uint8),
                     next_obs=jax.random.randint(k[1], (b,) + obs_shape, 0, 256).astype(jnp.uint8),
                     action=jax.random.uniform(k[2], (b, args.action_size), minval=-1, maxval=1),
                     reward=jax.random.uniform(k[3], (b,)), terminal=jnp.zeros((b,)))
        for dtype in args.dtypes:
            for variant in args.variants:
                config = agent.AgentConfig(hidden_dim=args.hidden_dim, compute_dtype=dtype, **VARIANTS[variant])
                state = agent.init(jax.random.PRNGKey(1), obs_shape, args.action_size, config)
                cycle = config.transfer_every

                @jax.jit
                def run(s, key):
                    def body(s, k):
                        s, m = agent.update(s, batch, k)
                        return s, m["critic_loss"]
                    return jax.lax.scan(body, s, jax.random.split(key, cycle))

                t0 = time.perf_counter()
                state, losses = jax.block_until_ready(run(state, jax.random.PRNGKey(2)))
                compile_s = time.perf_counter() - t0
                times = []
                for r in range(args.repeats):
                    t0 = time.perf_counter()
                    state, losses = jax.block_until_ready(run(state, jax.random.PRNGKey(3 + r)))
                    times.append(time.perf_counter() - t0)
                ms = 1e3 * float(np.median(times)) / cycle
                rows.append(dict(batch=b, dtype=dtype, variant=variant, ms_per_update=ms,
                                 compile_plus_first_s=compile_s, updates_per_cycle=cycle,
                                 finite=bool(np.isfinite(np.asarray(losses)).all())))
                print(f"B={b:4d} {dtype:9s} {variant:9s} {ms:8.3f} ms/update (compile {compile_s:.0f}s)", flush=True)
                save()
    print(f"wrote {args.out}")


if __name__ == "__main__":
    sys.exit(main())
