"""`python -m cibc_jax.train`: flags built from the config dataclasses, and the only place that exits.

Every `TrainConfig` and `AgentConfig` field is a flag (`--batch-size`, `--critic-lr`, booleans
as `--style/--no-style`); defaults and help come from the dataclasses. Library errors are
typed exceptions; here each becomes one `error:` line and an exit code (2: bad input,
1: training failed, 128 + N: stopped by signal N).
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import typing

from cibc_jax import run_dir as rd
from cibc_jax.config import AgentConfig, ConfigError, TrainConfig, differences

_RUN_FLAGS = ("out", "resume", "overwrite", "devices", "progress", "size", "bf16")


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _style_alpha(text: str):
    if text == "uniform":
        return text
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'uniform' or a number in (0, 1], got {text!r}") from None


def _add_fields(group, klass) -> None:
    hints = typing.get_type_hints(klass)
    for field in dataclasses.fields(klass):
        if field.name == "agent":
            continue
        default = field.default if field.default is not dataclasses.MISSING else field.default_factory()
        text = f"{field.metadata.get('help', '')} (default: {default})"
        kwargs = dict(dest=field.name, help=text)
        hint = hints[field.name]
        if field.name == "task":
            from cibc_jax.envs.tasks import TASKS
            kwargs.update(choices=TASKS, metavar="TASK")
            kwargs["help"] = f"one of: {', '.join(TASKS)} (default: {default})"
        elif field.name == "style_alpha":
            kwargs["type"] = _style_alpha
        elif typing.get_origin(hint) is typing.Literal:
            kwargs["choices"] = typing.get_args(hint)
        elif isinstance(default, bool):
            kwargs["action"] = argparse.BooleanOptionalAction
        else:
            kwargs["type"] = type(default)
        group.add_argument(_flag(field.name), **kwargs)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m cibc_jax.train", argument_default=argparse.SUPPRESS,
        description="Train CIBC on a DeepMind Control task from pixels, entirely on the accelerator.",
        epilog="Ctrl-C (or SIGTERM) stops after the chunk in flight and writes a checkpoint; a second one "
               "stops at once. Continue a run with --resume DIR.")
    run = p.add_argument_group("run")
    run.add_argument("--out", help="run directory (default: runs/TASK)")
    run.add_argument("--resume", metavar="DIR", help="continue the run in DIR (its config.json is the config)")
    run.add_argument("--overwrite", action="store_true", help="replace the run in --out")
    run.add_argument("--devices", help="'all' (default: the most devices that divide --seeds) or a count")
    run.add_argument("--progress", action=argparse.BooleanOptionalAction, help="progress bar (default: on)")
    run.add_argument("--size", type=int, help="image height and width (sets --height and --width)")
    run.add_argument("--bf16", action="store_true", help="same as --compute-dtype bfloat16")
    _add_fields(p.add_argument_group("training (TrainConfig)"), TrainConfig)
    _add_fields(p.add_argument_group("agent (AgentConfig)"), AgentConfig)
    return p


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
    base = base or TrainConfig(**{k: v for k, v in given.items() if k == "task"})
    agent_names = {f.name for f in dataclasses.fields(AgentConfig)}
    agent = dataclasses.replace(base.agent, **{k: v for k, v in given.items() if k in agent_names})
    return dataclasses.replace(base, agent=agent, **{k: v for k, v in given.items() if k not in agent_names})


def main(argv=None) -> int:
    from cibc_jax import runner, stopping

    parser = build_parser()
    args = vars(parser.parse_args(argv))
    try:
        if "resume" in args:
            out = args["resume"]
            saved = rd.RunDir(out).read_config()
            cfg = config_from_flags(args, base=saved)
            diff = differences(saved, cfg)
            if diff:
                raise ConfigError(f"--resume keeps the run's config ({out}/{rd.CONFIG}); these flags change it: "
                                  + "; ".join(diff))
        else:
            cfg = config_from_flags(args)
            out = args.get("out") or os.path.join("runs", cfg.task)
        result = runner.train(cfg, out, resume="resume" in args, progress=args.get("progress", True),
                              devices=args.get("devices", "all"), overwrite=args.get("overwrite", False))
    except (ConfigError, rd.RunDirError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except (rd.CheckpointError, runner.TrainingError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    except stopping.StopNow as stop:
        print(f"stopped at once by {stop}; the newest checkpoint (if any) is kept: continue with "
              f"python -m cibc_jax.train --resume {out}", file=sys.stderr)
        # Leave without interpreter teardown: a compile or chunk may still run in another thread,
        # and tearing XLA down under it aborts the process.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(stopping.exit_code(stop.signum))
    if result.stopped:
        if result.checkpoint:
            print(f"stopped by {result.stopped} at frame {result.frames}; checkpoint {result.checkpoint}; continue "
                  f"with: python -m cibc_jax.train --resume {result.out}", file=sys.stderr)
        else:
            print(f"stopped by {result.stopped} before the first chunk; nothing to resume: run the same command "
                  f"again to start (the directory {result.out} holds no checkpoint)", file=sys.stderr)
        import signal
        return stopping.exit_code(int(getattr(signal, result.stopped)))
    evals = [r for r in result.rows if r["kind"] == "eval"]
    if result.complete and evals:
        print(f"final eval return per seed: {evals[-1]['eval_return']}  (run directory: {result.out})")
    elif result.complete:
        print(f"run {result.out} was already complete")
    return 0
