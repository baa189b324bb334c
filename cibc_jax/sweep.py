"""`python -m cibc_jax.sweep SWEEP.toml --executor slurm|local`: many runs, each a job, through submitit.

A sweep file names its runs as tasks x seeds x variants, or as a list of commands (or both):

    [sweep]
    out = "runs/paper"                           # each run's directory: OUT/TASK_VARIANT_seedK
    args = ["--frames", "500000", "--bf16"]      # given to every run
    tasks = ["walker_walk", "cartpole_swingup"]
    seeds = [0, 1, 2]                            # one run per seed (--seed K --seeds 1)
    [sweep.variants]                             # variant name -> its extra flags
    full = []
    base = ["--no-cibc"]
    [[command]]                                  # a job of its own, run as it is
    name = "probe_walker"
    argv = ["python", "-m", "cibc_jax.probe", "runs/paper/walker_walk_full_seed0"]
    [slurm]                                      # submitit's executor parameters, e.g.
    timeout_min = 240
    slurm_partition = "gpu"
    gpus_per_node = 1

Each run job trains with `python -m cibc_jax.train`'s own entry point (`--out DIR`, or `--resume DIR`
where DIR already holds the run), so a job that SLURM requeues (a preemption, `scontrol requeue`,
a timeout: submitit's checkpoint protocol resubmits it) continues its run from the newest checkpoint,
to the same rows. A run stopped by SIGTERM (what SLURM sends first) saves a checkpoint and records no
result, so the requeued attempt's is the job's. Running the same sweep again skips the runs that are complete (their final
checkpoint is whole) and the commands that succeeded. A job that fails says why in one line in the
summary (OUT/sweep.json, and printed). `--dry-run` prints the jobs and submits nothing; `--no-wait`
submits and leaves (the summary then lists the job ids).
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import os
import signal
import subprocess
import sys
import time
import tomllib

from cibc_jax.command_line import OneLineParser

STATE = ".sweep"    # OUT/.sweep/: submitit's folders and the commands' done marks


class SweepError(ValueError):
    """A sweep file that cannot be run as written (the message says where)."""


@dataclasses.dataclass(frozen=True)
class Job:
    name: str
    kind: str                 # "run" (a training run in `out`) or "command"
    argv: tuple[str, ...]     # the training flags (run) or the command line (command)
    out: str | None = None    # the run's directory

    def finished(self, root: str) -> bool:
        """A run whose final checkpoint is whole; a command that succeeded before."""
        if self.kind == "command":
            return os.path.isfile(os.path.join(root, STATE, f"{self.name}.done"))
        from cibc_jax.run import prepare
        from cibc_jax.run import run_dir as rd
        run = rd.RunDir(self.out)
        if not run.is_ours():
            return False
        try:
            return prepare.is_complete(run.read_config(), self.out)
        except (rd.RunDirError, ValueError):
            return False

    def line(self) -> str:
        return f"{self.name}: " + " ".join(self.argv) + (f" (run directory {self.out})" if self.out else "")


def load(path: str) -> tuple[dict, list[Job]]:
    """(the sweep's settings, its jobs) from a sweep file; SweepError naming what is wrong."""
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except (OSError, tomllib.TOMLDecodeError) as err:
        raise SweepError(f"cannot read the sweep file {path}: {err}") from None
    sweep = data.get("sweep", {})
    out = sweep.get("out")
    if not out:
        raise SweepError(f"{path}: [sweep] needs out = \"DIR\" (where each run's directory goes)")
    jobs = []
    tasks, seeds, variants = sweep.get("tasks", []), sweep.get("seeds", [0]), sweep.get("variants", {"default": []})
    common = [str(a) for a in sweep.get("args", [])]
    if tasks and not isinstance(variants, dict):
        raise SweepError(f"{path}: [sweep.variants] maps each variant's name to its flags")
    for task in tasks:
        for variant, flags in variants.items():
            for seed in seeds:
                name = f"{task}_{variant}_seed{int(seed)}"
                argv = ("--task", str(task), "--seed", str(int(seed)), "--seeds", "1", *common, *map(str, flags))
                jobs.append(Job(name, "run", argv, os.path.join(out, name)))
    for i, command in enumerate(data.get("command", [])):
        if "name" not in command or not command.get("argv"):
            raise SweepError(f"{path}: [[command]] {i + 1} needs a name and an argv list")
        jobs.append(Job(str(command["name"]), "command", tuple(map(str, command["argv"]))))
    names = [j.name for j in jobs]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise SweepError(f"{path}: jobs named twice: {', '.join(twice)}")
    if not jobs:
        raise SweepError(f"{path}: no job: give [sweep] tasks (with seeds and variants) or [[command]]s")
    return {"out": out, "slurm": data.get("slurm", {}), "local": data.get("local", {})}, jobs


def _last_error(text: str) -> str:
    lines = [line for line in text.splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith("error:")]
    return (errors or lines or ["(no output)"])[-1][:300]


class RunJob:
    """A training run as a job: `--out DIR`, or `--resume DIR` once DIR holds the run (a requeued or
    restarted job continues). `checkpoint` is submitit's: the same job again."""

    def __init__(self, job: Job):
        self.job = job

    def __call__(self) -> dict:
        from cibc_jax import train
        from cibc_jax.run import run_dir as rd
        job = self.job
        resume = rd.RunDir(job.out).is_ours() or rd.RunDir(job.out).replacement_pending()
        argv = ["--resume", job.out] if resume else [*job.argv, "--out", job.out]
        captured = io.StringIO()

        class Tee(io.TextIOBase):   # stderr to the job's log as usual, and kept for the summary's one line
            def write(self, text):
                sys.__stderr__.write(text)
                captured.write(text)
                return len(text)
        with contextlib.redirect_stderr(Tee()):
            code = train.main([*argv, "--no-progress"])
        if code in (128 + signal.SIGTERM, 128 + signal.SIGINT):
            # Stopped by the scheduler (a requeue, a preemption, a cancel): the run saved a checkpoint. No
            # result is recorded (SystemExit passes submitit's handler), so a requeued attempt gives it.
            raise SystemExit(code)
        if code != 0:
            raise RuntimeError(f"exit {code}: {_last_error(captured.getvalue())}")
        return {"name": job.name, "resumed": resume}

    def checkpoint(self, *args, **kwargs):
        import submitit
        return submitit.helpers.DelayedSubmission(RunJob(self.job))


class CommandJob:
    """A command as a job; its success leaves a mark, so that the sweep run again skips it."""

    def __init__(self, job: Job, root: str):
        self.job, self.root = job, root

    def __call__(self) -> dict:
        proc = subprocess.run(list(self.job.argv), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        sys.stdout.write(proc.stdout)
        sys.stderr.write(proc.stderr)
        if proc.returncode != 0:
            raise RuntimeError(f"exit {proc.returncode}: {_last_error(proc.stderr or proc.stdout)}")
        marks = os.path.join(self.root, STATE)
        os.makedirs(marks, exist_ok=True)
        with open(os.path.join(marks, f"{self.job.name}.done"), "w") as f:
            f.write(time.strftime("%Y-%m-%dT%H:%M:%SZ\n", time.gmtime()))
        return {"name": self.job.name}

    def checkpoint(self, *args, **kwargs):
        import submitit
        return submitit.helpers.DelayedSubmission(CommandJob(self.job, self.root))


def executor(kind: str, root: str, settings: dict):
    """submitit's executor of `kind` ('slurm' or 'local'), its folder under OUT/.sweep/, with the sweep
    file's [slurm] or [local] parameters."""
    import submitit
    folder = os.path.join(root, STATE, "%j")
    ex = submitit.SlurmExecutor(folder=folder) if kind == "slurm" else submitit.LocalExecutor(folder=folder)
    params = dict(settings.get(kind, {}))
    if kind == "slurm":
        params = {k[len("slurm_"):] if k.startswith("slurm_") else k: v for k, v in params.items()}
        params.setdefault("time", params.pop("timeout_min", 60))
        params.setdefault("signal_delay_s", 90)
        ex.update_parameters(**params)
    elif params:
        ex.update_parameters(**params)
    return ex


def outcome(job, handle) -> dict:
    """The summary's line for one job: done, or failed with the one line why."""
    try:
        handle.result()
        return {"name": job.name, "state": "done", "job_id": handle.job_id}
    except Exception as err:   # submitit wraps the job's error with its traceback: keep its last line
        text = str(err).strip().splitlines()
        reason = next((line for line in reversed(text) if "exit " in line or line.startswith(("RuntimeError", "error"))),
                      text[-1] if text else type(err).__name__)
        reason = reason.split("RuntimeError: ", 1)[-1].strip()
        return {"name": job.name, "state": "failed", "job_id": handle.job_id, "why": reason[:300]}


def run_sweep(path: str, kind: str, dry_run: bool = False, wait: bool = True, say=print) -> dict:
    settings, jobs = load(path)
    root = settings["out"]
    todo = [j for j in jobs if not j.finished(root)]
    skipped = [j for j in jobs if j not in todo]
    for j in skipped:
        say(f"skip {j.name}: already finished")
    if dry_run:
        for j in todo:
            say(f"job {j.line()}")
        return {"jobs": [{"name": j.name, "state": "would run"} for j in todo]
                + [{"name": j.name, "state": "skipped"} for j in skipped]}
    os.makedirs(os.path.join(root, STATE), exist_ok=True)
    ex = executor(kind, root, settings)
    handles = []
    for j in todo:
        fn = RunJob(j) if j.kind == "run" else CommandJob(j, root)
        handle = ex.submit(fn)
        say(f"submitted {j.name} as job {handle.job_id}")
        handles.append((j, handle))
    summary = {"sweep": os.path.abspath(path), "executor": kind,
               "jobs": [{"name": j.name, "state": "skipped"} for j in skipped]}
    if wait:
        summary["jobs"] += [outcome(j, h) for j, h in handles]
    else:
        summary["jobs"] += [{"name": j.name, "state": "submitted", "job_id": h.job_id} for j, h in handles]
    with open(os.path.join(root, "sweep.json"), "w") as f:
        json.dump(summary, f, indent=1)
    for line in summary["jobs"]:
        say(f"{line['name']}: {line['state']}" + (f" ({line['why']})" if line.get("why") else ""))
    return summary


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="python -m cibc_jax.sweep", description=__doc__.splitlines()[0],
                      formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n", 2)[2])
    p.add_argument("sweep", metavar="SWEEP.toml", help="the sweep file")
    p.add_argument("--executor", choices=("slurm", "local"), default="slurm",
                   help="where the jobs run: SLURM (sbatch) or this machine, one process each")
    p.add_argument("--dry-run", action="store_true", help="print the jobs; submit nothing")
    p.add_argument("--no-wait", dest="wait", action="store_false",
                   help="submit and leave (default: wait for every job and write the summary)")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        summary = run_sweep(args.sweep, args.executor, args.dry_run, args.wait)
    except (SweepError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 1 if any(j["state"] == "failed" for j in summary["jobs"]) else 0


if __name__ == "__main__":
    sys.exit(main())
