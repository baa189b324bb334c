"""The real training program, timed: compile apart from steady state, a per-iteration breakdown,
the in-loop evaluation's share, and XLA's cost analysis (which needs no GPU).

    python experiments/bench_train.py [--task walker_walk] [--configs 1x20 1x50 5x20] [--bf16]
        [--mode time cost] [--iterations 40] [--profile DIR]

A config `SxN[:loop[:conv[:layout]]]` is S seeds with N envs each (seed loop, encoder conv form and
`conv_layout` optional), everything else the paper's protocol (batch 512,
one update per agent step, 10 evaluation episodes every 10k frames). `time` compiles the
chunk (`cibc_jax.program.loop.make_chunk`) for walker at 84x84, runs past the 1000 random warm-up
steps, then times `--iterations` steady iterations; the breakdown times each stage alone as
a jitted scan at the same shapes: act, env step (training envs alone, and with the
evaluation envs), insert, sample, the updates. `cost` prints FLOPs and bytes accessed of
one update's parts (critic, critic + adversarial, actor, transfer nets) and their amortised
sum over the schedule. Writes JSON (default bench_results/bench_train.json).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))
import timing  # noqa: E402


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="walker_walk")
    p.add_argument("--configs", nargs="+", default=["1x20", "1x50"],
                   help="SEEDSxENVS[:map|vmap[:xla|patches]] per config; the first gets the stage breakdown")
    p.add_argument("--mode", nargs="+", default=["time", "cost"], choices=["time", "cost"])
    p.add_argument("--bf16", action="store_true")
    p.add_argument("--batch", type=int, default=512)
    p.add_argument("--size", type=int, default=84)
    p.add_argument("--hidden-dim", type=int, default=1024)
    p.add_argument("--iterations", type=int, default=40, help="steady iterations timed per config")
    p.add_argument("--seed-loop", default="map", choices=["map", "vmap"])
    p.add_argument("--replay-capacity", type=int, default=100_000)
    p.add_argument("--no-breakdown", action="store_true")
    p.add_argument("--profile", default=None, help="write a jax.profiler trace of the steady iterations here")
    p.add_argument("--out", default="bench_results/bench_train.json")
    return p.parse_args(argv)


def make_config(args, seeds: int, num_envs: int, seed_loop: str | None = None, conv: str = "xla",
                layout: str = "auto"):
    """Full CIBC on SAC at the benchmark's sizes."""
    from cibc_jax.config import CIBCConfig, SACConfig, TrainConfig
    agent = SACConfig(hidden_dim=args.hidden_dim, compute_dtype="bfloat16" if args.bf16 else "float32",
                      conv_impl=conv, conv_layout=layout)
    return TrainConfig(task=args.task, seeds=seeds, num_envs=num_envs, batch_size=args.batch, height=args.size,
                       width=args.size, replay_capacity=args.replay_capacity,
                       seed_loop=seed_loop or args.seed_loop, agent=agent, cibc=CIBCConfig())


def parse_spec(spec: str):
    """'SxN[:map|vmap[:xla|seedwise|patches[:auto|plain|pad|s2d]]]' -> (seeds, envs, seed loop or None, conv,
    layout)."""
    parts = spec.lower().split(":")
    seeds, envs_per_seed = (int(x) for x in parts[0].split("x"))
    return (seeds, envs_per_seed, (parts[1] if len(parts) > 1 else None), (parts[2] if len(parts) > 2 else "xla"),
            (parts[3] if len(parts) > 3 else "auto"))


def cost_rows(args) -> list[dict]:
    """FLOPs and bytes of one update's parts, from XLA's cost analysis on this machine."""
    import jax
    import jax.numpy as jnp

    from cibc_jax import envs
    from cibc_jax.agent import make_agent, sac

    cfg = make_config(args, 1, 1)
    env = envs.make(cfg.task, **cfg.env_kwargs())
    agent = make_agent(cfg)
    state = agent.init(jax.random.PRNGKey(0), env.observation_shape, env.action_size)
    b = args.batch
    k = jax.random.split(jax.random.PRNGKey(1), 4)
    batch = dict(obs=jax.random.randint(k[0], (b,) + env.observation_shape, 0, 256).astype(jnp.uint8),
                 next_obs=jax.random.randint(k[1], (b,) + env.observation_shape, 0, 256).astype(jnp.uint8),
                 action=jax.random.uniform(k[2], (b, env.action_size), minval=-1, maxval=1),
                 reward=jax.random.uniform(k[3], (b,)), terminal=jnp.zeros((b,)))
    key = jax.random.PRNGKey(2)
    images = batch["obs"].astype(jnp.float32) / 255
    base = agent.base
    m, losses = base.parts(env.action_size)
    # What the actor step reads: the critic step's conv features of obs (a value, as in the update).
    features = jax.eval_shape(losses.convs, state.base.critic["encoder"], batch["obs"])
    features = jnp.zeros(features.shape, features.dtype)

    parts = {
        "critic": lambda s, bb, kk: base.critic_step(s.base, bb, kk),
        "encoder adversarial step": lambda s, bb, kk: agent.adversarial_step(s, images, kk),
        "actor+temperature": lambda s, bb, kk: sac.actor_update(m, losses, s.base, s.base.critic, features, kk),
        "transfer nets": lambda s, bb, kk: agent.transfer_step(s, images, kk, kk),
    }
    rows = {}
    for name, fn in parts.items():
        rows[name] = timing.cost(fn, state, batch, key)
        print(f"cost {name:30s} {rows[name]['flops'] / 1e9:9.1f} GFLOP {rows[name]['bytes'] / 1e9:8.2f} GB", flush=True)
    a, c = cfg.agent, cfg.cibc
    amortised = {m: rows["critic"][m] + rows["encoder adversarial step"][m] / c.encoder_adv_every
                 + rows["actor+temperature"][m] / a.actor_update_every
                 + rows["transfer nets"][m] / c.transfer_every for m in ("flops", "bytes")}
    print(f"cost {'amortised update':30s} {amortised['flops'] / 1e9:9.1f} GFLOP {amortised['bytes'] / 1e9:8.2f} GB "
          "(target updates add elementwise work only)", flush=True)
    out = [dict(kind="cost", part=name, batch=b, dtype=a.compute_dtype, **v) for name, v in rows.items()]
    return out + [dict(kind="cost", part="amortised update", batch=b, dtype=a.compute_dtype, **amortised)]


