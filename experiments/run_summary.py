"""Summarise a run directory: speed per logging interval, eval returns per seed, totals.

    python experiments/run_summary.py runs/walker_100k [--json summary.json]

Frames are env frames (control steps) per seed. Evaluations run inside the training
program (alongside the training envs), so their cost is part of the train rows' seconds;
"end to end" is frames over the summed seconds of every train row (the wall time from the
first chunk to the last, compilation excluded). "steady" leaves out the first interval
(warm-up, whose iterations do no updates, and the first chunk's start).
"""
from __future__ import annotations

import argparse
import json
import sys

from cibc_jax.run import run_dir as rd


def summarise(run: str) -> dict:
    try:
        cfg = rd.read_config_json(run)
    except rd.RunDirError as err:
        raise SystemExit(f"error: {err}") from None
    train = sorted(rd.read_rows(run, "train"), key=lambda r: r["iteration"])
    if not train:
        raise SystemExit(f"error: {run}/{rd.METRICS} has no train rows")
    evals = sorted(rd.read_rows(run, "eval"), key=lambda r: r["frames"])
    shifts = [k[len(rd.SHIFTED_RETURN):] for k in rd.eval_keys(run)[1:]]
    seconds = sum(r["seconds"] for r in train)
    frames = train[-1]["frames"]
    steady = train[1:] or train
    steady_frames = frames - (train[0]["frames"] if len(train) > 1 else 0)
    return dict(task=cfg["task"], seeds=cfg["seeds"], num_envs=cfg["num_envs"], frames_per_seed=frames,
                device=train[-1].get("device"),
                intervals=len(train), seconds=seconds, first_interval_seconds=train[0]["seconds"],
                end_to_end_fps_per_seed=frames / seconds,
                steady_fps_per_seed=steady_frames / sum(r["seconds"] for r in steady),
                evals=[(r["frames"], r["eval_return"]) for r in evals],
                final_eval=evals[-1]["eval_return"] if evals else None,
                **{f"evals_color_{c}": [(r["frames"], r[rd.SHIFTED_RETURN + c]) for r in evals if rd.SHIFTED_RETURN + c in r]
                   for c in shifts},
                **{f"final_eval_color_{c}": evals[-1].get(rd.SHIFTED_RETURN + c) for c in shifts if evals})


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir")
    p.add_argument("--json", default=None, help="also write the summary here")
    args = p.parse_args(argv)
    s = summarise(args.run_dir)
    print(f"{s['task']}: {s['seeds']} seeds x {s['num_envs']} envs, {s['frames_per_seed']} frames/seed "
          f"in {s['intervals']} logging intervals, {s['seconds']:.0f} s (first {s['first_interval_seconds']:.0f} s)")
    print(f"frames/s per seed: end to end {s['end_to_end_fps_per_seed']:.0f}, steady {s['steady_fps_per_seed']:.0f}")
    for key in ["evals"] + [k for k in s if k.startswith("evals_color_")]:
        shift = "" if key == "evals" else f" (DMC-GB {key[len('evals_'):]})"
        for frames, ret in s[key]:
            print(f"  eval @ {frames:7d}: " + " ".join("nan" if r is None else f"{r:7.1f}" for r in ret) + shift)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(s, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
