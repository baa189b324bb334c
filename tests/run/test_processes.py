"""One run over several processes (JAX's distributed runtime, two CPU processes on 127.0.0.1, two devices
each, 4 seeds): every seed's rows as in a one-process run of the same seeds, process 0 alone writing; one process
killed after the first checkpoint stops the other with one line within a bounded time; the same two
commands with --resume continue to the end. Bad flags are one line."""
import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from cibc_jax import train as cli
from cibc_jax.run import run_dir as rd
from paths import REPO, TESTS
from tiny import TIMINGS, TINY_FLAGS

# The SAC base (the smallest real program), 4 seeds, 32 iterations of 16 frames: warm-up to iteration
# 3, then 29 iterations of updates; a checkpoint every 256 frames (16 iterations), evaluations at 0 and 512.
_PAIRS = dict(zip(TINY_FLAGS[::2], TINY_FLAGS[1::2]))
for _cibc_only in ("--transfer-channels", "--transfer-every", "--encoder-adv-every"):
    del _PAIRS[_cibc_only]
_PAIRS.update({"--frames": "512", "--eval-every": "512", "--ckpt-every": "256", "--init-steps": "56",
               "--keep-checkpoints": "3", "--seeds": "4"})
FLAGS = [x for pair in _PAIRS.items() for x in pair] + ["--no-cibc", "--no-tensorboard", "--no-progress"]


def _env(devices: int = 1):
    """A process's environment: CPU, `devices` CPU devices of its own, the tests' helpers importable."""
    flags = os.environ.get("XLA_FLAGS", "") + (f" --xla_force_host_platform_device_count={devices}" if devices > 1 else "")
    return dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=flags.strip(),
                PYTHONPATH=os.pathsep.join([TESTS, REPO, os.environ.get("PYTHONPATH", "")]))


def _port() -> int:
    with socket.create_server(("127.0.0.1", 0)) as s:
        return s.getsockname()[1]


