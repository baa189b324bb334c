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
import shlex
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

    probe: float = 0.0   # minutes of the style-bias probe after a run

    def seconds_needed(self, margin: float) -> float:
        return (self.minutes + self.compile + (self.probe if self.is_run else 0.0)) * 60.0 * (1.0 + margin)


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
    probe_minutes = float(data.get("probe_minutes", 0.0))
    entries, names = [], set()
    for i, raw in enumerate(data.get("entry", [])):
        missing = [k for k in ("name", "command", "minutes", "record") if k not in raw]
        if missing:
            raise OwedError(f"{path}: entry {i + 1} lacks {', '.join(missing)}")
        if raw["name"] in names:
            raise OwedError(f"{path}: two entries are named {raw['name']}")
        names.add(raw["name"])
        entries.append(Entry(str(raw["name"]), str(raw["command"]), float(raw["minutes"]), str(raw["record"]),
                             float(raw.get("compile", compile_default)), str(raw.get("basis", "")),
                             float(raw.get("probe", probe_minutes))))
    bench = tuple((str(b["step"]), float(b.get("share", 1.0)), str(b.get("what", ""))) for b in data.get("bench", []))
    return Owed(tuple(entries), bench, float(data.get("bench_seconds", 300)), float(data.get("margin", 0.15)))


def _rows(path: str):
    """The JSON objects of a metrics.jsonl, skipping lines that are not one (cut by a slot's end)."""
    try:
        with open(path) as f:
            for line in f:
                try:
                    row = json.loads(line)
                except ValueError:
                    continue
                if isinstance(row, dict):
                    yield row
    except OSError:
        return


def last_eval_frames(record_dir: str) -> tuple[int | None, int | None]:
    """(the config's frames, the last evaluated frame) of a run record, None where absent or malformed."""
    try:
        with open(os.path.join(record_dir, "config.json")) as f:
            frames = int(json.load(f)["frames"])
    except (OSError, ValueError, KeyError, TypeError):
        return None, None
    last = None
    for row in _rows(os.path.join(record_dir, "metrics.jsonl")):
        if row.get("kind") != "eval":
            continue
        try:
            last = max(last or 0, int(row["frames"]))
        except (KeyError, TypeError, ValueError):
            continue   # a malformed row says nothing
    return frames, last


# What a record must share with its entry's command to count as that entry's result.
MATCHED = ("task", "agent", "cibc branches", "seeds", "frames", "eval_colors")


def _train_config(argv: list[str]):
    """The TrainConfig a `cibc_jax.train` command line starts (its per-agent defaults applied)."""
    from cibc_jax import train as cli
    return cli.config_from_flags(vars(cli.build_parser().parse_args(argv)))


def _fields(cfg) -> dict:
    return {"task": cfg.task, "agent": cfg.agent_name, "seeds": cfg.seeds, "frames": cfg.frames,
            "cibc branches": None if cfg.cibc is None else (cfg.cibc.style, cfg.cibc.content),
            "eval_colors": tuple(cfg.eval_colors), "train_colors": cfg.train_colors}


def expected_fields(entry: Entry) -> dict | None:
    """MATCHED's values of the run an entry's command starts (a `cibc_jax.train` command), or None
    for another command (its record's own config is then taken as it is)."""
    words = shlex.split(entry.command)
    if "cibc_jax.train" not in words:
        return None
    try:
        return _fields(_train_config(words[words.index("cibc_jax.train") + 1:]))
    except (SystemExit, ValueError) as err:
        raise OwedError(f"entry {entry.name}: its command is not a valid training command ({err})") from None


def record_state(entry: Entry, path: str) -> str:
    """'done', 'owed' (none, or cut short) or 'other code/config' (a finished record whose config is not
    the command's, or whose source.json names no commit) of a run record at `path`."""
    frames, last = last_eval_frames(path)
    if frames is None or last is None or last < frames:
        return "owed"
    try:
        with open(os.path.join(path, "source.json")) as f:
            commit = json.load(f).get("commit")
    except (OSError, ValueError, AttributeError):
        commit = None
    if not commit:
        return "other code/config"
    want = expected_fields(entry)
    if want is None:
        return "done"
    try:
        from cibc_jax.config import TrainConfig
        with open(os.path.join(path, "config.json")) as f:
            got = _fields(TrainConfig.from_dict(json.load(f)))
    except (OSError, ValueError, TypeError, KeyError):
        return "other code/config"
    return "done" if got == want else "other code/config"


def state(entry: Entry, roots: list[str]) -> str:
    """The entry's state over every root: 'done' if any root holds its result, else 'other code/config'
    where one holds a record that is not its result, else 'owed'."""
    states = []
    for root in roots:
        path = os.path.join(root, entry.record)
        if entry.is_run:
            states.append(record_state(entry, path))
        else:
            states.append("done" if glob.glob(path) else "owed")
    for s in ("done", "other code/config"):
        if s in states:
            return s
    return "owed"


def is_done(entry: Entry, roots: list[str]) -> bool:
    return state(entry, roots) == "done"


def plan(owed: Owed, seconds: float, roots: list[str], skip=()) -> list[tuple[Entry, str]]:
    """Each entry with its fate in a slot of `seconds`: 'run', 'done', 'skipped' or 'does not fit'; an
    entry whose record holds another config or code gets ' (record: other code/config)' added (it is
    owed). Runs are assumed to take their estimate; the slot re-plans after each with the time then left."""
    out, left = [], seconds
    for e in owed.entries:
        now = state(e, roots)
        note = " (record: other code/config)" if now == "other code/config" else ""
        if e.name in skip:
            out.append((e, "skipped" + note))
        elif now == "done":
            out.append((e, "done"))
        elif e.seconds_needed(owed.margin) <= left:
            out.append((e, "run" + note))
            left -= e.seconds_needed(owed.margin)
        else:
            out.append((e, "does not fit" + note))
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
        return _answer(args, owed)
    except OwedError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


def _answer(args, owed: Owed) -> int:
    roots = args.root or ["."]
    if args.what == "bench":
        for name, limit, cmd in bench_limits(owed, args.seconds):
            print(f"{name}\t{limit}\t{cmd}")
        return 0
    if args.what == "next":
        for e, fate in plan(owed, args.seconds, roots, args.skip):
            if fate.startswith("run"):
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
