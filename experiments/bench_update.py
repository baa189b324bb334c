"""Agent update cost: ms per update, amortised over the CIBC schedule.

    python experiments/bench_update.py [--batch 256 512] [--variants baseline style content full]
                                       [--dtypes float32 bfloat16] [--layouts auto plain pad s2d]

One timed call is the agent's `update_many` over `transfer_every` (T_s = 100) updates, each on its
own random 84x84x9 uint8 batch passed as an argument (walker's 6-dim actions), as the training loop runs them, so the
style/content/adversarial steps that run once per cycle are included at their real rate. Warmed up first; the
median over `--repeats` calls is reported. With an older checkout first on PYTHONPATH (one
without `update_many`) it times that code's `agent.update` the same way, for before/after figures.
`--layouts`: the encoders' and transfer nets' `conv_layout` (networks.tensor_cores; an older
checkout has none and runs its own convs). Writes JSON (default bench_results/bench_update.json).
"""
from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
import timing  # noqa: E402

# baseline: the SAC base alone (no CIBC); the others: CIBC on SAC with these branches.
VARIANTS = {"baseline": None, "style": dict(style=True, content=False),
            "content": dict(style=False, content=True), "full": dict(style=True, content=True)}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", nargs="+", type=int, default=[256, 512])
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"], choices=["float32", "bfloat16"])
    p.add_argument("--layouts", nargs="+", default=["auto"], choices=["auto", "plain", "pad", "s2d"])
    p.add_argument("--size", type=int, default=84)
    p.add_argument("--frame-stack", type=int, default=3)
    p.add_argument("--action-size", type=int, default=6)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--hidden-dim", type=int, default=1024)
    p.add_argument("--out", default="bench_results/bench_update.json")
    return p.parse_args(argv)


def random_batches(key, count: int, batch: int, obs_shape, action_size: int) -> dict:
    """`count` replay-like batches stacked on a leading axis (uint8 pixels, walker-like actions)."""
    import jax
    import jax.numpy as jnp

    k = jax.random.split(key, 4)
    shape = (count, batch)
    return dict(obs=jax.random.randint(k[0], shape + tuple(obs_shape), 0, 256, jnp.int32).astype(jnp.uint8),
                next_obs=jax.random.randint(k[1], shape + tuple(obs_shape), 0, 256, jnp.int32).astype(jnp.uint8),
                action=jax.random.uniform(k[2], shape + (action_size,), minval=-1, maxval=1),
                reward=jax.random.uniform(k[3], shape), terminal=jnp.zeros(shape))


def cycle_setup(agent_module, variant: str, dtype: str, hidden_dim: int, obs_shape, action_size: int,
                layout: str = "auto"):
    """(run, state, cycle): `run(state, batches, keys) -> (state, critic losses)` runs one schedule
    cycle (`cycle` = T_s updates) of `variant`; `state` is a fresh agent state.

    Everything `run` reads is an argument (nothing is captured as a constant of the compiled
    program). With this checkout it is the agent's `update_many` (as the training loop runs
    updates); with an older checkout (no `make_agent`), its `CIBC.update_many` or a scan of
    `agent.update`, for before/after figures."""
    import jax

    key = jax.random.PRNGKey(1)
    if hasattr(agent_module, "make_agent"):
        import dataclasses

        from cibc_jax.config import CIBCConfig, SACConfig
        fields = {f.name for f in dataclasses.fields(SACConfig)}
        layout_field = dict(conv_layout=layout) if "conv_layout" in fields else {}   # older trees have none
        base = agent_module.SAC(SACConfig(hidden_dim=hidden_dim, compute_dtype=dtype, **layout_field))
        agent = base if variant == "baseline" else agent_module.CIBC(base, CIBCConfig(**VARIANTS[variant]))
        cycle = CIBCConfig().transfer_every
        # One compiled init (eagerly its ~90 operations each compile on their own).
        init = jax.jit(agent.init, static_argnums=(1, 2))
        many, state = agent.update_many, init(key, tuple(obs_shape), int(action_size))
    else:
        config = agent_module.AgentConfig(hidden_dim=hidden_dim, compute_dtype=dtype,
                                          **({"style": False, "content": False} if variant == "baseline"
                                             else VARIANTS[variant]))
        state, cycle = agent_module.init(key, obs_shape, action_size, config), config.transfer_every
        cibc = getattr(agent_module, "CIBC", None)
        if cibc is not None and hasattr(cibc(config), "update_many"):
            many = cibc(config).update_many
        else:
            def many(state, batches, keys):
                return jax.lax.scan(lambda s, xs: agent_module.update(s, *xs), state, (batches, keys))

    def run(state, batches, keys):
        state, metrics = many(state, batches, keys)
        return state, metrics["critic_loss"]
    return run, state, cycle


def main(argv=None):
    args = parse_args(argv)
    import jax
    import numpy as np

    from cibc_jax import agent

    package = os.path.relpath(os.path.dirname(os.path.dirname(agent.__file__)))  # which checkout is timed
    print(f"device: {timing.device_label()}; jax {jax.__version__}; package {package}", flush=True)
    obs_shape = (args.size, args.size, 3 * args.frame_stack)
    rows = []
    for b in args.batch:
        for dtype in args.dtypes:
            for variant, layout in ((v, lay) for v in args.variants for lay in args.layouts):
                run, state, cycle = cycle_setup(agent, variant, dtype, args.hidden_dim, obs_shape, args.action_size,
                                                layout)
                # Every update of one schedule cycle, each on its own batch, as the loop runs them.
                batches = random_batches(jax.random.PRNGKey(0), cycle, b, obs_shape, args.action_size)
                keys = jax.random.split(jax.random.PRNGKey(3), cycle)
                run = jax.jit(run, donate_argnums=0)
                sec, compile_s, (state, losses) = timing.time_call(
                    lambda carry: run(carry[0], batches, keys), (state, None), repeats=args.repeats, donate=True)
                del batches
                ms = 1e3 * sec / cycle
                rows.append(dict(batch=b, dtype=dtype, variant=variant, layout=layout, ms_per_update=ms,
                                 compile_plus_first_s=compile_s, updates_per_cycle=cycle,
                                 finite=bool(np.isfinite(np.asarray(losses)).all())))
                print(f"B={b:4d} {dtype:9s} {variant:9s} {layout:5s} {ms:8.3f} ms/update (compile {compile_s:.0f}s)",
                      flush=True)
                timing.save(args.out, dict(obs_shape=obs_shape, package=package, rows=rows))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    sys.exit(main())
