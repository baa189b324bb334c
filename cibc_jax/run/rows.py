"""A run's metric rows: metrics.jsonl, one JSON object per line, appended and never rewritten
silently (rows taken out on a resume move to metrics.dropped.jsonl)."""
from __future__ import annotations

import json
import os
from typing import Iterable

import numpy as np

from cibc_jax.run import durable

METRICS, DROPPED = "metrics.jsonl", "metrics.dropped.jsonl"


def append(run_path: str, rows: Iterable[dict]) -> None:
    """Append rows (strict JSON) to RUN/metrics.jsonl, synced to disk."""
    text = "".join(json.dumps(row, allow_nan=False) + "\n" for row in rows)
    if text:
        _append_synced(os.path.join(run_path, METRICS), text)


def _append_synced(path: str, text: str) -> None:
    """Append to a file and sync it; a file this creates has its directory entry synced too."""
    created = not os.path.exists(path)
    with open(path, "a") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    if created:
        durable.fsync_parent(path)


def drop_after(run_path: str, iteration: int) -> int:
    """Move rows logged after `iteration` to metrics.dropped.jsonl; returns how many moved."""
    path = os.path.join(run_path, METRICS)
    if not os.path.isfile(path):
        return 0
    with open(path) as f:
        lines = [line for line in f if line.strip()]
    keep, drop = [], []
    for line in lines:
        try:
            row = json.loads(line)
        except json.JSONDecodeError:  # a line cut short by a kill mid-write
            drop.append(line if line.endswith("\n") else line + "\n")
            continue
        (drop if row.get("logged_at", row.get("iteration", 0)) > iteration else keep).append(line)
    if drop:
        _append_synced(os.path.join(run_path, DROPPED), "".join(drop))   # kept before they leave metrics.jsonl
        write_atomic(path, "".join(keep))
    return len(drop)


def read_rows(run_dir: str, kind: str | None = None) -> list[dict]:
    """The metric rows of a run directory (of one `kind`, 'train' or 'eval', if given)."""
    path = os.path.join(run_dir, METRICS)
    if not os.path.isfile(path):
        return []
    rows = []
    with open(path) as f:
        for line in f:
            if line.strip():
                try:
                    rows.append(json.loads(line))
                except json.JSONDecodeError:
                    continue  # a line cut short by a kill mid-write (dropped on resume)
    return [r for r in rows if kind is None or r.get("kind") == kind]


EVAL_RETURN = "eval_return"
SHIFTED_RETURN = "eval_return_color_"   # + a DMC-GB colour set: the same evaluation under that shift


def eval_keys(run_dir: str) -> list[str]:
    """The evaluation returns a run's rows hold: eval_return, then each colour shift's, in first-seen order."""
    keys = [EVAL_RETURN]
    for row in read_rows(run_dir, "eval"):
        keys += [k for k in row if k.startswith(SHIFTED_RETURN) and k not in keys]
    return keys


def eval_curve(run_dir: str, key: str = EVAL_RETURN) -> tuple[np.ndarray, np.ndarray]:
    """(frames (T,), eval returns (T, seeds)) of a run directory, ordered by frames; `key` picks a
    colour shift's returns (`eval_return_color_hard`) instead of the default colours'."""
    rows = sorted((r for r in read_rows(run_dir, "eval") if key in r), key=lambda r: r["frames"])
    if not rows:
        return np.zeros(0), np.zeros((0, 0))
    returns = np.array([[np.nan if v is None else v for v in r[key]] for r in rows], float)
    return np.array([r["frames"] for r in rows]), returns


def write_atomic(path: str, text: str) -> None:
    """Replace `path` with `text` whole or not at all, durably (`durable.write_atomic`)."""
    durable.write_atomic(path, text)
