"""Disk and file-system faults as one line (cibc_jax/diskfull.py), with nothing half-written left.

Faults made here by injection (an OSError of a full disk raised where orbax or a writer would);
the real ones (a small tmpfs, a read-only mount) are in tests/test_runner.py, on the tiny run.
"""
import errno
import json
import os

import numpy as np
import pytest

from cibc_jax import checkpoints, cli, diskfull, evaluate, runner
from cibc_jax import run_dir as rd
from cibc_jax.config import ConfigError
from tiny import TINY

ORBAX_NO_SPACE = ("RESOURCE_EXHAUSTED: Error writing local file \"/r/ocdbt.process_0/d/abc\": [OS error: "
                  "No space left on device] [source locations='tensorstore/kvstore/file/file_key_value_store.cc']")


def test_faults_are_found_in_any_layer_of_the_chain():
    assert diskfull.fault_of(OSError(errno.ENOSPC, "No space left on device")) == errno.ENOSPC
    assert diskfull.fault_of(ValueError(ORBAX_NO_SPACE)) == errno.ENOSPC          # orbax's wrapping
    try:
        try:
            raise OSError(errno.EROFS, "Read-only file system")
        except OSError as inner:
            raise RuntimeError("saving failed") from inner
    except RuntimeError as outer:
        assert diskfull.fault_of(outer) == errno.EROFS
    assert diskfull.fault_of(ValueError("shapes differ")) is None
    assert diskfull.fault_of(OSError(errno.ENOENT, "No such file")) is None
    assert diskfull.human(27.9e6) == "27.9 MB" and diskfull.human(3.2e9) == "3.2 GB" and diskfull.human(512) == "512 bytes"


def test_writing_says_what_where_and_the_room_left(monkeypatch, tmp_path):
    monkeypatch.setattr(diskfull, "free_bytes", lambda path: 700_000)
    with pytest.raises(diskfull.WriteError) as err:
        with diskfull.writing("a checkpoint", str(tmp_path), needed=27_900_000):
            raise ValueError(ORBAX_NO_SPACE)
    assert str(err.value) == f"disk full writing a checkpoint in {tmp_path} (needs about 27.9 MB, 700.0 kB free)"
    assert err.value.full and err.value.__cause__ is None and err.value.__suppress_context__
    with pytest.raises(diskfull.WriteError, match="cannot write curve.png in .*: Read-only file system"):
        with diskfull.writing("curve.png", str(tmp_path)):
            raise OSError(errno.EROFS, "Read-only file system")
    with pytest.raises(KeyError):   # anything else passes through untouched
        with diskfull.writing("curve.png", str(tmp_path)):
            raise KeyError("x")


def test_a_save_that_fills_the_disk_leaves_no_partial_folder_and_no_noise(monkeypatch, tmp_path, capsys):
    import logging
    import sys

    import orbax.checkpoint as ocp
    # A failed save quiets orbax's later reports for the rest of the process: only for this test here.
    monkeypatch.setattr(sys, "unraisablehook", sys.unraisablehook)
    asyncio_log = logging.getLogger("asyncio")
    monkeypatch.setattr(asyncio_log, "level", asyncio_log.level)
    directory = str(tmp_path / "checkpoints")
    tree = {"w": np.arange(6.0, dtype=np.float32)}
    first = checkpoints.save(directory, tree, 32, {"frames": 512}, keep=2)

    def full(self, path, *args, **kwargs):   # as orbax fails: part of the data written, then TensorStore's status
        os.makedirs(str(path) + ".orbax-checkpoint-tmp-1", exist_ok=True)
        open(os.path.join(str(path) + ".orbax-checkpoint-tmp-1", "d"), "w").write("partial")
        print("Traceback (most recent call last): ... RuntimeError: Event loop is closed", file=__import__("sys").stderr)
        raise ValueError(ORBAX_NO_SPACE)
    monkeypatch.setattr(ocp.StandardCheckpointer, "save", full)
    with pytest.raises(diskfull.WriteError, match=r"disk full writing a checkpoint in .*checkpoints \(needs about 24 bytes"):
        checkpoints.save(directory, tree, 64, {"frames": 1024}, keep=2)
    assert sorted(os.listdir(directory)) == ["iter_000000032"]          # the intact one, nothing else
    assert checkpoints.listing(directory) == [(32, first)]
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err and "Event loop" not in captured.err


