"""The host side of a run: the driver (`driver.train`: prepare, drive chunks, finish), the run
directory (`run_dir`: config, lock, `--overwrite`'s replacement in `replacing` and `dir_lock`),
its rows (`rows`), checkpoints (`checkpoints`: format and restore; `checkpoint_files`: sizes, CRC-32,
interrupted saves; `checkpoint_size`: the estimate; `orbax_reports`: orbax's own reports), disk
faults (`diskfull`), what survives a power cut (`durable`), signals (`stopping`), the clock and bar
(`timeleft`), TensorBoard (`tensorboard`), extension (`extend`), pictures (`artefacts`) and the
agents of a run's checkpoint (`restore`).

May import: `config`, `envs`, `agent`, `program`, `probing` (the probe beside the evaluations).
Never a command (`train`, `evaluate`, `probe`, `command_line`).
"""


def __getattr__(name):
    """`cibc_jax.run.train` (and its result and error types), the library's entry point, imported when
    first asked for: the run's light modules (`durable`, `dir_lock`, ...) load without the driver."""
    if name in ("train", "TrainResult", "TrainingError"):
        from cibc_jax.run import driver
        return getattr(driver, name)
    raise AttributeError(f"module 'cibc_jax.run' has no attribute {name!r}")
