"""Disk and file-system faults as one line (cibc_jax/diskfull.py), with nothing half-written left.

Faults made here by injection (an OSError of a full disk raised where orbax or a writer would);
the real ones (a small tmpfs, a read-only mount) are in tests/test_runner.py, on the tiny run.
"""
import errno
import json
import os

import pytest

from cibc_jax.run import checkpoints, diskfull, driver as runner

from cibc_jax.run import prepare
from cibc_jax import evaluate
from cibc_jax import train as cli
from cibc_jax.run import run_dir as rd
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


# Run in its own process: it changes orbax's save and the process's hooks are what it checks.
FAILED_SAVE = r"""
import asyncio, errno, gc, logging, os, sys, threading
import numpy as np
import orbax.checkpoint as ocp
from cibc_jax.run import checkpoints, diskfull, orbax_reports

NO_SPACE = %r
directory = sys.argv[1]
tree = {"w": np.arange(6.0, dtype=np.float32)}
checkpoints.save(directory, tree, 32, {"frames": 512}, keep=2)
hooks = (sys.excepthook, threading.excepthook, sys.unraisablehook)
levels = {n: logging.getLogger(n).level for n in ("absl", "orbax", "asyncio")}

def in_orbax(source, where=os.path.join(orbax_reports.source_dirs()[0], "checkpoint", "fake.py")):
    # a function whose code lives in orbax's package folder, as its workers' and loggers' do
    namespace = {"NO_SPACE": NO_SPACE, "logging": logging}
    exec(compile(source, where, "exec"), namespace)
    return namespace["f"]

def orbax_error():
    try:
        in_orbax("def f():\n    raise ValueError(NO_SPACE)\n")()
    except ValueError as err:
        return err

def full(self, path, *args, **kwargs):   # orbax's reports of the fault, then TensorStore's status
    os.makedirs(str(path) + ".orbax-checkpoint-tmp-1", exist_ok=True)
    open(os.path.join(str(path) + ".orbax-checkpoint-tmp-1", "d"), "w").write("partial")
    in_orbax("def f():\n    logging.getLogger('absl').error('orbax: writing failed at length')\n")()
    worker = threading.Thread(target=lambda: (_ for _ in ()).throw(orbax_error()))
    worker.start(); worker.join()
    def callback_into_a_closed_loop():   # as TensorStore's threads do, printing with PyErr_Print
        loop = asyncio.new_event_loop(); loop.close()
        try:
            loop.call_soon_threadsafe(print)
        except RuntimeError:
            sys.excepthook(*sys.exc_info())
    callback = threading.Thread(target=callback_into_a_closed_loop)
    callback.start(); callback.join()
    print("another thread's output during the save", flush=True)
    other = threading.Thread(target=lambda: logging.getLogger("absl").error("another absl user during the save"))
    other.start(); other.join()
    # a user's file whose path merely names orbax is not orbax's
    in_orbax("def f():\n    logging.getLogger('absl').error('a user of orbax_stuff during the save')\n",
             "/home/me/orbax_stuff/train.py")()
    # one of its background writes failed and nobody retrieved it (its gather stopped first); the
    # task outlives the save in the failure's traceback, so it is collected after the block ends
    loop = asyncio.new_event_loop()
    write = loop.create_task(in_orbax("async def f():\n    raise OSError('a background write failed')\n")())
    loop.run_until_complete(asyncio.sleep(0))
    loop.close()
    error = orbax_error()
    error.write = write
    raise error
ocp.StandardCheckpointer.save = full
try:
    checkpoints.save(directory, tree, 64, {"frames": 1024}, keep=2)
except diskfull.WriteError as err:
    print("line:", err, flush=True)
print("listing:", sorted(os.listdir(directory)), flush=True)
print("hooks back:", (sys.excepthook, threading.excepthook, sys.unraisablehook) == hooks and not orbax_reports.installed()
      and {n: logging.getLogger(n).level for n in levels} == levels
      and not any(logging.getLogger(n).filters for n in orbax_reports.FILTERED_LOGGERS), flush=True)
# After the save nothing is filtered: an error whose traceback runs through orbax is said in full,
# and so is anything else.
sys.excepthook(type(orbax_error()), orbax_error(), orbax_error().__traceback__)
threading.Thread(target=lambda: 1 / 0, name="unrelated").start()
async def unrelated():
    raise KeyError("an unrelated task")
loop = asyncio.new_event_loop()
loop.set_exception_handler(None)
task = loop.create_task(unrelated())
loop.run_until_complete(asyncio.sleep(0))
del task
gc.collect()
logging.getLogger("asyncio").error("an unrelated asyncio error")
""" % ORBAX_NO_SPACE


