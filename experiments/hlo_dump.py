"""The compiled update's HLO text on this machine's device, for fixtures and op counts.

    python experiments/hlo_dump.py [--out DIR] [--batch 512] [--dtype bfloat16] [--variants baseline full]

Compiles one schedule cycle of each variant's `update_many` (as `bench_update.py` times it; inputs
are shapes only, nothing is allocated or run) and writes, per variant, `DIR/hlo_VARIANT.txt.gz`
(the optimised module's text), and `DIR/hlo_dump.json`: XLA's cost analysis (FLOPs, bytes), the
compile time and the count of each custom-call target (on a GPU the convolutions are cuDNN
custom-calls, not `convolution` ops).
"""
from __future__ import annotations

import argparse
import collections
import gzip
import json
import os
import re
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))
import bench_update  # noqa: E402
import timing  # noqa: E402

_TARGET = re.compile(r'custom_call_target="([^"]+)"')


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="bench_results/hlo")
    p.add_argument("--batch", type=int, default=512)
    p.add_argument("--dtype", default="bfloat16", choices=["float32", "bfloat16"])
    p.add_argument("--variants", nargs="+", default=["baseline", "full"], choices=list(bench_update.VARIANTS))
    p.add_argument("--layout", default="auto", choices=["auto", "plain", "pad", "s2d"])
    p.add_argument("--hidden-dim", type=int, default=1024)
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    import jax

    from cibc_jax import agent

    os.makedirs(args.out, exist_ok=True)
    obs_shape, actions = (84, 84, 9), 6
    report = dict(device=timing.device_label(), jax=jax.__version__, batch=args.batch, dtype=args.dtype,
                  layout=args.layout, variants={})
    for variant in args.variants:
        run, state, cycle = bench_update.cycle_setup(agent, variant, args.dtype, args.hidden_dim, obs_shape,
                                                     actions, args.layout)
        batches = jax.eval_shape(lambda: bench_update.random_batches(jax.random.PRNGKey(0), cycle, args.batch,
                                                                     obs_shape, actions))
        keys = jax.eval_shape(lambda: jax.random.split(jax.random.PRNGKey(3), cycle))
        start = time.perf_counter()
        compiled = jax.jit(run, donate_argnums=0).lower(state, batches, keys).compile()
        seconds = time.perf_counter() - start
        text = compiled.as_text()
        with gzip.open(os.path.join(args.out, f"hlo_{variant}.txt.gz"), "wt") as f:
            f.write(text)
        cost = compiled.cost_analysis()
        cost = cost[0] if isinstance(cost, (list, tuple)) else cost
        report["variants"][variant] = dict(
            compile_s=round(seconds, 1), updates_per_cycle=cycle,
            flops=float(cost.get("flops", -1)), bytes_accessed=float(cost.get("bytes accessed", -1)),
            custom_calls=dict(collections.Counter(_TARGET.findall(text))),
            convolution_ops=len(re.findall(r"\bconvolution\(", text)))
        print(variant, json.dumps(report["variants"][variant]), flush=True)
        with open(os.path.join(args.out, "hlo_dump.json"), "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    sys.exit(main())
