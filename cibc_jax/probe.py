"""`python -m cibc_jax.probe RUN_DIR [RUN_DIR ...]`: how far colour moves an agent's layers, against how far content does.

CIBC's thesis is that pixel encoders in RL lean on style (texture, colour) rather than content (the
agent's shape and pose), and that CIBC lowers the lean. This probe measures it, from checkpoints of
any agent, on a CPU or a GPU, at the layers that matter (`Agent.probe_layers`): the conv features,
the representation the losses act on (G_f for SAC and CIBC, the critic's trunk for DrQ-v2, the
projection for CURL), the policy's mean action and the critics' Q of it, beside the raw pixels as
the reference scale.

- states: `--states` physics states per run (default 512, over its seeds) along each run's own
  deterministic policies in default colours, `--episodes` episodes per seed (probe_states); the
  runs' states are pooled, and every encoder of every run (each seed, trained, and initial: the
  run's own frame-0 agents) is measured on the same pooled states;
- style changes: the states of a quarter of each seed's episodes rendered again, from the same
  physics, under 8 DMC-GB settings of `--colors`, and 32 of them under all `--settings`: only the
  pixels change; content changes: pairs of different states in default colours.

Figures per layer (probe_stats): the style sensitivity (mean squared distance under a colour change
over that under a change of state, both recorded), the denoising factor of Luo et al. (2025), and at
the conv and representation layers the content R² (to the physics state, on held-out episodes in
default and shifted colours) and the style R² (to the setting's colours, on held-out settings). Per
run: the mean over seeds with a 95% bootstrap interval over seeds and settings, trained and initial
and their difference paired by seed; with several runs, each pair's difference on the common states.
Each run's `probe_<frames>.json` (or under `--out DIR`) names the commit of the probe's code.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time

import numpy as np

from cibc_jax import _startup  # noqa: F401  (sets MUJOCO_GL before mujoco loads)

from cibc_jax.probing.measure import measure, paired, per_seed_figures, summarise
from cibc_jax.probing.states import ProbeSettings, probe_env_kwargs  # noqa: F401 (re-exported)
from cibc_jax.probing.stats import FIGURES
from cibc_jax.probing.training import TrainingProbe  # noqa: F401 (re-exported)

LABELS = {"style_sensitivity": "style sensitivity", "denoising_factor": "denoising factor",
          "content_r2_default": "content R² (default colours)", "content_r2_shifted": "content R² (shifted)",
          "style_r2": "style R² (held-out settings)"}


def code_commit() -> str:
    """The commit of this package's code (`+dirty` where its files differ from it); outside git the one
    `CIBC_CODE_COMMIT` or `SLOT_COMMIT` names (a copy of a commit's tree, as on a GPU slot), else
    'unknown'."""
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        head = subprocess.run(["git", "-C", here, "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              timeout=10)
        if head.returncode == 0:
            dirty = subprocess.run(["git", "-C", here, "status", "--porcelain", "--", here], capture_output=True,
                                   text=True, timeout=10).stdout.strip()
            return head.stdout.strip() + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        pass
    return os.environ.get("CIBC_CODE_COMMIT") or os.environ.get("SLOT_COMMIT") or "unknown"


# ------------------------------------------------------------------------------------ the command

def load_source(run_path: str, frames: int | None, say) -> dict:
    """A run's config, agent, trained agents (its checkpoint at `frames`, default the newest intact one)
    and initial agents (the run's own frame-0 agents, from its config's seed)."""
    import jax
    import jax.numpy as jnp

    from cibc_jax.program import carry
    from cibc_jax import envs
    from cibc_jax.run import run_dir as rd
    from cibc_jax.agent import make_agent
    from cibc_jax.run.restore import restore_agents
    from cibc_jax.program.schedule import make_schedule

    run = rd.RunDir(run_path)
    for line in run.recover_when_idle():   # what a kill left (a save, an --overwrite), as a start would
        say(f"note: {line}")
    if not os.path.isfile(run.file(rd.CONFIG)):
        raise rd.RunDirError(f"{run_path} has no config.json; is it a run directory?")
    cfg = run.read_config()
    agent = make_agent(cfg)
    if not hasattr(agent, "probe_layers"):
        raise TypeError(f"{type(agent).__name__} has no probe_layers(state, obs): nothing to probe")
    env = envs.make(cfg.task, **cfg.env_kwargs(training=False))
    agents, iteration = restore_agents(run, cfg, agent, env, frames, say)
    initial = jax.jit(lambda: carry.initial_agents(agent, env, cfg.seeds, cfg.seed))()
    return {"run": run, "cfg": cfg, "agent": agent, "agents": jax.tree.map(jnp.asarray, agents), "initial": initial,
            "iteration": int(iteration), "frames": int(make_schedule(cfg).frames(iteration))}


def _check_comparable(sources: list[dict]) -> None:
    from cibc_jax.config import ConfigError
    first = sources[0]["cfg"]
    for s in sources[1:]:
        c = s["cfg"]
        mine = (c.task, c.height, c.width, c.frame_stack, c.resolved_action_repeat)
        theirs = (first.task, first.height, first.width, first.frame_stack, first.resolved_action_repeat)
        if mine != theirs:
            raise ConfigError(f"runs probed together must share task, image size, frame stack and action repeat: "
                              f"{s['run'].path} has {mine}, {sources[0]['run'].path} {theirs}")


def probe_runs(run_paths: list[str], frames: int | None = None, settings: ProbeSettings = ProbeSettings(),
               out: str | None = None, say=print) -> list[dict]:
    """Probe each run's checkpoint at `frames` (default: its newest intact one) on the runs' pooled
    states; write each run's probe_<frames>.json; returns their records."""
    from cibc_jax.run import diskfull

    sources = [load_source(p, frames, say) for p in run_paths]
    _check_comparable(sources)
    started = time.perf_counter()
    described, measured = measure(sources, settings)
    rng = np.random.default_rng(settings.seed)
    commit, records = code_commit(), []
    for i, (source, records_i) in enumerate(zip(sources, measured)):
        cfg = source["cfg"]
        record = {"run": source["run"].path, "task": cfg.task, "agent": cfg.agent_name,
                  "cibc": None if cfg.cibc is None else {"style": cfg.cibc.style, "content": cfg.cibc.content},
                  "train_colors": cfg.train_colors, "frames": source["frames"], "iteration": source["iteration"],
                  **dataclasses.asdict(settings), "probe_commit": commit, "pooled": described,
                  "states_from": [s["run"].path for s in sources],
                  "per_seed": {kind: per_seed_figures(r) for kind, r in records_i.items()},
                  "summary": summarise(records_i, rng),
                  # Each other run by its folder's name and what it is (a record moved elsewhere is still found).
                  "paired": [{"run": sources[j]["run"].path,
                              "name": os.path.basename(os.path.normpath(sources[j]["run"].path)),
                              "agent": sources[j]["cfg"].agent_name, "train_colors": sources[j]["cfg"].train_colors,
                              "cibc": sources[j]["cfg"].cibc is not None, "frames": sources[j]["frames"],
                              "layers": paired(records_i["trained"], measured[j]["trained"], rng)}
                             for j in range(len(sources)) if j != i],
                  "seconds": time.perf_counter() - started}
        target = out or source["run"].path
        with diskfull.writing("the probe's record", target):
            os.makedirs(target, exist_ok=True)
            # Several runs' records in one --out: the run's place in the command and its folder's name apart.
            name = f"probe_{record['frames']}.json" if not out or len(sources) == 1 else \
                f"probe_{record['frames']}_{i + 1}_{os.path.basename(os.path.normpath(source['run'].path))}.json"
            path = os.path.join(target, name)
            with open(path, "w") as f:
                json.dump(record, f, indent=1)
        record["written"] = path
        records.append(record)
    return records


def _cell(m: dict) -> str:
    if not np.isfinite(m["mean"]):
        return f"{'n/a':>24s}"
    return f"{m['mean']:8.3f} [{m['lo']:7.3f}, {m['hi']:7.3f}]"


def table(record: dict, layers=("pixels", "conv", "representation", "action", "q")) -> str:
    """The record's figures per layer: trained, initial and their difference, each with its interval."""
    head = (f"probe of {record['run']} ({record['task']}, {record['agent']}{' + CIBC' if record['cibc'] else ''}"
            f"{', trained in ' + record['train_colors'] + ' colours' if record.get('train_colors', 'none') != 'none' else ''})"
            f" at {record['frames']} frames: {record['pooled']['states']} pooled states of {len(record['states_from'])} "
            f"run(s), {record['settings']} {record['colors']} settings; mean [95% bootstrap over seeds and settings]")
    lines = [head]
    for layer in layers:
        if layer not in record["summary"]["trained"]:
            continue
        lines.append(f"  {layer}:{'':23s}{'trained':>24s}{'initial':>24s}{'trained - initial':>24s}")
        for name in FIGURES:
            t = record["summary"]["trained"][layer][name]
            if not np.isfinite(t["mean"]) and name not in ("style_sensitivity", "denoising_factor"):
                continue
            cells = [_cell(record["summary"][k][layer][name]) for k in ("trained", "initial", "trained_minus_initial")
                     if layer in record["summary"][k]]
            lines.append(f"    {LABELS[name]:28s}" + "".join(f"{c:>24s}" for c in cells))
    for other in record.get("paired", []):
        for layer in ("conv", "representation"):
            d = other["layers"].get(layer, {}).get("style_sensitivity")
            if d:
                lines.append(f"  minus {other['name']}: {layer} style sensitivity {_cell(d).strip()}")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    from cibc_jax.command_line import OneLineParser
    from cibc_jax.envs.colors import NAMES

    d = ProbeSettings()
    p = OneLineParser(prog="python -m cibc_jax.probe", description=__doc__.splitlines()[0],
                      formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("runs", nargs="+", metavar="RUN_DIR", help="run directories (config.json and checkpoints/); "
                                                              "several are probed on their pooled states")
    p.add_argument("--checkpoint", type=int, default=None, metavar="FRAMES",
                   help="probe the checkpoints taken at these frames per seed (default: each run's newest intact one)")
    p.add_argument("--states", type=int, default=d.states, help="physics states per run (over its seeds)")
    p.add_argument("--episodes", type=int, default=d.episodes, help="episodes per seed the states are drawn from")
    p.add_argument("--settings", type=int, default=d.settings, help="DMC-GB colour settings each state is rendered in")
    p.add_argument("--colors", choices=NAMES, default=d.colors, help="the DMC-GB set the settings come from")
    p.add_argument("--seed", type=int, default=d.seed, help="seed of the episodes, the states, the settings and the intervals")
    p.add_argument("--out", default=None, metavar="DIR", help="write the records here (default: each run's directory)")
    return p


def main(argv=None) -> int:
    from cibc_jax.run import diskfull
    from cibc_jax import xla_flags
    from cibc_jax.run import run_dir as rd
    from cibc_jax.config import ConfigError

    xla_flags.apply_gpu_defaults()
    args = build_parser().parse_args(argv)
    try:
        settings = ProbeSettings(args.states, args.episodes, args.settings, args.colors, args.seed)
        records = probe_runs(args.runs, args.checkpoint, settings, args.out, say=lambda m: print(m, file=sys.stderr))
    except (ConfigError, rd.RunDirError, rd.CheckpointError, diskfull.WriteError, TypeError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    for record in records:
        print(table(record))
        print(f"wrote {record['written']} ({record['seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