def time_rows(args, spec: str, breakdown: bool) -> list[dict]:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from cibc_jax import envs
    from cibc_jax.program import loop
    from cibc_jax.run import driver as runner
    from cibc_jax.run import prepare
    from cibc_jax.agent import make_agent
    from cibc_jax.program.schedule import make_schedule

    seeds, num_envs, seed_loop, conv, conv_layout = parse_spec(spec)
    cfg = make_config(args, seeds, num_envs, seed_loop, conv, conv_layout)
    schedule = make_schedule(cfg)
    env = envs.make(cfg.task, **cfg.env_kwargs())
    agent = make_agent(cfg)
    layout = prepare.layout_of(cfg, schedule, env)
    name = f"{seeds}x{num_envs}:{cfg.seed_loop}:{conv}:{conv_layout}"
    print(f"[{name}] {seeds} seed(s) x {num_envs} envs, {layout.cohorts} eval cohort(s) x {cfg.eval_episodes} envs; "
          f"{float(schedule.updates_per_iteration):g} updates/iteration", flush=True)
    t0 = time.perf_counter()
    carry = jax.block_until_ready(loop.init_carry(agent, env, layout, cfg.replay_size, cfg.seed))
    init_s = time.perf_counter() - t0
    chunk = jax.jit(loop.make_chunk(agent, env, layout), donate_argnums=0)
    t0 = time.perf_counter()
    compiled = chunk.lower(carry, jnp.int32(1), jnp.bool_(True)).compile()
    compile_s = time.perf_counter() - t0
    warm = -(-cfg.init_steps // num_envs) + 2
    t0 = time.perf_counter()
    carry = jax.block_until_ready(compiled(carry, jnp.int32(warm), jnp.bool_(True)))
    warm_s = time.perf_counter() - t0
    n = args.iterations
    run = lambda c: compiled(c, jnp.int32(n), jnp.bool_(True))  # noqa: E731
    steady, _, carry = timing.time_call(run, carry, repeats=2, donate=True)
    if args.profile and breakdown:  # a separate segment: tracing slows what it watches
        jax.profiler.start_trace(os.path.join(args.profile, name.replace(":", "_")), create_perfetto_trace=True)
        carry = jax.block_until_ready(compiled(carry, jnp.int32(min(n, 10)), jnp.bool_(True)))
        jax.profiler.stop_trace()
    per_iteration = steady / n
    frames_per_iteration = schedule.frames_per_iteration
    total = schedule.total_iterations * per_iteration + env.max_agent_steps * per_iteration  # + the final drain
    row = dict(kind="time", config=name, seeds=seeds, num_envs=num_envs, seed_loop=cfg.seed_loop, conv=conv,
               cohorts=layout.cohorts,
               dtype=cfg.agent.compute_dtype, batch=cfg.batch_size, init_s=init_s, compile_s=compile_s,
               warmup_s=warm_s, ms_per_iteration=1e3 * per_iteration,
               ms_per_update=1e3 * per_iteration / float(schedule.updates_per_iteration),
               fps_per_seed=frames_per_iteration / per_iteration,
               projected_500k_minutes=total * 500_000 / cfg.frames / 60)
    print(f"[{name}] init {init_s:.0f}s compile {compile_s:.0f}s warm-up {warm_s:.1f}s; steady "
          f"{row['ms_per_iteration']:.1f} ms/iteration = {row['ms_per_update']:.2f} ms per update-equivalent, "
          f"{row['fps_per_seed']:.0f} frames/s per seed; 500k frames ~ {row['projected_500k_minutes']:.1f} min",
          flush=True)
    rows = [row]
    if not breakdown:
        return rows

    # ---- stage by stage, each a jitted scan of REPS calls at the chunk's shapes --------------------
    stages = stage_functions(agent, env, layout, cfg, carry)
    per_iteration_count = {"one update per seed": float(schedule.updates_per_iteration)}
    for stage, (fn, init, operands) in stages.items():
        sec, first, _ = timing.time_call(scanned(fn), init, *operands, repeats=3)
        ms = 1e3 * sec / REPS
        times = per_iteration_count.get(stage, 1)
        rows.append(dict(kind="stage", config=name, stage=stage, ms_per_call=ms, calls_per_iteration=times,
                         ms_per_iteration=ms * times, compile_plus_first_s=first))
        print(f"[{name}]   {stage:34s} {ms:8.2f} ms x {times:5.3g} = {ms * times:8.1f} ms/iteration", flush=True)
    del np
    return rows


REPS = 8  # calls per timed stage scan


def scanned(fn):
    """`fn(carry, *operands) -> carry` scanned REPS times, jitted: `(carry, *operands) -> carry`.
    Operands are arguments, not captured constants (the replay buffer alone is gigabytes)."""
    import jax
    return jax.jit(lambda c, *ops: jax.lax.scan(lambda cc, _: (fn(cc, *ops), None), c, length=REPS)[0])


def stage_functions(agent, env, layout, cfg, carry) -> dict:
    """Each stage of one iteration alone, at the chunk's shapes: name -> (fn(carry, *operands),
    initial carry, operands); time one with `scanned(fn)(initial, *operands)`."""
    import jax
    import jax.numpy as jnp

    from cibc_jax import envs
    from cibc_jax.program import loop, replay
    from cibc_jax.program import seeds as seeds_lib

    s, num_envs = layout.seeds, layout.num_envs
    obs = carry.env_state.obs.reshape((s, layout.envs_per_seed) + env.observation_shape)[:, :num_envs]
    keys = jax.random.split(jax.random.PRNGKey(3), s)
    act = seeds_lib.act_seeds(cfg.seed_loop, agent)
    update_seeds = seeds_lib.update_seeds(cfg.seed_loop, agent)
    batched_train = envs.VmapAutoReset(env, s * num_envs)
    batched_all = envs.VmapAutoReset(env, s * layout.envs_per_seed)
    train_state = jax.tree.map(lambda x: x.reshape((s, layout.envs_per_seed) + x.shape[1:])[:, :num_envs].reshape(
        (s * num_envs,) + x.shape[1:]), carry.env_state)

    def consume(x):  # a float that depends on every output, so nothing is optimised away
        return sum(jnp.sum(leaf.astype(jnp.float32)) for leaf in jax.tree.leaves(x))

    zeros_actions = lambda n: jnp.zeros((n, env.action_size))  # noqa: E731
    batch = jax.vmap(lambda b, q: loop.sample_batch(agent, b, q, cfg.batch_size))(carry.buffers, keys)
    return {
        # Inputs depend on the running sum, so XLA cannot hoist the work out of the scan.
        "act (policy, training envs)": (lambda acc, pol, o, k: acc + consume(act(
            pol, o + (acc > 1e30).astype(o.dtype), k)), jnp.zeros(()), (loop.policies(agent, carry.agents, s), obs, keys)),
        "env step (training envs)": (lambda st, a: batched_train.step(st, a), train_state,
                                     (zeros_actions(s * num_envs),)),
        "env step (training + eval envs)": (lambda st, a: batched_all.step(st, a), carry.env_state,
                                            (zeros_actions(s * layout.envs_per_seed),)),
        "insert": (lambda b, o: jax.vmap(replay.insert)(
            b, jnp.zeros((s, num_envs, env.action_size)), jnp.zeros((s, num_envs)),
            o[..., -3:], jnp.zeros((s, num_envs), bool), jnp.zeros((s, num_envs), bool), o[..., -3:]),
            carry.buffers, (obs,)),
        "sample": (lambda acc, buffers, k: acc + consume(jax.vmap(
            lambda b, q: loop.sample_batch(agent, b, q, cfg.batch_size))(buffers, k + acc.astype(k.dtype))),
            jnp.zeros(()), (carry.buffers, keys)),
        "one update per seed": (lambda st, bb, k: update_seeds(st, bb, k)[0], carry.agents, (batch, keys)),
    }


def main(argv=None):
    args = parse_args(argv)
    import jax
    print(f"device: {timing.device_label()}; jax {jax.__version__}", flush=True)
    rows = []
    if "cost" in args.mode:
        rows += cost_rows(args)
        timing.save(args.out, dict(task=args.task, rows=rows))
    if "time" in args.mode:
        for i, spec in enumerate(args.configs):  # the stage breakdown for the first config only
            rows += time_rows(args, spec, breakdown=i == 0 and not args.no_breakdown)
            timing.save(args.out, dict(task=args.task, rows=rows))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    sys.exit(main())
