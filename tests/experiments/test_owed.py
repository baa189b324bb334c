"""experiments/owed.py and `gpu_slot.sh owed`: done entries are skipped, an entry that does not fit
is not started, and each run's record lands in RES as the slot goes (fake entries and records)."""
import importlib.util
import json
import os
import subprocess
import sys
import textwrap

import pytest
from paths import TESTS

HERE = TESTS
EXPERIMENTS = os.path.join(HERE, "..", "experiments")
spec = importlib.util.spec_from_file_location("owed", os.path.join(EXPERIMENTS, "owed.py"))
owed = importlib.util.module_from_spec(spec)
sys.modules["owed"] = owed
spec.loader.exec_module(owed)

# A stand-in for `python3 -m cibc_jax.train`: writes a run directory's config and rows to --out,
# evaluating every 50 frames up to --frames, and leaves a marker so the test sees it started.
FAKE_TRAIN = textwrap.dedent("""
    import json, os, sys
    args = sys.argv[1:]
    out, frames, name = args[args.index("--out") + 1], int(args[args.index("--frames") + 1]), args[0]
    os.makedirs(out, exist_ok=True)
    open(os.path.join(out, "..", "..", "started_" + name), "w").close()
    json.dump({"task": "walker_walk", "frames": frames, "seeds": 2, "num_envs": 1}, open(os.path.join(out, "config.json"), "w"))
    with open(os.path.join(out, "metrics.jsonl"), "w") as f:
        for i, fr in enumerate(range(50, frames + 1, 50)):
            f.write(json.dumps({"kind": "train", "iteration": i, "frames": fr, "seconds": 0.5}) + "\\n")
            f.write(json.dumps({"kind": "eval", "eval": i, "frames": fr, "eval_return": [1.0 * fr, 2.0 * fr]}) + "\\n")
""")


def _record(root, rel, frames, last_eval, config=None, commit="e843662"):
    path = os.path.join(root, rel)
    os.makedirs(path, exist_ok=True)
    with open(os.path.join(path, "config.json"), "w") as f:
        json.dump(config or {"task": "walker_walk", "frames": frames, "seeds": 1, "num_envs": 1}, f)
    if commit is not None:
        with open(os.path.join(path, "source.json"), "w") as f:
            json.dump({"commit": commit, "card": "NVIDIA H200"}, f)
    with open(os.path.join(path, "metrics.jsonl"), "w") as f:
        f.write(json.dumps({"kind": "eval", "eval": 0, "frames": last_eval, "eval_return": [1.0]}) + "\n")
        f.write('{"kind": "eval", "frames": 99')   # a line cut by the end of a slot is ignored


@pytest.fixture
def repo(tmp_path):
    """A fake repository root: an owed list of five entries and the records already committed."""
    (tmp_path / "fake_train.py").write_text(FAKE_TRAIN)
    train = f"{sys.executable} {tmp_path / 'fake_train.py'}"
    entries = [("done_run", 0.01, "results/w/done"), ("partial_run", 0.01, "results/w/partial"),
               ("too_long", 600.0, "results/w/too_long"), ("fits_after", 0.01, "results/w/fits_after"),
               ("bench_figure", 0.01, "docs/bench/figure_*.json")]
    lines = ["compile_minutes = 0.0", "margin = 0.1", ""]
    for name, minutes, record in entries:
        command = (f"{train} {name} --frames 100" if record.startswith("results/")
                   else f"touch started_{name} docs/bench/figure_h100.json")
        lines += ["[[entry]]", f'name = "{name}"', f'command = "{command}"', f"minutes = {minutes}",
                  f'record = "{record}"', ""]
    (tmp_path / "owed.toml").write_text("\n".join(lines))
    _record(tmp_path, "results/w/done", 100, 100)        # done: evaluated at its last frame
    _record(tmp_path, "results/w/partial", 100, 50)      # cut short: owed again
    (tmp_path / "docs" / "bench").mkdir(parents=True)
    return tmp_path


def test_done_means_the_last_frame_was_evaluated(repo):
    entries = {e.name: e for e in owed.load(str(repo / "owed.toml")).entries}
    assert owed.is_done(entries["done_run"], [str(repo)])
    assert not owed.is_done(entries["partial_run"], [str(repo)])
    assert not owed.is_done(entries["bench_figure"], [str(repo)])
    (repo / "docs" / "bench" / "figure_h200.json").write_text("{}")
    assert owed.is_done(entries["bench_figure"], [str(repo)])
    assert entries["partial_run"].is_run and not entries["bench_figure"].is_run


