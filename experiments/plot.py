"""Overlay the eval curves of several runs (e.g. ablations): mean and 95% CI over seeds.

    python experiments/plot.py runs/full runs/no_style runs/no_content --out ablation.png
"""
from __future__ import annotations

import argparse
import os
import sys

from cibc_jax.run import artefacts
from cibc_jax.run import run_dir as rd


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="run directories (each with metrics.jsonl)")
    p.add_argument("--labels", nargs="*", default=None)
    p.add_argument("--title", default="")
    p.add_argument("--out", default="runs.png")
    p.add_argument("--mixed-tasks", action="store_true",
                   help="overlay runs of different tasks (each label then names its task)")
    args = p.parse_args(argv)
    if args.labels and len(args.labels) != len(args.runs):
        p.error(f"{len(args.labels)} labels for {len(args.runs)} runs")
    missing = [r for r in args.runs if not os.path.isfile(os.path.join(r, rd.METRICS))]
    if missing:
        p.error(f"no {rd.METRICS} in: {', '.join(missing)}")
    if all(len(rd.eval_curve(r)[0]) == 0 for r in args.runs):
        p.error("none of the runs has an evaluation yet")
    tasks = [rd.read_config_json(r).get("task", "?") for r in args.runs]
    labels = args.labels or [os.path.basename(os.path.normpath(r)) for r in args.runs]
    if len(set(tasks)) > 1:
        if not args.mixed_tasks:
            by_task = {t: [r for r, rt in zip(args.runs, tasks) if rt == t] for t in dict.fromkeys(tasks)}
            p.error("the runs are of different tasks (" + "; ".join(f"{t}: {', '.join(rs)}" for t, rs in by_task.items())
                    + "); pass --mixed-tasks to overlay them anyway")
        labels = [f"{label} [{task}]" for label, task in zip(labels, tasks)]
    elif not args.title:
        args.title = tasks[0]
    skipped = artefacts.plot_runs(args.runs, args.out, labels, args.title)
    for run in skipped:
        print(f"left out (no evaluation yet): {run}", file=sys.stderr)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
