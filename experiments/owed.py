"""The owed device work (experiments/owed.toml): what is done, and what fits the time a slot has left.

    python3 experiments/owed.py plan SECONDS [--owed FILE] [--root DIR ...]   the plan, one line per entry
    python3 experiments/owed.py next SECONDS [--owed FILE] [--root DIR ...] [--skip NAME ...]
    python3 experiments/owed.py bench SECONDS [--owed FILE]                    the benchmarks' time limits

`next` prints the first entry that is not done and fits SECONDS, as NAME<TAB>RECORD<TAB>KIND<TAB>COMMAND
(KIND: run or other), or nothing. An entry's record counts as done under any of the roots (the
repository, and the slot's RES, which mirrors it). `experiments/gpu_slot.sh owed` asks `next` after
every entry with the time then left, so a run that took longer than its estimate leaves less for
the rest. Exit status 2 with one `error:` line for a bad owed file.
"""
from __future__ import annotations

import argparse
import dataclasses
import glob
import json
import os
import sys
import tomllib

HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT_OWED = os.path.join(HERE, "owed.toml")


class OwedError(ValueError):
    pass


@dataclasses.dataclass(frozen=True)
class Entry:
    name: str
    command: str
    minutes: float
    record: str
    compile: float
    basis: str = ""

    @property
    def is_run(self) -> bool:
        """A run's record is a directory under results/ (config.json, metrics.jsonl, ...)."""
        return self.record.startswith("results/") and not any(c in self.record for c in "*?[")

    def seconds_needed(self, margin: float) -> float:
        return (self.minutes + self.compile) * 60.0 * (1.0 + margin)


@dataclasses.dataclass(frozen=True)
class Owed:
    entries: tuple[Entry, ...]
    bench: tuple[tuple[str, float, str], ...]   # (gpu_slot.sh step, share, what it measures)
    bench_seconds: float
    margin: float


def load(path: str = DEFAULT_OWED) -> Owed:
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except (OSError, tomllib.TOMLDecodeError) as err:
        raise OwedError(f"cannot read the owed list {path}: {err}") from None
    compile_default = float(data.get("compile_minutes", 2.5))
    entries, names = [], set()
    for i, raw in enumerate(data.get("entry", [])):
        missing = [k for k in ("name", "command", "minutes", "record") if k not in raw]
        if missing:
            raise OwedError(f"{path}: entry {i + 1} lacks {', '.join(missing)}")
        if raw["name"] in names:
            raise OwedError(f"{path}: two entries are named {raw['name']}")
        names.add(raw["name"])
        entries.append(Entry(str(raw["name"]), str(raw["command"]), float(raw["minutes"]), str(raw["record"]),
                             float(raw.get("compile", compile_default)), str(raw.get("basis", ""))))
    bench = tuple((str(b["step"]), float(b.get("share", 1.0)), str(b.get("what", ""))) for b in data.get("bench", []))
    return Owed(tuple(entries), bench, float(data.get("bench_seconds", 300)), float(data.get("margin", 0.15)))


def last_eval_frames(record_dir: str) -> tuple[int | None, int | None]:
    """(the config's frames, the last evaluated frame) of a run record, None where absent."""
    try:
        with open(os.path.join(record_dir, "config.json")) as f:
            frames = int(json.load(f)["frames"])
    except (OSError, ValueError, KeyError, TypeError):
        return None, None
    last = None
    try:
        with open(os.path.join(record_dir, "metrics.jsonl")) as f:
            for line in f:
                try:
                    row = json.loads(line)
                except ValueError:
                    continue   # a line cut by the end of a slot
                if row.get("kind") == "eval":
                    last = max(last or 0, int(row["frames"]))
    except OSError:
        pass
    return frames, last


def is_done(entry: Entry, roots: list[str]) -> bool:
    for root in roots:
        path = os.path.join(root, entry.record)
        if entry.is_run:
            frames, last = last_eval_frames(path)
            if frames is not None and last is not None and last >= frames:
                return True
        elif glob.glob(path):
            return True
    return False


def plan(owed: Owed, seconds: float, roots: list[str], skip=()) -> list[tuple[Entry, str]]:
    """Each entry with its fate in a slot of `seconds`: 'run', 'done', 'skipped' or 'does not fit'.
    Runs are assumed to take their estimate; the slot re-plans after each with the time then left."""
    out, left = [], seconds
    for e in owed.entries:
        if e.name in skip:
            out.append((e, "skipped"))
        elif is_done(e, roots):
            out.append((e, "done"))
        elif e.seconds_needed(owed.margin) <= left:
            out.append((e, "run"))
            left -= e.seconds_needed(owed.margin)
        else:
            out.append((e, "does not fit"))
    return out


def bench_limits(owed: Owed, seconds: float) -> list[tuple[str, int, str]]:
    """The benchmarks' time limits: bench_seconds in all, or a third of a shorter slot."""
    total = min(owed.bench_seconds, seconds / 3.0)
    shares = sum(s for _, s, _ in owed.bench) or 1.0
    return [(name, int(total * share / shares), cmd) for name, share, cmd in owed.bench]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("what", choices=["plan", "next", "bench"])
    p.add_argument("seconds", type=float, help="the slot's seconds left")
    p.add_argument("--owed", default=DEFAULT_OWED)
    p.add_argument("--root", action="append", help="where records are looked for (repeatable; default: .)")
    p.add_argument("--skip", action="append", default=[], help="an entry not to pick (one already tried)")
    args = p.parse_args(argv)
    try:
        owed = load(args.owed)
    except OwedError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    roots = args.root or ["."]
    if args.what == "bench":
        for name, limit, cmd in bench_limits(owed, args.seconds):
            print(f"{name}\t{limit}\t{cmd}")
        return 0
    if args.what == "next":
        for e, fate in plan(owed, args.seconds, roots, args.skip):
            if fate == "run":
                print(f"{e.name}\t{e.record}\t{'run' if e.is_run else 'other'}\t{e.command}")
                break
        return 0
    bench = bench_limits(owed, args.seconds)
    bench_total = sum(limit for _, limit, _ in bench)
    print(f"a slot of {args.seconds / 60:.1f} min: the benchmarks first, then each owed entry that is not done "
          f"and fits (its minutes + {owed.margin:.0%} margin, compilation included)")
    print(f"{'bench':<34s} {bench_total / 60:5.1f} min  run          "
          + ", ".join(f"{n} {lim} s" for n, lim, _ in bench))
    for e, fate in plan(owed, args.seconds - bench_total, roots, args.skip):
        need = e.seconds_needed(owed.margin) / 60
        print(f"{e.name:<34s} {need:5.1f} min  {fate:<12s} -> {e.record}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
