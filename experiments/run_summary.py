"""Summarise a run directory's metrics.jsonl: per-chunk speed, eval returns per seed, totals.

    python experiments/run_summary.py runs/walker_100k [--json summary.json]

Frames are env frames (control steps) per seed. "train fps" counts only the compiled chunks
(acting, physics, rendering, replay, updates); "end-to-end fps" also counts the evaluations,
i.e. the whole wall time except process start-up, compilation is inside the first chunk.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

from cibc_jax import artefacts


def summarise(run_dir: str) -> dict:
    path = os.path.join(run_dir, "metrics.jsonl")
    if not os.path.isfile(path):
        raise SystemExit(f"error: {path} not found; is {run_dir} a run directory?")
    rows = artefacts.read_metrics(run_dir)
    if not rows:
        raise SystemExit(f"error: {run_dir}/metrics.jsonl has no rows")
    with open(os.path.join(run_dir, "config.json")) as f:
        cfg = json.load(f)
    chunk_s = sum(r["seconds"] for r in rows)
    eval_s = sum(r.get("eval_seconds") or 0.0 for r in rows)
    frames = rows[-1]["frames"]
    first = rows[0]
    per_chunk = frames / len(rows) if rows else 0
    steady = rows[1:] or rows  # without the first chunk, which includes compilation
    evals = [(r["frames"], r["eval_return"]) for r in rows if r.get("eval_return") is not None]
    return dict(task=cfg["task"], seeds=cfg["seeds"], num_envs=cfg["num_envs"], frames_per_seed=frames,
                chunks=len(rows), chunk_seconds=chunk_s, eval_seconds=eval_s,
                first_chunk_seconds=first["seconds"], frames_per_chunk=per_chunk,
                train_fps_per_seed=frames / chunk_s,
                steady_train_fps_per_seed=per_chunk * len(steady) / sum(r["seconds"] for r in steady),
                end_to_end_fps_per_seed=frames / (chunk_s + eval_s),
                evals=evals, final_eval=evals[-1][1] if evals else None)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir")
    p.add_argument("--json", default=None, help="also write the summary here")
    args = p.parse_args(argv)
    s = summarise(args.run_dir)
    print(f"{s['task']}: {s['seeds']} seeds x {s['num_envs']} envs, {s['frames_per_seed']} frames/seed "
          f"in {s['chunks']} chunks")
    print(f"chunks {s['chunk_seconds']:.0f}s (first {s['first_chunk_seconds']:.0f}s incl. compile), "
          f"evals {s['eval_seconds']:.0f}s")
    print(f"frames/s per seed: train {s['train_fps_per_seed']:.0f}, steady {s['steady_train_fps_per_seed']:.0f}, "
          f"end to end {s['end_to_end_fps_per_seed']:.0f}")
    for frames, ret in s["evals"]:
        print(f"  eval @ {frames:7d}: " + " ".join("nan" if r is None else f"{r:7.1f}" for r in ret))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(s, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
