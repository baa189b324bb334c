"""`python -m cibc_jax.train`: training from pixels on device, its flags built from the config dataclasses.

Every `TrainConfig` field, every field of each base agent's config (`--agent sac`: SACConfig)
and every `CIBCConfig` field is a flag (`--batch-size`, `--critic-lr`, booleans as
`--style/--no-style`); defaults and help come from the dataclasses. `--cibc/--no-cibc` wraps the
base agent in CIBC or not (default: on for sac, the paper's agent). Library errors are typed
exceptions; here each becomes one `error:` line and an exit code (2: bad input, 1: training
failed, 128 + N: stopped by signal N).

`cibc_jax.run.train(cfg, out)` is the same run from Python; it is re-exported here with the configs.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import typing

from cibc_jax.command_line import OneLineParser, python_command
from cibc_jax.run import run_dir as rd
from cibc_jax.config import AGENT_CONFIGS, CIBCConfig, ConfigError, TrainConfig, differences
from cibc_jax.config.defaults import defaults_for

_RUN_FLAGS = ("out", "resume", "overwrite", "devices", "progress", "size", "bf16", "list_tasks", "tensorboard",
              "compilation_cache", "ignore_disk_space", "coordinator", "num_processes", "process_id", "distributed")
_CHOICE_FLAGS = ("agent", "cibc")


def _fields(klass) -> set[str]:
    return {f.name for f in dataclasses.fields(klass)}


def default_cibc(agent: str) -> bool:
    """CIBC is on by default for SAC (the paper's agent), off for the other bases."""
    return agent == "sac"


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _style_alpha(text: str):
    if text == "uniform":
        return text
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'uniform' or a number in (0, 1], got {text!r}") from None


def _default(klass, name: str):
    field = {f.name: f for f in dataclasses.fields(klass)}[name]
    return field.default if field.default is not dataclasses.MISSING else field.default_factory()


def _add_fields(group, klass, skip=(), shared_with: dict | None = None) -> None:
    """A flag per field of `klass`; `shared_with` maps the agent names to their config classes
    when several agents may have the field (its help then names each agent's default)."""
    hints = typing.get_type_hints(klass)
    for field in dataclasses.fields(klass):
        if field.name in ("agent", "cibc") or field.name in skip:
            continue
        default = _default(klass, field.name)
        owners = {n: k for n, k in (shared_with or {}).items() if field.name in _fields(k)}
        if len(owners) > 1:
            shown = ", ".join(f"{_default(k, field.name)} for {n}" for n, k in owners.items())
        else:
            shown = f"{default}" + (f"; --agent {next(iter(owners))} only" if owners and len(shared_with) > 1 else "")
        text = f"{field.metadata.get('help', '')} (default: {shown})"
        kwargs = dict(dest=field.name, help=text)
        hint = hints[field.name]
        if field.name == "task":
            from cibc_jax.envs.tasks import TASKS
            kwargs.update(choices=TASKS, metavar="TASK")
            kwargs["help"] = f"one of: {', '.join(TASKS)} (default: {default})"
        elif field.name == "style_alpha":
            kwargs["type"] = _style_alpha
        elif field.name == "eval_colors":
            from cibc_jax.envs.colors import NAMES
            kwargs.update(action="append", choices=NAMES, metavar="SET",
                          help=f"{field.metadata['help']}; repeatable: one of {', '.join(NAMES)} (default: none)")
        elif typing.get_origin(hint) is typing.Literal:
            kwargs["choices"] = typing.get_args(hint)
        elif isinstance(default, bool):
            kwargs["action"] = argparse.BooleanOptionalAction
        else:
            kwargs["type"] = type(default)
        group.add_argument(_flag(field.name), **kwargs)


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(
        prog="python -m cibc_jax.train", argument_default=argparse.SUPPRESS,
        description="Train CIBC on a DeepMind Control task from pixels, entirely on the accelerator.",
        epilog="A new run starts from its agent's reference settings for its task (cibc_jax/defaults.py: for "
               "sac, CURL's 2e-4 learning rates on cheetah_run); flags given win, and config.json records the "
               "values used. Ctrl-C (or SIGTERM) stops after the chunk in flight and writes a checkpoint; a "
               "second one stops at once. Continue a run with --resume DIR.")
    run = p.add_argument_group("run")
    run.add_argument("--out", help="run directory (default: runs/TASK)")
    run.add_argument("--resume", metavar="DIR", help="continue the run in DIR (its config.json is the config)")
    run.add_argument("--overwrite", action="store_true", help="replace the run in --out")
    run.add_argument("--devices", help="'all' (default: the most devices that divide --seeds) or a count")
    run.add_argument("--progress", action=argparse.BooleanOptionalAction, help="progress bar (default: on)")
    run.add_argument("--size", type=int, help="image height and width (sets --height and --width)")
    run.add_argument("--bf16", action="store_true", help="same as --compute-dtype bfloat16")
    run.add_argument("--list-tasks", action="store_true", help="list the tasks and their action repeats, and exit")
    run.add_argument("--compilation-cache", metavar="DIR",
                     help="JAX's persistent compilation cache in DIR: a later run of the same program (same jax, "
                          "jaxlib and device kind; DIR may be copied to another machine) loads instead of compiling")
    run.add_argument("--ignore-disk-space", action="store_true",
                     help="run even where the checkpoints' estimate (the newest --keep-checkpoints and one being "
                          "written) does not fit the free space under --out")
    run.add_argument("--tensorboard", action=argparse.BooleanOptionalAction,
                     help="TensorBoard events in RUN/tb/ beside metrics.jsonl (default: on)")
    hosts = p.add_argument_group("several processes (one run over several hosts; README: 'Several hosts')")
    hosts.add_argument("--coordinator", metavar="HOST:PORT",
                       help="process 0's address: every process of the run gives the same one")
    hosts.add_argument("--num-processes", type=int, metavar="N", help="how many processes the run has")
    hosts.add_argument("--process-id", type=int, metavar="I", help="this process's index, 0 to N-1 (0 writes the run)")
    hosts.add_argument("--distributed", action="store_true",
                       help="take the processes from the cluster (SLURM, Open MPI: JAX's own detection)")
    _add_fields(p.add_argument_group("training (TrainConfig)"), TrainConfig)
    agents = p.add_argument_group("agent")
    agents.add_argument("--agent", choices=list(AGENT_CONFIGS),
                        help="the base algorithm (default: sac)")
    agents.add_argument("--cibc", action=argparse.BooleanOptionalAction,
                        help="wrap the base agent in CIBC's transfer networks and adversarial encoder loss "
                             "(default: on for sac, off for the others)")
    seen: set[str] = set()
    for name, klass in AGENT_CONFIGS.items():  # a field several agents share is one flag
        _add_fields(p.add_argument_group(f"agent {name} ({klass.__name__})"), klass, skip=seen,
                    shared_with=AGENT_CONFIGS)
        seen |= _fields(klass)
    _add_fields(p.add_argument_group("CIBC (CIBCConfig): the transfer networks and the adversarial encoder loss"),
                CIBCConfig)
    return p


def use_compilation_cache(directory: str) -> None:
    """JAX's persistent compilation cache in `directory` for this process (programs that take
    over half a second to compile are kept)."""
    import jax
    os.makedirs(directory, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", os.path.abspath(directory))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def tasks_table() -> str:
    """The tasks with their default action repeats (`--list-tasks`)."""
    from cibc_jax.envs.tasks import REGISTRY
    lines = [f"{'task':26s} action repeat"]
    lines += [f"{name:26s} {make().action_repeat}" for name, make in REGISTRY.items()]
    return "\n".join(lines)


def config_from_flags(given: dict, base: TrainConfig | None = None) -> TrainConfig:
    """A TrainConfig from the flags given (the rest from `base`, or the defaults). ConfigError if invalid."""
    given = dict(given)
    if "size" in given:
        size = given.pop("size")
        given.setdefault("height", size)
        given.setdefault("width", size)
    if given.pop("bf16", False):
        given["compute_dtype"] = "bfloat16"
    for name in _RUN_FLAGS:
        given.pop(name, None)
    agent = given.pop("agent", base.agent_name if base else "sac")
    if base is None:  # a new run starts from the reference settings of its agent and task
        base = defaults_for(agent, given.get("task", TrainConfig.task), default_cibc(agent))
    elif agent != base.agent_name:
        base = dataclasses.replace(base, agent=AGENT_CONFIGS[agent]())
    use_cibc = given.pop("cibc", base.cibc is not None if agent == base.agent_name else default_cibc(agent))
    train_names, agent_names, cibc_names = _fields(TrainConfig), _fields(AGENT_CONFIGS[agent]), _fields(CIBCConfig)
    for name in given:
        if name not in train_names | agent_names | cibc_names:
            users = [n for n, k in AGENT_CONFIGS.items() if name in _fields(k)]
            raise ConfigError(f"{_flag(name)} does not apply to --agent {agent} (it is an option of "
                              f"--agent {'/'.join(users)})")
        if name in cibc_names and not use_cibc:
            raise ConfigError(f"{_flag(name)} is a CIBC option, and CIBC is off for this run; add --cibc")
    agent_cfg = dataclasses.replace(base.agent, **{k: v for k, v in given.items() if k in agent_names})
    cibc = None
    if use_cibc:
        cibc = dataclasses.replace(base.cibc or CIBCConfig(), **{k: v for k, v in given.items() if k in cibc_names})
    train_fields = {k: v for k, v in given.items() if k in train_names and k not in agent_names | cibc_names}
    return dataclasses.replace(base, agent=agent_cfg, cibc=cibc, **train_fields)


def cache_key_follows_hash_seed(version: str | None = None) -> bool:
    """Whether this jax's persistent-cache keys change with Python's hash seed: measured for jax 0.10.2
    (every program's serialized compile options differed between two processes), not for 0.11.2."""
    import jax

    major, minor = (int(x) for x in (version or jax.__version__).split(".")[:2])
    return (major, minor) < (0, 11)


def resume_advice(out: str, err) -> str:
    """After a write failed mid-run: the newest intact checkpoint and the command that continues from it."""
    if getattr(err, "gone", False) and not os.path.isdir(out):
        return (f"the run directory {out} is gone with its checkpoints: if it was moved or unmounted, bring it back "
                f"and continue with: {python_command()} -m cibc_jax.train --resume {out}")
    fix = "free space" if err.full else ("bring it back" if getattr(err, "gone", False) else "make it writable")
    if err.what == "TensorBoard events":
        fix += " (or pass --no-tensorboard)"
    newest = rd.RunDir(out).checkpoints() if os.path.isdir(out) else []
    if not newest:
        return f"no checkpoint was written yet: {fix}, then run the same command again"
    return (f"the newest intact checkpoint is {newest[-1][1]}: {fix}, then continue with: "
            f"{python_command()} -m cibc_jax.train --resume {out}")


def _leave_now(line: str, code: int) -> None:
    """Say the stop's one line and exit with `code` without interpreter teardown: a compile or chunk
    may still run in another thread, and tearing XLA down under it aborts the process. Further
    signals are ignored first, so an impatient Ctrl-C cannot turn the line into a traceback."""
    from cibc_jax.run import stopping
    stopping.ignore_signals()
    print(line, file=sys.stderr)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def _failed(line: str, code: int) -> int:
    """Say the error's one line; returns the exit code, or, in a run of several processes, exits at once:
    the distributed runtime's teardown would wait at its shutdown barrier for processes that are gone
    or still running, then abort with a stack trace."""
    from cibc_jax.run import processes
    if processes.several():
        processes.leave_now(line, code)
    print(line, file=sys.stderr)
    return code


def main(argv=None) -> int:
    from cibc_jax.run import diskfull, extend, driver as runner, stopping
    from cibc_jax import xla_flags

    xla_flags.apply_gpu_defaults()   # before any backend starts
    parser = build_parser()
    args = vars(parser.parse_args(argv))
    if args.get("list_tasks"):
        print(tasks_table())
        return 0
    if args.get("compilation_cache"):
        use_compilation_cache(args["compilation_cache"])
        if os.environ.get("PYTHONHASHSEED") in (None, "random") and cache_key_follows_hash_seed():
            print("note: PYTHONHASHSEED is not set: under jax < 0.11 the compile options in every program's "
                  "cache key differ between processes, so the cache never hits (set PYTHONHASHSEED=0; README: "
                  "'Compilation cache')", file=sys.stderr)
    from cibc_jax.run import processes
    try:
        processes.initialize(args.get("coordinator"), args.get("num_processes"), args.get("process_id"),
                             auto=args.get("distributed", False))
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    out = args.get("resume") or args.get("out")
    try:
        if "resume" in args:
            out = args["resume"]
            if "out" in args:
                raise ConfigError(f"--out does not go with --resume: a resumed run stays in its directory ({out})")
            saved = rd.RunDir(out).config_after_recovery()
            cfg = config_from_flags(args, base=saved)
            diff = differences(saved, cfg)
            if diff and not extend.extends(saved, cfg):
                raise ConfigError(f"--resume keeps the run's config ({out}/{rd.CONFIG}); these flags change it: "
                                  + "; ".join(diff) + " (only a larger --frames extends a run)")
        else:
            if "out" in args and not str(args["out"]).strip():
                raise ConfigError("--out is empty; name a run directory (default: runs/TASK)")
            cfg = config_from_flags(args)
            out = args.get("out") or os.path.join("runs", cfg.task)
        result = runner.train(cfg, out, resume="resume" in args, progress=args.get("progress", True),
                              devices=args.get("devices", "all"), overwrite=args.get("overwrite", False),
                              tensorboard=args.get("tensorboard", True),
                              ignore_disk_space=args.get("ignore_disk_space", False))
    except (ConfigError, rd.RunDirError, rd.CheckpointError) as err:  # nothing usable to run from
        return _failed(f"error: {err}", 2)
    except diskfull.WriteError as err:  # a full disk, an unwritable or vanished place: what, where, how to go on
        return _failed(f"error: {err}; {resume_advice(out, err)}", 2)
    except runner.TrainingError as err:
        return _failed(f"error: {err}", 1)
    except processes.Elsewhere as err:   # process 0 stopped the run before this one could start, or in a save
        return _failed(f"error: {err}", err.code)
    except processes.PeerLost as err:
        return _failed(f"error: {err}; the newest checkpoint (if any) is kept: continue with the same commands "
                       f"and --resume {out}", 1)
    except stopping.StopNow as stop:
        _leave_now(f"stopped at once by {stop}; the newest checkpoint (if any) is kept: continue with "
                   f"{python_command()} -m cibc_jax.train --resume {out}", stopping.exit_code(stop.signum))
    if result.stopped:
        if result.checkpoint:
            line = (f"stopped by {result.stopped} at frame {result.frames}; checkpoint {result.checkpoint}; continue "
                    f"with: {python_command()} -m cibc_jax.train --resume {result.out}")
        else:
            line = (f"stopped by {result.stopped} before the first chunk; nothing of this run was saved: run the "
                    f"same command again to start")
        import signal
        code = stopping.exit_code(int(getattr(signal, result.stopped)))
        if result.abandoned:   # the build or compile still runs in its thread
            _leave_now(line, code)
        print(line, file=sys.stderr)
        return code
    if result.already_complete:
        print(f"run {out} is already complete ({cfg.frames} frames); extend it with --resume {out} "
              f"--frames N (N > {cfg.frames})")
        return 0
    evals = [r for r in result.rows if r["kind"] == "eval"]
    if result.complete and evals:
        print(f"final eval return per seed: {evals[-1]['eval_return']}  (run directory: {result.out})")
    elif result.complete:
        print(f"run {result.out} was already complete")
    return 0


from cibc_jax.config import SACConfig  # noqa: E402,F401  (the names a user reaches for, with CIBCConfig and TrainConfig)
from cibc_jax.run import TrainingError, TrainResult, train  # noqa: E402,F401

if __name__ == "__main__":
    sys.exit(main())