def test_plan_skips_done_entries_and_those_that_do_not_fit(repo):
    o = owed.load(str(repo / "owed.toml"))
    fates = {e.name: fate for e, fate in owed.plan(o, 60.0, [str(repo)])}
    assert fates == {"done_run": "done", "partial_run": "run", "too_long": "does not fit",
                     "fits_after": "run", "bench_figure": "run"}
    # The estimate (minutes + compile) * (1 + margin) is what must fit: 0.6 s each here.
    fates = {e.name: fate for e, fate in owed.plan(o, 1.0, [str(repo)])}
    assert [n for n, f in fates.items() if f == "run"] == ["partial_run"]
    assert owed.load(owed.DEFAULT_OWED).entries, "the project's own owed list parses"


def _train_entry(tmp_path, flags):
    (tmp_path / "owed.toml").write_text(
        f'[[entry]]\nname = "real"\ncommand = "python3 -m cibc_jax.train {flags}"\nminutes = 1\nrecord = "results/w/real"\n')
    return owed.load(str(tmp_path / "owed.toml"))


def test_a_record_is_done_only_with_the_commands_config_and_a_commit(tmp_path):
    """task, agent, CIBC branches, seeds, frames and --eval-colors must be the command's; a record of
    another config, or without a commit, is listed as such and stays owed."""
    from cibc_jax.config import TrainConfig
    from cibc_jax.config.defaults import defaults_for
    import dataclasses
    o = _train_entry(tmp_path, "--task walker_walk --no-cibc --frames 100 --seeds 3 --eval-every 100 --eval-colors hard")
    (entry,) = o.entries
    ours = dataclasses.replace(defaults_for("sac", "walker_walk", cibc=False), frames=100, seeds=3, eval_every=100,
                               eval_colors=("hard",))
    _record(tmp_path, "results/w/real", 100, 100, config=ours.to_dict())
    assert owed.state(entry, [str(tmp_path)]) == "done"
    for other in (dataclasses.replace(ours, seeds=2), dataclasses.replace(ours, eval_colors=()),
                  dataclasses.replace(ours, cibc=defaults_for("sac", "walker_walk").cibc),
                  dataclasses.replace(ours, task="walker_run"), defaults_for("drqv2", "walker_walk", cibc=False)):
        _record(tmp_path, "results/w/real", other.frames, other.frames, config=other.to_dict())
        assert owed.state(entry, [str(tmp_path)]) == "other code/config", other
        (fate,) = [f for _, f in owed.plan(o, 600, [str(tmp_path)])]
        assert fate == "run (record: other code/config)"
    _record(tmp_path, "results/w/real", 100, 100, config=ours.to_dict(), commit="")
    assert owed.state(entry, [str(tmp_path)]) == "other code/config"
    os.remove(tmp_path / "results" / "w" / "real" / "source.json")
    assert owed.state(entry, [str(tmp_path)]) == "other code/config"
    assert TrainConfig.from_dict(ours.to_dict()) == ours


