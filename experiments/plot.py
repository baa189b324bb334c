"""Overlay the eval curves of several runs (e.g. ablations): mean and 95% CI over seeds.

    python experiments/plot.py runs/full runs/no_style runs/no_content --out ablation.png
"""
from __future__ import annotations

import argparse
import os
import sys

from cibc_jax.artefacts import eval_curve, plot_runs


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="run directories (each with metrics.jsonl)")
    p.add_argument("--labels", nargs="*", default=None)
    p.add_argument("--title", default="")
    p.add_argument("--out", default="runs.png")
    args = p.parse_args(argv)
    if args.labels and len(args.labels) != len(args.runs):
        p.error(f"{len(args.labels)} labels for {len(args.runs)} runs")
    missing = [r for r in args.runs if not os.path.isfile(os.path.join(r, "metrics.jsonl"))]
    if missing:
        p.error(f"no metrics.jsonl in: {', '.join(missing)}")
    empty = [r for r in args.runs if len(eval_curve(r)[0]) == 0]
    if len(empty) == len(args.runs):
        p.error("none of the runs has an evaluation yet")
    plot_runs(args.runs, args.out, args.labels, args.title)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