def test_what_interrupted_saves_leave_resolves_to_the_newest_whole_copy(tmp_path):
    """Unfinished folders go; an .old with no iter_N is restored, not deleted (checkpoint_files)."""
    directory = tmp_path / "checkpoints"
    for name in ("iter_000000032", "iter_000000064.tmp", "iter_000000064.tmp.orbax-checkpoint-tmp-9",
                 "iter_000000096.old", "iter_000000032.unreadable"):
        (directory / name).mkdir(parents=True)
    lines = checkpoints.recover_interrupted(str(directory))
    assert lines == ["iteration 64: no whole copy; removed iter_000000064.tmp.orbax-checkpoint-tmp-9, "
                     "iter_000000064.tmp (unfinished)",
                     "iteration 96: kept its previous save (.old) as iter_000000096"]
    assert sorted(os.listdir(directory)) == ["iter_000000032", "iter_000000032.unreadable", "iter_000000096"]
    assert checkpoints.recover_interrupted(str(directory)) == []


def test_too_little_room_for_the_checkpoints_is_one_line_before_anything_is_written(monkeypatch, tmp_path):
    from cibc_jax import envs
    from cibc_jax.agent import make_agent
    run = rd.RunDir(str(tmp_path / "run"))
    env = envs.make(TINY.task, **TINY.env_kwargs())
    schedule = runner.make_schedule(TINY)
    monkeypatch.setattr(diskfull, "free_bytes", lambda path: 5_000_000)
    used = runner.seeds.resolve_devices("all", TINY.seeds)
    with pytest.raises(ConfigError) as err:
        runner.checkpoint_room(TINY, make_agent(TINY), env, run, schedule, used)
    line = str(err.value)
    assert line.startswith("checkpoints: up to 27.9 MB each (full replay buffers), keeping 2; 5.0 MB free under")
    assert "may need 83.6 MB more" in line and "--ignore-disk-space" in line and "\n" not in line
    assert runner.checkpoint_room(TINY, make_agent(TINY), env, run, schedule, used, ignore_disk_space=True) == \
        line.split(": the checkpoints")[0]
    assert not os.path.exists(run.path)
    args = vars(cli.build_parser().parse_args(["--ignore-disk-space"]))
    assert args["ignore_disk_space"] and cli.config_from_flags(args) == cli.config_from_flags({})


def test_resume_advice_names_the_newest_intact_checkpoint(tmp_path):
    out = tmp_path / "run"
    (out / "checkpoints" / "iter_000000064").mkdir(parents=True)
    (out / "checkpoints" / "iter_000000032").mkdir(parents=True)
    full = diskfull.WriteError("x", what="a checkpoint", directory=str(out), full=True)
    advice = cli.resume_advice(str(out), full)
    assert advice.startswith(f"the newest intact checkpoint is {out}/checkpoints/iter_000000064: free space")
    assert advice.endswith(f"-m cibc_jax.train --resume {out}")
    tb = diskfull.WriteError("x", what="TensorBoard events", directory=str(out), full=False)
    assert "make it writable (or pass --no-tensorboard)" in cli.resume_advice(str(tmp_path / "none"), tb)
    assert "no checkpoint was written yet" in cli.resume_advice(str(tmp_path / "none"), tb)


def test_evaluate_refuses_an_unwritable_run_directory_before_running(monkeypatch, tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / rd.CONFIG).write_text(json.dumps(TINY.to_dict()))
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda path, mode: False if str(path) == str(out) else real_access(path, mode))
    assert evaluate.main([str(out), "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert err.strip() == (f"error: cannot write the evaluation's record in {out}: the run directory is read-only; "
                           "pass --out DIR to write it elsewhere")


def test_rows_and_tensorboard_events_on_a_full_disk_are_write_errors(monkeypatch, tmp_path, capsys):
    import time

    from cibc_jax import rows as metric_rows
    from cibc_jax import tensorboard as tb
    run = rd.RunDir(str(tmp_path / "run"))
    os.makedirs(run.path)

    def no_room(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(metric_rows, "append", no_room)
    with pytest.raises(diskfull.WriteError, match=r"disk full writing the metric rows \(metrics.jsonl\) in "):
        run.append_rows([{"kind": "train", "frames": 1}])
    # tensorboardX writes from its own thread: the failure there comes back in ours, as one error.
    from tensorboardX import record_writer
    events = tb.EventWriter(run.path, seeds=1)
    monkeypatch.setattr(record_writer.RecordWriter, "write", no_room)
    row = {"kind": "train", "frames": 1024, "critic_loss": [1.0]}
    events.rows([row])
    for _ in range(100):   # the writer thread takes the event off its queue
        if events.failure is not None:
            break
        time.sleep(0.05)
    with pytest.raises(diskfull.WriteError, match="disk full writing TensorBoard events in"):
        with diskfull.writing("TensorBoard events", os.path.join(run.path, "tb")):
            events.rows([row])
    events.close()
    assert "Traceback" not in capsys.readouterr().err