def test_a_failed_save_leaves_no_partial_folder_and_quiets_orbax_alone_while_it_runs(tmp_path):
    """A save that fills the disk: one line, the intact checkpoint and nothing else left; orbax's
    own reports during it (absl records of its files, its threads, a callback into a closed loop)
    dropped; another thread's output and another absl user's error still reach the terminal. After
    the save every hook, logger level and filter is as it was: an error from orbax's code, an
    unrelated thread's exception and unrelated asyncio errors are said in full."""
    import subprocess
    import sys
    directory = str(tmp_path / "checkpoints")
    proc = subprocess.run([sys.executable, "-c", FAILED_SAVE, directory], capture_output=True, text=True,
                          timeout=300, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    out, err = proc.stdout, proc.stderr
    assert "line: disk full writing a checkpoint in " in out and "(needs about 24 bytes" in out
    assert "listing: ['iter_000000032']" in out and "hooks back: True" in out
    assert "another thread's output during the save" in out and "another absl user during the save" in err
    assert "a user of orbax_stuff during the save" in err
    assert "writing failed at length" not in err and "Event loop is closed" not in err, err
    assert "a background write failed" not in err and err.count("never retrieved") == 1, err   # the unrelated task's
    assert err.count("ValueError: RESOURCE_EXHAUSTED") == 1, err   # the one raised after the save, in full
    assert "ZeroDivisionError" in err and "KeyError: 'an unrelated task'" in err and "an unrelated asyncio error" in err


# A real full disk: orbax's writes of many arrays fail part-way, leaving TensorStore operations in
# flight whose completions call into orbax's closed event loop after the save has returned.
REAL_FULL_DISK = r"""
import os, sys, threading, gc, numpy as np
from cibc_jax.run import checkpoints, diskfull, orbax_reports
tree = {f"a{i}": np.random.default_rng(i).random(100_000).astype(np.float32) for i in range(100)}
try:
    checkpoints.save(sys.argv[1], tree, 32, {}, keep=2)
except diskfull.WriteError as err:
    print("line:", err, flush=True)
print("hooks back:", sys.excepthook is sys.__excepthook__ and threading.excepthook is threading.__excepthook__
      and not orbax_reports.installed(), flush=True)
checkpoints.save(sys.argv[2], {"w": np.zeros(10, np.float32)}, 1, {}, keep=1)   # TensorStore works on meanwhile
gc.collect()
print("listing:", os.listdir(sys.argv[1]), flush=True)
"""


def test_a_real_full_disk_reports_once_and_nothing_later(tmp_path):
    import subprocess
    import sys
    disk = tmp_path / "disk"
    disk.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(disk)],
                                           capture_output=True).returncode != 0:
        pytest.skip("mounting a tmpfs needs root (CI runs as root)")
    try:
        proc = subprocess.run([sys.executable, "-c", REAL_FULL_DISK, str(disk / "checkpoints"), str(tmp_path / "other")],
                              capture_output=True, text=True, timeout=300, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "line: disk full writing a checkpoint in " in proc.stdout and "hooks back: True" in proc.stdout
    assert "listing: []" in proc.stdout
    assert proc.stderr == "", proc.stderr[-3000:]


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
    schedule = prepare.make_schedule(TINY)
    monkeypatch.setattr(diskfull, "free_bytes", lambda path: 5_000_000)
    used = prepare.seeds.resolve_devices("all", TINY.seeds)
    with pytest.raises(ConfigError) as err:
        prepare.checkpoint_room(TINY, make_agent(TINY), env, run, schedule, used)
    line = str(err.value)
    assert line.startswith("checkpoints: about 13.7 MB each (compressed; the replay buffers as full as the run leaves "
                           "them), keeping 2; 5.0 MB free under")
    assert "may need 41.2 MB more" in line and "--ignore-disk-space" in line and "\n" not in line
    assert prepare.checkpoint_room(TINY, make_agent(TINY), env, run, schedule, used, ignore_disk_space=True) == \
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

    from cibc_jax.run import rows as metric_rows
    from cibc_jax.run import tensorboard as tb
    run = rd.RunDir(str(tmp_path / "run"))
    os.makedirs(run.path)

    def no_room(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(metric_rows, "append", no_room)
    with pytest.raises(diskfull.WriteError, match=r"disk full writing the metric rows \(metrics.jsonl\) in "):
        run.append_rows([{"kind": "train", "frames": 1}])
    # tensorboardX writes from its own thread: the failure there comes back in ours, as one error.
    import threading

    from tensorboardX import record_writer
    hook = threading.excepthook
    events = tb.EventWriter(run.path, seeds=1)
    assert not os.path.exists(os.path.join(run.path, "tb"))    # no event file before the first event
    events.rows([{"kind": "train", "frames": 512, "critic_loss": [2.0]}])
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
    assert threading.excepthook is hook          # nothing process-wide changed


def test_a_refused_overwrite_leaves_the_old_run_byte_identical(monkeypatch, tmp_path):
    """--overwrite removes the old run only once every check has passed: a run refused for want of
    space leaves every file of the run it was to replace as it was."""
    import hashlib
    out = tmp_path / "run"
    (out / rd.CHECKPOINTS / "iter_000000032").mkdir(parents=True)
    (out / rd.CHECKPOINTS / "iter_000000032" / "d").write_bytes(os.urandom(4096))
    (out / rd.CONFIG).write_text(json.dumps(TINY.to_dict()))
    (out / rd.METRICS).write_text('{"kind": "eval", "frames": 1024}\n')

    def snapshot():   # the run's files (its lock file is the directory's: taken before the build, never removed)
        return {os.path.relpath(os.path.join(here, f), out): hashlib.sha256(open(os.path.join(here, f), "rb").read())
                .hexdigest() for here, _, files in os.walk(out) for f in files if f != rd.LOCK}
    before = snapshot()
    monkeypatch.setattr(diskfull, "free_bytes", lambda path: 5_000_000)
    with pytest.raises(ConfigError, match="may need"):
        runner.train(TINY, str(out), overwrite=True, progress=False, say=lambda m: None)
    assert snapshot() == before


def test_a_missing_file_elsewhere_is_not_a_vanished_run(tmp_path):
    """A FileNotFoundError of some other path while writing into a run whose tb/ does not exist yet
    is the error itself, not 'the directory is gone'."""
    run = tmp_path / "run"
    run.mkdir()
    with pytest.raises(FileNotFoundError):
        with diskfull.writing("TensorBoard events", str(run / "tb"), root=str(run)):
            raise FileNotFoundError(errno.ENOENT, "No such file or directory", "/usr/share/fonts/x.ttf")
    import shutil
    shutil.rmtree(run)
    with pytest.raises(diskfull.WriteError, match="the directory is gone"):
        with diskfull.writing("TensorBoard events", str(run / "tb"), root=str(run)):
            raise FileNotFoundError(errno.ENOENT, "No such file or directory", str(run / "tb" / "events"))


def test_a_failure_inside_contained_leaves_other_loops_alone_and_propagates_as_it_is():
    import asyncio
    import weakref

    from cibc_jax.run import orbax_reports

    class Thing:
        pass
    dead = weakref.proxy(Thing())   # a dead proxy in the heap: isinstance on it raises
    loop = asyncio.new_event_loop()
    pending = loop.create_future()
    loop.close()
    with pytest.raises(KeyError, match="mine"):
        with orbax_reports.contained():
            raise KeyError("mine")
    assert "call_soon_threadsafe" not in vars(loop) and not orbax_reports.installed()
    assert pending is not None and dead is not None
