"""XLA's cost analysis of one agent update in each conv layout, and its convs' channel counts; no GPU needed.

    python experiments/update_cost.py [--agents sac drqv2 curl] [--cibc off full] [--layouts plain pad s2d]
                                      [--batch 8] [--dtype bfloat16] [--json OUT]

For each agent (its walker_walk reference config, `defaults.defaults_for`), with and without CIBC,
and each `conv_layout`, compiles one `update` (an abstract batch of the agent's shape; nothing runs)
on this machine's backend and prints XLA's FLOPs and bytes accessed of it, the number of
convolutions and reductions, and the convolutions whose channel or batch dimension is off a multiple of 8
(`tensor_cores.off_multiple`; their shapes with --list). XLA counts both branches of the
update's conds (the CIBC steps that run every T_s updates), so a CIBC row is an upper bound of the
amortised cost; compare rows, not absolute figures. FLOPs scale with --batch.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import re
import sys


def update_cost(agent_name: str, cibc: bool, layout: str, batch: int, dtype: str) -> dict:
    """FLOPs, bytes and convs of one compiled update of `agent_name`'s walker_walk config."""
    import jax
    import jax.numpy as jnp

    from cibc_jax.agent import make_agent
    from cibc_jax.config.defaults import defaults_for
    from cibc_jax.networks.tensor_cores import conv_channels, off_multiple

    cfg = defaults_for(agent_name, "walker_walk", cibc=cibc)
    cfg = dataclasses.replace(cfg, batch_size=batch,
                              agent=dataclasses.replace(cfg.agent, compute_dtype=dtype, conv_layout=layout))
    agent = make_agent(cfg)
    obs_shape = (cfg.height, cfg.width, 3 * cfg.frame_stack)
    action_size = 6   # walker's actuators
    state = jax.eval_shape(lambda k: agent.init(k, obs_shape, action_size), jax.random.PRNGKey(0))
    spec = {"obs": ((batch,) + obs_shape, jnp.uint8), "next_obs": ((batch,) + obs_shape, jnp.uint8),
            "action": ((batch, action_size), jnp.float32), "reward": ((batch,), jnp.float32),
            "terminal": ((batch,), jnp.float32), "discount": ((batch,), jnp.float32),
            "agent_steps": ((), jnp.int32)}
    batch_shapes = {k: jax.ShapeDtypeStruct(*spec[k]) for k in agent.batch_spec.keys}
    compiled = jax.jit(agent.update).lower(state, batch_shapes, jax.ShapeDtypeStruct((2,), jnp.uint32)).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    text = compiled.as_text()
    convs = conv_channels(text)
    odd = off_multiple(convs)
    return dict(agent=agent_name, cibc=cibc, layout=layout, batch=batch, dtype=dtype, obs_shape=obs_shape,
                backend=jax.default_backend(), gflops=cost.get("flops", 0) / 1e9,
                gbytes=cost.get("bytes accessed", 0) / 1e9, convs=len(convs), off_multiple=len(odd),
                reductions=len(re.findall(r"(?<![\w-])reduce\(", text)),   # not all-reduce
                off_multiple_convs=[dict(x=c["x"], kernel=c["kernel"], y=c["y"]) for c in odd])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--agents", nargs="+", default=["sac", "drqv2", "curl"], choices=["sac", "drqv2", "curl"])
    p.add_argument("--cibc", nargs="+", default=["off", "full"], choices=["off", "full"])
    p.add_argument("--layouts", nargs="+", default=["plain", "pad", "s2d"], choices=["plain", "pad", "s2d"])
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--dtype", default="bfloat16", choices=["float32", "bfloat16"])
    p.add_argument("--list", action="store_true", help="print the shapes of the convs off a multiple of 8")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    rows = []
    for agent_name in args.agents:
        for cibc in args.cibc:
            base = None
            for layout in args.layouts:
                row = update_cost(agent_name, cibc == "full", layout, args.batch, args.dtype)
                base = base or row
                rows.append(row)
                print(f"{agent_name:6s} cibc={cibc:4s} {layout:5s} {row['gflops']:9.3f} GFLOP "
                      f"({row['gflops'] / base['gflops']:.3f}x {base['layout']}) {row['gbytes']:8.3f} GB "
                      f"{row['convs']:3d} convs, {row['off_multiple']:2d} off a multiple of 8, "
                      f"{row['reductions']} reductions", flush=True)
                if args.list:
                    for c in row["off_multiple_convs"]:
                        print(f"    x {c['x']} kernel {c['kernel']} -> {c['y']}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
