"""`python -m cibc_jax.sweep`: the jobs a sweep file names, submitit's local executor (commands: done,
failed with the one line why, skipped when run again), and a real single-node SLURM (slurm-wlm and
munge, started here on 127.0.0.1) where two tiny runs complete and one requeued mid-run
(`scontrol requeue`) ends with the same rows as an uninterrupted one."""
import contextlib
import json
import os
import shutil
import socket
import subprocess
import sys
import time

import pytest
import submitit  # noqa: F401  (imported here, not under a test's capture: its logger keeps the stderr it finds)

from cibc_jax import sweep
from tiny import SMALL_FLAGS, as_logged


def _write(path, text):
    path.write_text(text)
    return str(path)


def test_a_sweep_file_names_its_runs_and_commands_and_bad_ones_are_one_line(tmp_path, capsys):
    good = _write(tmp_path / "s.toml", f"""
[sweep]
out = "{tmp_path / 'runs'}"
args = ["--frames", "2048"]
tasks = ["cartpole_balance", "walker_walk"]
seeds = [0, 1]
[sweep.variants]
full = []
base = ["--no-cibc"]
[[command]]
name = "hello"
argv = ["python", "-c", "print(1)"]
""")
    settings, jobs = sweep.load(good)
    runs = [j for j in jobs if j.kind == "run"]
    assert len(runs) == 2 * 2 * 2 and [j.name for j in jobs if j.kind == "command"] == ["hello"]
    first = next(j for j in runs if j.name == "walker_walk_base_seed1")
    assert first.argv == ("--task", "walker_walk", "--seed", "1", "--seeds", "1", "--frames", "2048", "--no-cibc")
    assert first.out == str(tmp_path / "runs" / "walker_walk_base_seed1")
    assert sweep.main([good, "--dry-run", "--executor", "local"]) == 0
    assert capsys.readouterr().out.count("job ") == 9 and not (tmp_path / "runs").exists()
    for text, message in (("[sweep]\ntasks = ['x']", "needs out"), ("[sweep]\nout = 'x'", "no job"),
                          ("[sweep]\nout = 'x'\n[[command]]\nname = 'a'", "needs a name and an argv"),
                          ("[sweep\n", "cannot read the sweep file")):
        assert sweep.main([_write(tmp_path / "bad.toml", text), "--dry-run"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: ") and message in err[0], err


def test_the_papers_figure_2_sweep_is_fifteen_tasks_ten_seeds_four_variants(capsys):
    from paths import EXPERIMENTS
    from cibc_jax.envs import TASKS
    path = os.path.join(EXPERIMENTS, "sweeps", "figure2.toml")
    settings, jobs = sweep.load(path)
    assert len(jobs) == 15 * 10 * 4 and all(j.kind == "run" for j in jobs)
    assert {j.argv[1] for j in jobs} <= set(TASKS) and settings["slurm"]["gpus_per_node"] == 1
    from cibc_jax import train
    for job in jobs[::10]:       # every task and variant's flags parse as the training command's
        train.build_parser().parse_args([*job.argv, "--out", job.out])
    assert sweep.main([path, "--dry-run", "--executor", "slurm"]) == 0
    assert capsys.readouterr().out.count("job ") == 600


def test_local_jobs_succeed_fail_in_one_line_and_are_skipped_when_done(tmp_path, capsys):
    path = _write(tmp_path / "s.toml", f"""
[sweep]
out = "{tmp_path / 'out'}"
[[command]]
name = "fine"
argv = ["{sys.executable}", "-c", "print('fine')"]
[[command]]
name = "broken"
argv = ["{sys.executable}", "-c", "import sys; print('working'); sys.stderr.write('a warning\\\\nerror: the input is bad\\\\n'); sys.exit(3)"]
""")
    assert sweep.main([path, "--executor", "local"]) == 1
    summary = json.loads((tmp_path / "out" / "sweep.json").read_text())
    states = {j["name"]: j for j in summary["jobs"]}
    assert states["fine"]["state"] == "done" and states["broken"]["state"] == "failed"
    assert states["broken"]["why"] == "exit 3: error: the input is bad"
    assert "broken: failed (exit 3: error: the input is bad)" in capsys.readouterr().out
    # Again: the finished command is skipped, the failed one runs again.
    assert sweep.main([path, "--executor", "local"]) == 1
    out = capsys.readouterr().out
    assert "skip fine: already finished" in out and "submitted broken" in out and "submitted fine" not in out


# ------------------------------------------------------------------------------------ a real SLURM


@contextlib.contextmanager
def _slurm(where):
    """A single-node SLURM (slurmctld and slurmd on this machine, munge for auth) under `where`."""
    needed = ("slurmctld", "slurmd", "sbatch", "scontrol", "munged")
    if os.geteuid() != 0 or not all(shutil.which(n) for n in needed):
        pytest.skip("a single-node SLURM needs root and slurm-wlm/munge installed (.ci/run installs them)")
    host = socket.gethostname().split(".")[0]
    for d in ("state", "spool"):
        os.makedirs(where / d, exist_ok=True)
    ports = [s.getsockname()[1] for s in (socket.create_server(("127.0.0.1", 0)), socket.create_server(("127.0.0.1", 0)))]
    conf = where / "slurm.conf"
    conf.write_text(f"""ClusterName=cibctest
SlurmctldHost={host}
AuthType=auth/munge
CredType=cred/munge
ProctrackType=proctrack/linuxproc
ReturnToService=2
SlurmctldPidFile={where}/slurmctld.pid
SlurmdPidFile={where}/slurmd.pid
SlurmdSpoolDir={where}/spool
StateSaveLocation={where}/state
SlurmUser=root
SlurmdUser=root
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
TaskPlugin=task/none
MpiDefault=none
JobCompType=jobcomp/none
AccountingStorageType=accounting_storage/none
SlurmctldLogFile={where}/slurmctld.log
SlurmdLogFile={where}/slurmd.log
SlurmctldPort={ports[0]}
SlurmdPort={ports[1]}
NodeName={host} CPUs={os.cpu_count()} RealMemory=8000 State=UNKNOWN
PartitionName=debug Nodes={host} Default=YES MaxTime=INFINITE State=UP
""")
    env = dict(os.environ, SLURM_CONF=str(conf))
    if subprocess.run(["pgrep", "-x", "munged"], capture_output=True).returncode != 0:
        os.makedirs("/run/munge", exist_ok=True)
        subprocess.run(["chown", "munge:munge", "/run/munge"], check=False)
        subprocess.run(["su", "-s", "/bin/sh", "munge", "-c", "munged"], check=True)
    daemons = [subprocess.Popen([d, "-D", "-f", str(conf)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
               for d in ("slurmctld", "slurmd")]
    try:
        for _ in range(120):   # until the node takes jobs
            state = subprocess.run(["sinfo", "-h", "-o", "%t"], env=env, capture_output=True, text=True).stdout.strip()
            if state == "idle":
                break
            time.sleep(0.5)
        else:
            raise AssertionError(f"the test SLURM did not come up: {(where / 'slurmctld.log').read_text()[-2000:]}")
        yield env
    finally:
        subprocess.run(["scancel", "--user", "root"], env=env, capture_output=True)
        for _ in range(60):   # the cancelled jobs' steps gone before the daemons go
            if not subprocess.run(["squeue", "-h"], env=env, capture_output=True, text=True).stdout.strip():
                break
            time.sleep(0.5)
        for p in daemons:
            p.terminate()
        for p in daemons:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:   # slurmd can wait on its job steps
                p.kill()
                p.wait(timeout=10)


def _state(env, job):
    return subprocess.run(["squeue", "-h", "-j", str(job), "-o", "%T"], env=env, capture_output=True,
                          text=True).stdout.strip()


@pytest.mark.slow
def test_a_sweep_on_slurm_completes_and_a_requeued_job_ends_with_the_uninterrupted_rows(tmp_path, monkeypatch):
    from cibc_jax.run import run_dir as rd
    with _slurm(tmp_path / "slurm") as env:
        monkeypatch.setenv("SLURM_CONF", env["SLURM_CONF"])
        # The SAC base at its smallest (the jobs are under test, not the agent), in the suite's
        # compilation cache: the damage matrix (tests/corrupt_resume.py) runs the same programs, and
        # whichever of the two runs second takes them from the cache.
        pairs = dict(zip(SMALL_FLAGS[::2], SMALL_FLAGS[1::2]))   # (the flag pairs; --no-cibc, alone at the end, is added below)
        pairs.update({"--compilation-cache": os.environ["JAX_COMPILATION_CACHE_DIR"]})
        flags = [x for k, v in pairs.items() if k not in ("--seeds", "--task") for x in (k, v)]   # the sweep gives them
        flags += ["--no-cibc", "--no-tensorboard", "--ignore-disk-space"]
        runs = tmp_path / "runs"
        args = ", ".join(f'"{a}"' for a in flags)
        path = _write(tmp_path / "s.toml", f"""
[sweep]
out = "{runs}"
args = [{args}]
tasks = ["cartpole_balance"]
seeds = [0]
[sweep.variants]
plain = []
again = []
[slurm]
timeout_min = 30
cpus_per_task = 1
""")
        settings, jobs = sweep.load(path)
        plain, again = (next(j for j in jobs if j.name == f"cartpole_balance_{v}_seed0") for v in ("plain", "again"))
        ex = sweep.executor("slurm", settings["out"], settings)
        first = ex.submit(sweep.RunJob(plain))
        first.result()                         # the uninterrupted run
        second = ex.submit(sweep.RunJob(again))
        checkpoints = os.path.join(again.out, rd.CHECKPOINTS)
        for _ in range(900):                   # requeue it once it has written its first checkpoint
            if rd.RunDir(again.out).checkpoints() or second.done():
                break
            time.sleep(0.5)
        assert not second.done() and os.path.isdir(checkpoints), "the job ended before its first checkpoint"
        subprocess.run(["scontrol", "requeue", second.job_id], env=env, check=True)
        for _ in range(120):                   # a requeued job waits out a delay: start it now
            if _state(env, second.job_id) == "PENDING":
                break
            time.sleep(0.5)
        subprocess.run(["scontrol", "update", f"JobId={second.job_id}", "StartTime=now"], env=env, check=True)
        assert second.result()["resumed"] is True   # the requeued attempt continued the run
        assert as_logged(rd.read_rows(again.out)) == as_logged(rd.read_rows(plain.out))
        # The sweep again: both runs complete, nothing submitted.
        summary = sweep.run_sweep(path, "slurm", say=lambda m: None)
        assert [j["state"] for j in summary["jobs"]] == ["skipped", "skipped"]
