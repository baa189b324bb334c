"""Finishing a run: its result (`TrainResult`), the final artefacts (eval.gif, transfer.png), the
result of a stop before the first chunk, and the old run put back where an --overwrite ends before
its first checkpoint."""
from __future__ import annotations

import dataclasses
from typing import Callable

import jax.numpy as jnp
import numpy as np

from cibc_jax.config import TrainConfig
from cibc_jax.program import seeds
from cibc_jax.program.schedule import Schedule
from cibc_jax.run import artefacts, stopping
from cibc_jax.run import run_dir as rd


to_host = seeds.to_host   # device values -> numpy, every seed in every process


@dataclasses.dataclass
class TrainResult:
    out: str
    rows: list            # the rows this call logged
    stopped: str | None   # the signal that stopped the run early, if one did
    complete: bool        # every frame trained and every evaluation logged
    frames: int           # frames per seed trained so far
    checkpoint: str | None  # the newest checkpoint
    abandoned: bool = False  # stopped while building or compiling: that work still runs in a daemon thread
    already_complete: bool = False  # a resume of a run whose final checkpoint was already whole: nothing ran


def put_back(run: rd.RunDir, say: Callable[[str], None]) -> None:
    try:
        if run.has_whole_checkpoint():   # a save that ended while it removed the old run: the new one stands
            run.drop_aside()
            return
        run.put_back()
        say(f"note: this run ended before its first checkpoint; the run it was to replace is back in {run.path}")
    except (OSError, rd.RunDirError) as err:   # e.g. the file system went away under the run
        say(f"note: this run ended before its first checkpoint; the run it was to replace is kept in {run.aside} "
            f"({getattr(err, 'strerror', None) or err}); the next start with this --out puts it back")


def abandoned(run: rd.RunDir, schedule: Schedule, resume: bool, stop: stopping.StopRequests) -> TrainResult:
    """A stop before the first chunk: the build or compile is left to its thread; the newest
    checkpoint (a resumed run's) stays the place to go on from."""
    found = run.checkpoints() if resume and run.exists() else []
    iteration, checkpoint = found[-1] if found else (0, None)
    return TrainResult(out=run.path, rows=[], stopped=stop.name, complete=False,
                       frames=schedule.frames(iteration), checkpoint=checkpoint, abandoned=True)


def final_artefacts(cfg: TrainConfig, agent, env, carry, run: rd.RunDir) -> None:
    evals = to_host(carry.evals)
    pictures = hasattr(agent, "pictures")   # the optional picture hook (CIBC's transfer images)
    if pictures:   # gathered in every process (collectives), drawn by the one that writes
        first = seeds.first_seed(to_host(carry.agents), agent.shared_axes(carry.agents))
        obs = np.asarray(to_host(carry.env_state.obs))[:4]
    if not run.writes:
        return
    artefacts.video(run.file(rd.VIDEO), np.asarray(evals.video)[0], env.control_timestep * env.action_repeat)
    if not pictures:
        return
    columns = {name: np.asarray(image) for name, image in agent.pictures(first, jnp.asarray(obs)).items()}
    artefacts.transfer_grid(run.file(rd.TRANSFER), obs, columns)
