"""What durability costs a checkpoint save: `checkpoints.save` with and without its syncs.

    python experiments/bench_save.py [--dir DIR] [--repeats 5] [--sizes 0 64 512] [--out FILE.json]

Each tree is the tiny line's fresh carry (README: walker_walk, DrQ-v2, 32 px; the real leaves and
replay buffers of a run) with, for each `--sizes` MB > 0, a uint8 buffer of that many random
bytes added (a replay buffer's frames barely compress, so this is orbax's worst case). Every save
is a new iteration in DIR (on the disk under test: a tmpfs syncs nothing), keeping 2 as a run
does, so each timed save also renames and prunes as a run's do. Prints the median seconds per save,
synced and not, and their ratio.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

README_TINY = ["--task", "walker_walk", "--agent", "drqv2", "--frames", "256", "--num-envs", "2", "--init-steps", "32",
               "--batch-size", "16", "--size", "32", "--hidden-dim", "32"]


def tiny_carry():
    import jax

    from cibc_jax import envs
    from cibc_jax import train as cli
    from cibc_jax.run import driver as runner
    from cibc_jax.run import prepare
    from cibc_jax.program import seeds
    from cibc_jax.agent import make_agent
    cfg = cli.config_from_flags(vars(cli.build_parser().parse_args(README_TINY)))
    agent = make_agent(cfg)
    env = envs.make(cfg.task, **cfg.env_kwargs())
    layout = prepare.layout_of(cfg, prepare.make_schedule(cfg), env)
    carry = prepare.fresh_carry(cfg, agent, env, layout, seeds.resolve_devices("all", cfg.seeds))
    return cfg, jax.tree.map(np.asarray, carry)


def main(argv=None) -> int:
    from cibc_jax.run import checkpoints
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dir", default=None, help="where to save (default: a temporary folder under the repository)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--sizes", type=int, nargs="+", default=[0, 64, 512], help="MB of random bytes added to the tree")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    cfg, carry = tiny_carry()
    base = args.dir or tempfile.mkdtemp(prefix="bench_save_", dir=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    rng = np.random.default_rng(0)
    rows = []
    for mb in args.sizes:
        tree = {"carry": carry, "extra": rng.integers(0, 256, mb * 2**20, dtype=np.uint8)} if mb else {"carry": carry}
        times = {}
        for durably in (True, False, True, False):   # interleaved: the page cache warms both alike
            directory = os.path.join(base, f"{mb}mb_{durably}")
            shutil.rmtree(directory, ignore_errors=True)
            os.makedirs(directory)
            took = []
            for i in range(args.repeats):
                t0 = time.perf_counter()
                checkpoints.save(directory, tree, i + 1, {"config": cfg.to_dict()}, keep=2, durably=durably)
                took.append(time.perf_counter() - t0)
            times.setdefault(durably, []).extend(took)
            shutil.rmtree(directory)
        directory = os.path.join(base, f"{mb}mb_size")
        os.makedirs(directory, exist_ok=True)
        path = checkpoints.save(directory, tree, 1, {"config": cfg.to_dict()}, keep=1)
        size = sum(os.path.getsize(os.path.join(h, f)) for h, _, fs in os.walk(path) for f in fs)
        shutil.rmtree(directory)
        synced, plain = statistics.median(times[True]), statistics.median(times[False])
        row = {"extra_mb": mb, "checkpoint_bytes": size, "synced_s": synced, "unsynced_s": plain,
               "ratio": synced / plain, "saves_each": len(times[True])}
        rows.append(row)
        print(f"{size / 1e6:8.1f} MB on disk: synced {synced:.3f} s, without syncs {plain:.3f} s "
              f"(x{synced / plain:.2f}; median of {len(times[True])})", flush=True)
    if not args.dir:
        shutil.rmtree(base, ignore_errors=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"rows": rows, "repeats": args.repeats}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