def _start(args, process_id, port, n=2):
    return subprocess.Popen([sys.executable, "-m", "cibc_jax.train", *args, "--coordinator", f"127.0.0.1:{port}",
                             "--num-processes", str(n), "--process-id", str(process_id)],
                            env=_env(devices=2), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _rows(path):
    return sorted(({k: v for k, v in r.items() if k not in TIMINGS} for r in rd.read_rows(path)),
                  key=lambda r: (r["kind"], r.get("eval", -1), r["iteration"]))


# XLA:CPU of jax 0.11.2 segfaults compiling the chunk over the two processes' devices (as it does the forced
# 4-device program of tests/program/test_sharding.py); jax 0.10.2 compiles it: `make test-py311` runs it.
JAX_011_CPU = tuple(int(x) for x in __import__("jax").__version__.split(".")[:2]) >= (0, 11)


@pytest.mark.slow
@pytest.mark.skipif(JAX_011_CPU, reason="XLA:CPU of jax 0.11 segfaults compiling the program over several "
                                        "processes' devices; run by make test-py311")
def test_two_processes_train_the_seeds_of_one_and_a_killed_one_stops_the_other_and_resumes(tmp_path):
    single, double = str(tmp_path / "single"), str(tmp_path / "double")
    reference = subprocess.run([sys.executable, "-m", "cibc_jax.train", *FLAGS, "--out", single],
                               env=_env(), capture_output=True, text=True, timeout=900)
    assert reference.returncode == 0, reference.stderr[-3000:]

    # Two processes; process 1 killed once the first checkpoint (iteration 16) is written.
    port = _port()
    procs = [_start([*FLAGS, "--out", double], i, port) for i in (0, 1)]
    deadline = time.time() + 900
    while not rd.RunDir(double).checkpoints() and time.time() < deadline and procs[0].poll() is None:
        time.sleep(0.2)
    assert rd.RunDir(double).checkpoints(), procs[0].communicate()[1][-3000:]
    procs[1].send_signal(signal.SIGKILL)
    killed = time.time()
    out, err = procs[0].communicate(timeout=240)
    stopped_in = time.time() - killed
    procs[1].communicate()
    assert procs[0].returncode == 1, err[-3000:]
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "another process of this run stopped answering" in errors[0] and \
        f"--resume {double}" in errors[0], err[-3000:]
    assert "Traceback" not in err and "Check failure" not in err, err[-3000:]
    assert stopped_in < 120, stopped_in   # within the runtime's heartbeat (100 s), never a hang
    assert rd.RunDir(double).checkpoints()[-1][0] < 32   # it stopped part-way

    # The same two commands with --resume: process 0 finds the newest checkpoint, both continue to the end.
    port = _port()
    procs = [_start(["--resume", double, "--no-progress", "--no-tensorboard"], i, port) for i in (0, 1)]
    results = [p.communicate(timeout=900) for p in procs]
    for p, (out, err) in zip(procs, results):
        assert p.returncode == 0, err[-3000:]
    assert "final eval return per seed" in results[0][0]
    assert "resuming" in results[0][1] and not any(line.startswith(("resuming", "note")) for line in
                                                    results[1][1].splitlines())   # process 0 says it all

    # Process 0 wrote everything, once: the rows of both seeds, as the one-process run logged them.
    a, b = _rows(double), _rows(single)
    assert [r["kind"] for r in a] == [r["kind"] for r in b] and [r["iteration"] for r in a] == [r["iteration"] for r in b]
    for ra, rb in zip(a, b):
        assert set(ra) == set(rb)
        for key in set(ra) - {"kind"}:
            want = np.asarray(rb[key], float)
            if np.asarray(ra[key]).shape == () or ra[key] == rb[key]:
                assert ra[key] == rb[key], key
                continue
            # Each process runs the one-seed program; the one process runs both seeds in one program:
            # compiled apart, they round apart (as the sharding test's devices do), amplified by the updates.
            np.testing.assert_allclose(np.asarray(ra[key], float), want, rtol=2e-2,
                                       atol=max(1e-5, 2e-2 * float(np.max(np.abs(want)))), err_msg=key)
    train = [r for r in b if r["kind"] == "train"][-1]
    entropy = np.asarray(train["entropy"])   # the seeds differ beyond the tolerance: a swap would be caught
    assert np.ptp(entropy) > 0.1 * np.max(np.abs(entropy))
    assert sorted(os.listdir(double)) == sorted(os.listdir(single))
    assert json.load(open(os.path.join(double, rd.CONFIG))) == json.load(open(os.path.join(single, rd.CONFIG)))


def test_flags_for_several_processes_are_checked_in_one_line(capsys):
    for argv, message in ((["--coordinator", "127.0.0.1:1"], "need all of --coordinator"),
                          (["--coordinator", "nohost", "--num-processes", "2", "--process-id", "0"], "HOST:PORT"),
                          (["--coordinator", "127.0.0.1:1", "--num-processes", "2", "--process-id", "2"], "0..1"),
                          (["--distributed", "--process-id", "0"], "--distributed takes the processes")):
        assert cli.main([*TINY_FLAGS, "--out", "/nonexistent/x", *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: ") and message in err[0], err


class _Store:
    """The coordination service's key-value store, as the gate uses it (one dict for every 'process')."""

    def __init__(self):
        self.values = {}

    def key_value_set(self, key, value):
        assert key not in self.values, key   # each gate's key is set once
        self.values[key] = value

    def blocking_key_value_get(self, key, timeout_in_ms):
        assert timeout_in_ms >= 3600 * 1000   # a follower waits out process 0's build, restore or save
        return self.values[key]


def test_the_gate_carries_process_0s_outcome_and_config_digest(monkeypatch):
    """Process 0 opens each gate with its config's digest or fails it with its line and exit code; a
    follower with the same config passes, one given other flags stops with one line (a ConfigError),
    and one behind a failed gate raises process 0's line with its code."""
    from cibc_jax.config import ConfigError
    from cibc_jax.run import processes
    from tiny import TINY
    import dataclasses
    store = _Store()
    monkeypatch.setattr(processes, "_client", lambda: store)
    monkeypatch.setattr(processes, "several", lambda: True)
    monkeypatch.setattr(processes, "_gates", [0])

    def as_process(i):
        monkeypatch.setattr(processes, "index", lambda: i)
        monkeypatch.setattr(processes, "is_writer", lambda: i == 0)
        monkeypatch.setattr(processes, "_gates", [0])   # every process counts its own gates from the start

    same, other = processes.config_token(TINY), processes.config_token(dataclasses.replace(TINY, seed=7))
    assert same != other and same == processes.config_token(dataclasses.replace(TINY))
    as_process(0)
    processes.Gate(note=same).open()
    processes.Gate().fail(ConfigError("checkpoint x is unreadable"))
    as_process(1)
    processes.Gate(note=same).wait()   # the same config: passes
    with pytest.raises(processes.Elsewhere) as failed:
        processes.Gate().wait()
    assert failed.value.code == 2 and str(failed.value) == "checkpoint x is unreadable"
    as_process(1)
    with pytest.raises(ConfigError, match="process 1 was given another config than process 0"):
        processes.Gate(note=other).wait()