def test_malformed_rows_are_not_done_and_never_a_crash(tmp_path):
    o = _train_entry(tmp_path, "--task walker_walk --no-cibc --frames 100")
    path = tmp_path / "results" / "w" / "real"
    path.mkdir(parents=True)
    (path / "config.json").write_text('{"frames": 100}')
    (path / "metrics.jsonl").write_text('{"kind": "eval"}\n[1, 2]\n{"kind": "eval", "frames": "x"}\n"text"\n')
    assert owed.last_eval_frames(str(path)) == (100, None)
    assert owed.state(o.entries[0], [str(tmp_path)]) == "owed"
    r = subprocess.run([sys.executable, os.path.join(EXPERIMENTS, "owed.py"), "next", "600", "--owed",
                        str(tmp_path / "owed.toml"), "--root", str(tmp_path)], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.startswith("real\t"), r.stderr


def test_bad_owed_file_is_one_error_line(tmp_path):
    (tmp_path / "bad.toml").write_text('[[entry]]\nname = "x"\nminutes = 1\n')
    r = subprocess.run([sys.executable, os.path.join(EXPERIMENTS, "owed.py"), "plan", "100",
                        "--owed", str(tmp_path / "bad.toml")], capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        f"error: {tmp_path / 'bad.toml'}: entry 1 lacks command, record"]


def _slot(repo, *args):
    env = dict(os.environ, OWED=str(repo / "owed.toml"), SLOT_COMMIT="abc1234",
               PATH=os.path.dirname(sys.executable) + os.pathsep + os.environ["PATH"])
    return subprocess.run(["bash", os.path.join(EXPERIMENTS, "gpu_slot.sh"), "owed", *args],
                          cwd=repo, env=env, capture_output=True, text=True, timeout=240)


def test_dry_run_prints_the_plan_and_runs_nothing(repo):
    r = _slot(repo, "600", "res", "--dry-run")
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    fate = {line.split()[0]: line for line in lines}
    assert " done " in fate["done_run"] and " does not fit " in fate["too_long"]
    assert " run " in fate["partial_run"] and " run " in fate["fits_after"]
    assert all(" min " in fate[n] for n in ("done_run", "too_long", "bench"))
    assert not (repo / "runs").exists() and not list(repo.glob("started_*"))


def test_the_slot_uses_the_projects_environment_not_the_first_python3(repo, tmp_path):
    """After `make setup` the slot scripts run on .venv/bin/python, whatever `python3` is on the PATH
    (on a fresh clone the system's has none of the project's packages)."""
    from paths import REPO
    if not os.access(os.path.join(REPO, ".venv", "bin", "python"), os.X_OK):
        pytest.skip("no .venv in this checkout (make setup makes it)")
    fake = tmp_path / "bin"
    fake.mkdir()
    (fake / "python3").write_text("#!/bin/sh\necho 'ModuleNotFoundError: the wrong python3' >&2\nexit 1\n")
    (fake / "python3").chmod(0o755)
    env = dict(os.environ, OWED=str(repo / "owed.toml"), PATH=str(fake) + os.pathsep + os.environ["PATH"])
    r = subprocess.run(["bash", os.path.join(EXPERIMENTS, "gpu_slot.sh"), "owed", "600", "res", "--dry-run"],
                       cwd=repo, env=env, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0 and "wrong python3" not in r.stderr, r.stderr
    assert "done_run" in r.stdout


@pytest.mark.slow   # two slots, each with two run summaries and plots: ~20 s
def test_slot_runs_what_is_owed_and_fits_in_order(repo):
    # 300 s: ample for the three small entries on a loaded machine (they took 27, 19 and ~5 s there), and
    # still far short of too_long's 600 minutes
    r = _slot(repo, "300", "res")
    assert r.returncode == 0, r.stderr
    log = (repo / "res" / "slot.log").read_text()
    started = sorted(p.name[len("started_"):] for p in repo.glob("started_*"))
    assert started == ["bench_figure", "fits_after", "partial_run"], log
    assert log.index("owed partial_run") < log.index("owed fits_after") < log.index("owed bench_figure")
    for name in ("partial", "fits_after"):
        rec = repo / "res" / "results" / "w" / name
        assert sorted(p.name for p in rec.iterdir()) == [
            "config.json", "curve.png", "metrics.jsonl", "run_summary.json", "source.json"]
        assert json.loads((rec / "source.json").read_text())["commit"] == "abc1234"
        assert json.loads((rec / "run_summary.json").read_text())["final_eval"] == [100.0, 200.0]
    assert (repo / "res" / "logs" / "partial_run.log").is_file()
    assert not (repo / "res" / "results" / "w" / "done").exists()
    # RES mirrors the repository: the next slot sees these records as done and has nothing to run.
    r = _slot(repo, "60", "res")
    assert "nothing owed fits" in (repo / "res" / "slot.log").read_text().splitlines()[-2]


def test_a_slot_with_less_than_its_packing_time_left_starts_nothing(repo):
    """The last 20 s of a slot are for packing its results: an entry that fits the time left but not
    that margin waits for the next slot (it never starts with a negative time limit)."""
    r = _slot(repo, "15", "res")
    assert r.returncode == 0, r.stderr
    log = (repo / "res" / "slot.log").read_text()
    assert "wait for the next slot" in log and "exit 125" not in log, log
    assert not list(repo.glob("started_*"))
