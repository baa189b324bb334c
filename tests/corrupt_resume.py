"""Resume real runs past damaged checkpoints, case by case, in one process (tests/run/test_checkpoints.py).

    python tests/corrupt_resume.py WORKDIR

A tiny cartpole run (the SAC base: the smallest real program) is trained to its end; a copy is
extended 800 -> 1600 frames, which needs more evaluation cohorts (episodes of 125 agent steps,
an evaluation every 25 iterations). For each run and each kind of damage, a copy has its newest
checkpoint damaged and is resumed to its end. The extension's own record says whether the rows so
far stayed, where it evaluated and what its config and newest checkpoint say. Everything
`runner.train` says goes to stderr, a "== CASE" line before each case; one JSON line per case on
stdout: the frame it resumed from,
whether its rows equal the undamaged run's, and its exit. Then every checkpoint of one copy is
damaged and the CLI is asked to extend it (exit 2).
"""
from __future__ import annotations

import dataclasses
import glob
import json
import os
import re
import shutil
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from cibc_jax import train as cli  # noqa: E402
from cibc_jax.run import driver as runner
from cibc_jax.run import run_dir as rd  # noqa: E402
from tiny import SMALL, as_logged  # noqa: E402

RUN = SMALL   # the SAC base at its smallest (tests/tiny.py)
LONGER = dataclasses.replace(RUN, frames=1600)


def _largest(checkpoint):
    return max(glob.glob(os.path.join(checkpoint, "**", "*"), recursive=True),
               key=lambda f: os.path.getsize(f) if os.path.isfile(f) and not f.endswith("meta.json") else -1)


def _truncate(fraction):
    def damage(checkpoint):
        f = _largest(checkpoint)
        os.truncate(f, 100 if fraction is None else int(os.path.getsize(f) * fraction))
    return damage


def _overwrite(name):
    def damage(checkpoint):
        path = os.path.join(checkpoint, name)
        with open(path, "r+b") as f:
            f.write(b"\x00garbage\xff" * 8)
    return damage


DAMAGE = {
    "largest data file to 0 bytes": _truncate(0.0),
    "largest data file to 100 bytes": _truncate(None),
    "largest data file to half": _truncate(0.5),
    "largest data file deleted": lambda c: os.remove(_largest(c)),
    "largest data file random": lambda c: (lambda f: open(f, "r+b").write(os.urandom(os.path.getsize(f))))(_largest(c)),
    "manifest damaged": _overwrite("manifest.ocdbt"),
    "orbax metadata damaged": _overwrite("_METADATA"),
    "meta.json damaged": _overwrite("meta.json"),
}


def main(work: str) -> int:
    quiet = lambda _: None  # noqa: E731
    fresh = os.path.join(work, "fresh")
    full = runner.train(RUN, fresh, progress=False, say=quiet, tensorboard=False)
    extended = os.path.join(work, "extended")
    shutil.copytree(fresh, extended)
    print("== extending 800 -> 1600", file=sys.stderr, flush=True)
    real_save, config_at_saves = rd.RunDir.save, []

    def save(self, *args, **kwargs):   # what config.json says when each checkpoint of the extension is written
        config_at_saves.append(self.read_config().frames)
        return real_save(self, *args, **kwargs)
    rd.RunDir.save = save
    longer = runner.train(LONGER, extended, resume=True, progress=False, tensorboard=False)
    rd.RunDir.save = real_save
    before, after = as_logged(rd.read_rows(fresh)), as_logged(rd.read_rows(extended))
    print(json.dumps({"extension": "800->1600", "complete": longer.complete, "frames": longer.frames,
                      "rows_kept": [r for r in after if r["frames"] <= RUN.frames] == before,
                      "eval_frames": [r["frames"] for r in after if r["kind"] == "eval"],
                      "config_frames": rd.RunDir(extended).read_config().frames,
                      "config_at_saves": sorted(set(config_at_saves)),
                      "last_checkpoint": rd.RunDir(extended).checkpoints()[-1][0]}), flush=True)
    # A kill between the extension's config and its first checkpoint: the longer config beside the shorter
    # run's checkpoints. evaluate reads their agents; a resume extends again, to the same rows.
    from cibc_jax import envs
    from cibc_jax.run import restore
    from cibc_jax.agent import make_agent
    killed = os.path.join(work, "killed extension")
    shutil.copytree(fresh, killed)
    rd.RunDir(killed).write_config(LONGER)
    agent = make_agent(LONGER)
    agents, at = restore.restore_agents(rd.RunDir(killed), LONGER, agent, envs.make(LONGER.task, **LONGER.env_kwargs()),
                                         say=lambda m: print(m, file=sys.stderr))
    print("== the extension killed after its config", file=sys.stderr, flush=True)
    again = runner.train(LONGER, killed, resume=True, progress=False, tensorboard=False)
    print(json.dumps({"killed_extension": True, "evaluate_reads": at, "complete": again.complete,
                      "rows_equal": as_logged(rd.read_rows(killed)) == after}), flush=True)
    for label, source, cfg, result in (("fresh", fresh, RUN, full), ("extended", extended, LONGER, longer)):
        reference = as_logged(rd.read_rows(source))
        checkpoints = rd.RunDir(source).checkpoints()
        older_frames = checkpoints[-2][0] * RUN.num_envs * RUN.action_repeat
        for name, damage in DAMAGE.items():
            case = os.path.join(work, re.sub(r"\W+", "_", f"{label} {name}"))
            shutil.copytree(source, case)
            damage(rd.RunDir(case).checkpoints()[-1][1])
            print(f"== CASE {label}: {name}", file=sys.stderr, flush=True)
            said = []

            def say(message, said=said):
                said.append(message)
                print(message, file=sys.stderr, flush=True)
            resumed = runner.train(cfg, case, resume=True, progress=False, say=say, tensorboard=False)
            start = [int(m.group(1)) for m in map(re.compile(r"at frame (\d+) ").search, said) if m]
            print(json.dumps({"case": f"{label}: {name}", "complete": resumed.complete, "resumed_at": start,
                              "older_frames": older_frames, "warnings": sum(m.startswith("warning:") for m in said),
                              "rows_equal": as_logged(rd.read_rows(case)) == reference}), flush=True)
    gone = os.path.join(work, "nothing intact")
    shutil.copytree(fresh, gone)
    for _, checkpoint in rd.RunDir(gone).checkpoints():
        _truncate(0.0)(checkpoint)
    print("== CASE none intact", file=sys.stderr, flush=True)
    # (a finished run would say so without reading a checkpoint: extending it reads one)
    code = cli.main(["--resume", gone, "--frames", "1600", "--no-progress", "--no-tensorboard"])
    print(json.dumps({"case": "none intact", "exit": code}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
