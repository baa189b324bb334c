"""The command line: flags from the config dataclasses, and one clear line for every bad input."""
import dataclasses
import os
import signal
import sys

import pytest

from cibc_jax import train as cli
from cibc_jax.run import driver as runner
from cibc_jax.run import prepare
from cibc_jax.run import run_dir as rd
from cibc_jax.config import CIBCConfig, CURLConfig, DrQV2Config, SACConfig, TrainConfig
from tiny import SMALL, SMALL_FLAGS, TINY, TINY_FLAGS

HERE = os.path.dirname(__file__)


def test_every_config_field_is_a_flag_with_its_default():
    text = " ".join(cli.build_parser().format_help().split())
    for klass in (TrainConfig, SACConfig, DrQV2Config, CURLConfig, CIBCConfig):
        for field in dataclasses.fields(klass):
            if field.name not in ("agent", "cibc"):
                assert cli._flag(field.name) in text, field.name
    assert "(default: 512)" in text and "--no-style" in text and "--resume" in text
    assert "--agent" in text and "--no-cibc" in text


def test_flags_build_the_config():
    args = vars(cli.build_parser().parse_args(TINY_FLAGS))
    assert cli.config_from_flags(args) == TINY
    assert cli.config_from_flags(vars(cli.build_parser().parse_args(SMALL_FLAGS))) == SMALL
    args = vars(cli.build_parser().parse_args(["--no-style", "--bf16", "--style-alpha", "0.5", "--critic-lr", "2e-4"]))
    cfg = cli.config_from_flags(args)
    assert not cfg.cibc.style and cfg.cibc.content and cfg.agent.compute_dtype == "bfloat16"
    assert cfg.cibc.style_alpha == 0.5 and cfg.agent.critic_lr == 2e-4
    assert cfg.batch_size == TrainConfig().batch_size  # defaults live in the dataclass only
    base = cli.config_from_flags(vars(cli.build_parser().parse_args(["--no-cibc"])))
    assert base.cibc is None and base.agent == SACConfig()
    shifted = cli.config_from_flags(vars(cli.build_parser().parse_args(["--eval-colors", "hard", "--eval-colors", "easy"])))
    assert shifted.eval_colors == ("hard", "easy") and base.eval_colors == ()
    assert shifted.env_kwargs()["colors"] == ("default", "hard", "easy") and "colors" not in base.env_kwargs()


def test_new_runs_start_from_the_per_task_reference_settings():
    parse = lambda argv: cli.config_from_flags(vars(cli.build_parser().parse_args(argv)))  # noqa: E731
    cheetah = parse(["--task", "cheetah_run"])
    assert cheetah.agent.critic_lr == cheetah.agent.actor_lr == 2e-4  # CURL's table: 2e-4 for cheetah
    assert cheetah.to_dict()["agent"]["critic_lr"] == 2e-4  # what config.json records
    given = parse(["--task", "cheetah_run", "--critic-lr", "5e-4"])
    assert given.agent.critic_lr == 5e-4 and given.agent.actor_lr == 2e-4  # a flag given wins
    walker = parse(["--task", "walker_walk"])
    assert walker.agent.critic_lr == walker.agent.actor_lr == 1e-3


def test_each_agent_starts_from_its_references_settings():
    """--agent drqv2: drqv2's cfgs (walker: easy, 1-step returns, batch 512; 4000 seed frames at
    action repeat 2; one update every 2 steps); --agent curl: CURL's table (100 px renders cropped to
    84, cheetah 2e-4) with its final runs' batch 512 (MishaLaskin/curl issue #15). CIBC is off for
    them unless --cibc."""
    parse = lambda argv: cli.config_from_flags(vars(cli.build_parser().parse_args(argv)))  # noqa: E731
    drq = parse(["--agent", "drqv2"])
    assert drq.cibc is None and drq.agent == DrQV2Config(std_steps=100_000, n_step=1)
    assert (drq.batch_size, drq.init_steps, drq.updates_per_step, drq.action_repeat) == (512, 2000, 0.5, 2)
    assert drq.to_dict()["agent"]["name"] == "drqv2"
    run = parse(["--agent", "drqv2", "--task", "quadruped_run"])
    assert (run.agent.std_steps, run.agent.n_step, run.batch_size, run.replay_capacity) == (500_000, 3, 256, 100_000)
    curl = parse(["--agent", "curl"])
    assert curl.cibc is None and (curl.height, curl.width, curl.batch_size) == (100, 100, 512)
    assert curl.agent == CURLConfig()
    cheetah = parse(["--agent", "curl", "--task", "cheetah_run"])
    assert cheetah.batch_size == 512 and cheetah.agent.encoder_lr == cheetah.agent.critic_lr == 2e-4
    both = parse(["--agent", "drqv2", "--cibc", "--transfer-every", "7"])
    assert both.cibc == CIBCConfig(transfer_every=7) and isinstance(both.agent, DrQV2Config)
    assert parse(["--agent", "drqv2", "--lr", "3e-4", "--batch-size", "64"]).agent.lr == 3e-4


@pytest.mark.parametrize("argv, message", [
    (["--size", "14"], "height must be >= 15"),
    (["--action-repeat", "-1"], "action_repeat must be >= 0"),
    (["--action-repeat", "3"], "action_repeat 3 does not divide the 1000-step episode"),
    (["--frames", "0"], "frames must be >= 1"),
    (["--seeds", "-1"], "seeds must be >= 1"),
    (["--batch-size", "64", "--replay-capacity", "32"], "replay_capacity 32 must be >= batch_size 64"),
    (["--chunk-seconds", "0"], "chunk_seconds must be > 0"),
    (["--devices", "0"], "--devices must be 'all' or a positive count"),
    (["--devices", "two"], "--devices must be 'all' or a positive count"),
    (["--devices", "9"], "devices 9: 1 device(s) available"),
    (["--seeds", "3", "--devices", "1", "--discount", "1.5"], "discount must be in (0, 1]"),
    (["--task", "walker_fly"], "invalid choice: 'walker_fly'"),
    (["--augment", "crop"], "invalid choice: 'crop'"),
    (["--style-alpha", "lots"], "'uniform' or a number"),
    (["--no-cibc", "--transfer-every", "5"], "--transfer-every is a CIBC option, and CIBC is off"),
    (["--no-style", "--no-content"], "for the base agent alone use --no-cibc"),
    (["--agent", "ppo"], "invalid choice: 'ppo'"),
    (["--agent", "drqv2", "--critic-lr", "1e-3"], "--critic-lr does not apply to --agent drqv2"),
    (["--resume", "runs/nowhere"], "--out does not go with --resume"),
    (["--frames", "lots"], "argument --frames: invalid int value: 'lots'"),
    (["--agent", "sac", "--std-clip", "0.2"], "--std-clip does not apply to --agent sac"),
    (["--agent", "drqv2", "--transfer-every", "5"], "--transfer-every is a CIBC option, and CIBC is off"),
    (["--agent", "curl", "--size", "80"], "height must be >= 84"),
    (["--agent", "curl", "--size", "84", "--image-size", "90"], "height must be >= 90"),
    (["--eval-colors", "medium"], "argument --eval-colors: invalid choice: 'medium'"),
    (["--eval-colors", "hard", "--eval-colors", "hard"], "eval_colors names a colour set twice: ['hard', 'hard']"),
])
def test_bad_input_is_one_clear_line_and_writes_nothing(argv, message, tmp_path, capsys):
    out = tmp_path / "never"
    with pytest.raises(SystemExit) as err:
        sys.exit(cli.main(argv + ["--out", str(out), "--no-progress"]))
    assert err.value.code == 2
    stderr = capsys.readouterr().err
    assert message in stderr and "Traceback" not in stderr
    assert [line for line in stderr.splitlines() if line.startswith(("error:", "usage:"))][-1].count("error") <= 1
    assert not out.exists()


def test_type_errors_and_an_empty_out_are_one_line(capsys):
    for argv, message in ((["--frames", "lots"], "invalid int value"), (["--out", ""], "--out is empty"),
                          (["--agent", "ppo"], "invalid choice")):
        with pytest.raises(SystemExit) as err:
            sys.exit(cli.main(argv + ["--no-progress"]))
        assert err.value.code == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], lines
        assert "--help" in lines[0] or message == "--out is empty"  # argparse's own errors point at --help


def test_the_hash_seed_note_is_for_the_jax_versions_whose_cache_keys_follow_it():
    # Measured 2026-12-15: jax 0.10.2's compile options in the cache key varied with PYTHONHASHSEED, 0.11.2's did not.
    assert cli.cache_key_follows_hash_seed("0.10.2")
    assert not cli.cache_key_follows_hash_seed("0.11.2")
    assert not cli.cache_key_follows_hash_seed("1.0.0")


def test_list_tasks(capsys):
    assert cli.main(["--list-tasks"]) == 0
    table = capsys.readouterr().out.splitlines()
    assert len(table) == 1 + 19 and table[2].split() == ["walker_walk", "2"]
    assert any(line.split() == ["cartpole_swingup", "8"] for line in table)


def test_unusable_out_is_refused(tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("x")
    assert cli.main(TINY_FLAGS + ["--out", str(afile), "--no-progress"]) == 2
    assert "is a file" in capsys.readouterr().err
    assert cli.main(TINY_FLAGS + ["--out", "/proc/cibc_jax_out", "--no-progress"]) == 2
    assert "cannot be created" in capsys.readouterr().err


def _started(path):
    r = rd.RunDir(str(path))
    r.create()
    r.write_config(TINY)
    os.makedirs(os.path.join(r.checkpoint_dir, "iter_000000001"))
    return r


def test_existing_runs_resume_only_with_their_own_config(tmp_path, capsys):
    run = _started(tmp_path / "run")
    assert cli.main(TINY_FLAGS + ["--out", run.path, "--no-progress"]) == 2
    assert f"pass --resume {run.path} or --overwrite" in capsys.readouterr().err
    assert cli.main(["--resume", run.path, "--frames", "99", "--no-progress"]) == 2
    assert "these flags change it: frames: 2048 != 99" in capsys.readouterr().err
    assert cli.main(["--resume", str(tmp_path), "--no-progress"]) == 2
    assert "no config.json; is it a run directory?" in capsys.readouterr().err
    assert cli.main(["--resume", run.path, "--overwrite", "--no-progress"]) == 2
    assert "exclude each other" in capsys.readouterr().err


def test_a_directory_without_a_checkpoint_does_not_block_a_retry(tmp_path):
    r = rd.RunDir(str(tmp_path / "retry"))
    r.create()
    r.write_config(dataclasses.replace(TINY, frames=4096))  # a start that stopped before its first chunk
    prepare.prepare(TINY, r.path, runner.make_agent(TINY), resume=False, devices="all")


def test_a_second_signal_is_one_line_exit_130_and_no_later_signal_interrupts_it(tmp_path, monkeypatch, capsys):
    """A second Ctrl-C while chunks run (runner.train raises StopNow: test_runner) ends the CLI with one
    line naming the resume command and exit 130, leaving by os._exit with further signals ignored (a
    compile or chunk may still run in another thread). Signals before the first chunk: test_stopping."""
    from cibc_jax.run import stopping

    def stopped_now(cfg, out, **kwargs):
        raise stopping.StopNow(signal.SIGINT)
    left = []

    def leave(code):
        left.append((code, signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)))
        raise SystemExit(code)
    monkeypatch.setattr(runner, "train", stopped_now)
    monkeypatch.setattr(cli.os, "_exit", leave)
    out = str(tmp_path / "signals")
    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    try:
        with pytest.raises(SystemExit):
            cli.main([*TINY_FLAGS, "--out", out, "--no-progress"])
    finally:
        signal.signal(signal.SIGINT, handlers[0])
        signal.signal(signal.SIGTERM, handlers[1])
    assert left == [(130, signal.SIG_IGN, signal.SIG_IGN)]
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("stopped at once by SIGINT") and f"--resume {out}" in lines[0]


def _snapshot(path):
    """Every file under `path` with its bytes (the run's lock file aside: the directory's, never removed)."""
    return {os.path.relpath(os.path.join(here, f), path): open(os.path.join(here, f), "rb").read()
            for here, _, files in os.walk(path) for f in files if f != rd.LOCK}


@pytest.mark.parametrize("overwrite", [True, False])
def test_a_folder_that_holds_no_run_of_ours_is_refused_and_left_as_it_was(tmp_path, capsys, monkeypatch, overwrite):
    """A typo (`--out runs`, `--out .`): --overwrite would have removed everything in it; a fresh run
    would have written among it. One line, exit 2, nothing touched, nothing built."""
    folder = tmp_path / "runs"
    (folder / "walker_walk" / "checkpoints").mkdir(parents=True)   # other runs, and a user's file
    (folder / "walker_walk" / "config.json").write_text(json_of(TINY))
    (folder / "notes.txt").write_text("mine")
    before = _snapshot(folder)
    monkeypatch.setattr(prepare, "fresh_carry", lambda *a, **k: pytest.fail("built before refusing"))
    monkeypatch.chdir(folder)
    for out in (str(folder), "."):
        code = cli.main([*TINY_FLAGS, "--out", out, "--no-progress"] + (["--overwrite"] if overwrite else []))
        err = capsys.readouterr().err
        lines = [line for line in err.splitlines() if line.strip()]
        assert code == 2 and len(lines) == 1, err
        assert lines[0].startswith(f"error: {out} holds files that are not a cibc_jax run") and "notes.txt" in lines[0]
        assert _snapshot(folder) == before and not (folder / rd.LOCK).exists()


def json_of(cfg):
    import json
    return json.dumps(cfg.to_dict())


def test_a_run_hidden_by_a_killed_same_iteration_save_is_still_refused(tmp_path, capsys, monkeypatch):
    """Only `iter_N.old` and `iter_N.tmp` left (a kill between the renames, always so with
    --keep-checkpoints 1): the recovery runs before the 'holds a run' check, so a plain re-run is
    refused and nothing of the run moves."""
    import numpy as np
    run = rd.RunDir(str(tmp_path / "run"))
    run.create()
    run.write_config(TINY)
    run.append_rows([{"kind": "eval", "eval": 0, "iteration": 0, "frames": 0, "logged_at": 1, "eval_return": [1.0]}])
    tree = {"w": np.arange(8.0, dtype=np.float32)}
    final = run.save(tree, 32, {"config": TINY.to_dict()}, keep=1)
    os.replace(final, final + ".old")
    run.save({"w": tree["w"] + 1}, 32, {"config": TINY.to_dict()}, keep=1)
    os.replace(final, final + ".tmp")
    rows = open(run.file(rd.METRICS)).read()
    monkeypatch.setattr(prepare, "fresh_carry", lambda *a, **k: pytest.fail("built before refusing"))
    assert cli.main([*TINY_FLAGS, "--out", run.path, "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "checkpoint saves that did not end" in err and "kept its finished save (.tmp verified)" in err
    assert f"error: run directory {run.path} holds a run; pass --resume" in err
    assert open(run.file(rd.METRICS)).read() == rows and not os.path.exists(run.file(rd.DROPPED))
    assert [it for it, _ in run.checkpoints()] == [32]


def test_a_directory_in_use_is_refused_before_the_build_and_its_lock_is_never_removed(tmp_path, capsys, monkeypatch):
    run = rd.RunDir(str(tmp_path / "run"))
    run.create()
    run.write_config(TINY)
    run.lock()   # another trainer
    try:
        monkeypatch.setattr(prepare, "fresh_carry", lambda *a, **k: pytest.fail("built before refusing"))
        for extra in ([], ["--overwrite"]):
            assert cli.main([*TINY_FLAGS, "--out", run.path, "--no-progress", *extra]) == 2
            assert f"is in use by another process (pid {os.getpid()})" in capsys.readouterr().err
        assert cli.main(["--resume", run.path, "--no-progress"]) == 2
        assert "in use by another process" in capsys.readouterr().err
        assert os.path.isfile(run.file(rd.LOCK)) and not os.path.exists(run.aside)
        with pytest.raises(rd.RunDirError, match="in use"):   # still held: no second lock was granted
            rd.RunDir(run.path).lock()
    finally:
        run.unlock()


def test_a_vanished_run_directory_is_one_line(tmp_path):
    """Rows, a checkpoint or the curve written into a directory that is gone (deleted, moved,
    unmounted): a WriteError naming what and where; nothing is made again in its place."""
    import shutil

    import numpy as np

    from cibc_jax.run import diskfull
    run = rd.RunDir(str(tmp_path / "run"))
    run.create()
    shutil.rmtree(run.path)
    with pytest.raises(diskfull.WriteError, match="cannot write the metric rows .* the directory is gone") as err:
        run.append_rows([{"kind": "train", "frames": 1}])
    assert err.value.gone and not err.value.full
    with pytest.raises(diskfull.WriteError, match=f"cannot write a checkpoint in {run.path}: the directory is gone"):
        run.save({"w": np.zeros(3, np.float32)}, 1, {"config": TINY.to_dict()}, keep=1)
    assert not os.path.exists(run.path)
    advice = cli.resume_advice(run.path, err.value)
    assert advice.startswith(f"the run directory {run.path} is gone with its checkpoints")


def test_a_name_beside_the_run_that_no_overwrite_made_is_never_touched(tmp_path, capsys, monkeypatch):
    """`photos.overwritten` beside a folder of photos, or beside a run: neither is taken for a run
    that --overwrite set aside. The photos are refused as before; the run resumes or is replaced
    with the other folder left as it was (an --overwrite refuses to start beside it)."""
    monkeypatch.setattr(prepare, "fresh_carry", lambda *a, **k: pytest.fail("built before refusing"))
    photos = tmp_path / "photos"
    photos.mkdir()
    (photos / "precious.jpg").write_bytes(b"jpg")
    (tmp_path / "photos.overwritten").mkdir()
    (tmp_path / "photos.overwritten" / "other.txt").write_text("other")
    before = _snapshot(tmp_path)
    for extra in ([], ["--overwrite"]):
        assert cli.main([*TINY_FLAGS, "--out", str(photos), "--no-progress", *extra]) == 2
        assert "holds files that are not a cibc_jax run" in capsys.readouterr().err
        assert _snapshot(tmp_path) == before
    run = _started(tmp_path / "run")
    (tmp_path / "run.overwritten").mkdir()
    (tmp_path / "run.overwritten" / "thesis.tex").write_text("mine")
    assert run.config_after_recovery() == TINY and run.recover() == [] and os.path.isfile(
        tmp_path / "run.overwritten" / "thesis.tex")
    assert cli.main([*TINY_FLAGS, "--out", run.path, "--no-progress", "--overwrite"]) == 2
    assert "run.overwritten exists and is not a run that --overwrite set aside" in capsys.readouterr().err
    assert (tmp_path / "run.overwritten" / "thesis.tex").read_text() == "mine"


def test_a_config_that_names_no_run_is_not_ours(tmp_path):
    """Nor is one that raises as it is read (a damaged or foreign config.json); and a reader's
    recovery leaves such a folder alone."""
    for text in ("{}", '{"frames": 10}', '{"agent": "sac", "task": "x", "frames": 1, "seeds": 1}', b"\xff\xfe\x00"):
        folder = tmp_path / "f"
        folder.mkdir(exist_ok=True)
        (folder / "config.json").write_bytes(text if isinstance(text, bytes) else text.encode())
        (folder / "precious.csv").write_text("1,2")
        (folder / "checkpoints" / "iter_000000001.tmp").mkdir(parents=True, exist_ok=True)
        run = rd.RunDir(str(folder))
        assert not run.is_ours() and run.foreign() == ["checkpoints", "config.json", "precious.csv"]
        with pytest.raises(rd.RunDirError, match="not a cibc_jax run"):
            run.check_not_foreign(True)
        assert run.recover_when_idle() == [] and os.path.isdir(folder / "checkpoints" / "iter_000000001.tmp")


def test_an_overwrite_that_could_not_be_made_whole_is_refused_before_anything(tmp_path, capsys, monkeypatch):
    """The run directory holding the working directory (`--out .` from inside it): its rename would
    move the process's working directory into the folder the first checkpoint removes."""
    monkeypatch.setattr(prepare, "fresh_carry", lambda *a, **k: pytest.fail("built before refusing"))
    run = _started(tmp_path / "run")
    before = _snapshot(run.path)
    monkeypatch.chdir(run.path)
    for out in (".", run.path):
        assert cli.main([*TINY_FLAGS, "--out", out, "--no-progress", "--overwrite"]) == 2
        assert "it holds the current directory; run from outside it" in capsys.readouterr().err
    assert _snapshot(run.path) == before and not os.path.exists(run.aside)


def test_a_refused_start_takes_away_exactly_what_it_made(tmp_path, monkeypatch):
    """Refused after the lock (here by the room check): the folders it made and its lock file go; a
    folder that existed stays, as it was."""
    import numpy as np

    from cibc_jax.config import ConfigError
    carry = {"w": np.zeros(4, np.float32)}
    monkeypatch.setattr(prepare, "fresh_carry", lambda *a, **k: carry)
    monkeypatch.setattr(prepare, "checkpoint_room", lambda *a, **k: (_ for _ in ()).throw(ConfigError("no room")))
    for out in (tmp_path / "new" / "a" / "b", tmp_path / "empty"):
        if out.name == "empty":
            out.mkdir()
        with pytest.raises(ConfigError):
            runner.train(TINY, str(out), progress=False, say=lambda m: None)
    assert sorted(os.listdir(tmp_path)) == ["empty"] and os.listdir(tmp_path / "empty") == []


def test_a_lock_file_removed_while_another_process_opened_it_is_not_granted(tmp_path, monkeypatch):
    """Process B opens `.lock` before its holder A removes it (a refused start taking away what it
    made) and locks it after A lets go: B's lock is on a file no path names, so it is refused."""
    from cibc_jax.run import dir_lock
    path = str(tmp_path / dir_lock.LOCK)
    a = dir_lock.take_lock(path, str(tmp_path))
    opened_by_b = open(path, "a+")
    os.remove(path)
    a.close()
    monkeypatch.setattr(dir_lock, "open", lambda p, mode: opened_by_b, raising=False)
    with pytest.raises(dir_lock.LockError, match="its lock changed hands"):
        dir_lock.take_lock(path, str(tmp_path))
    monkeypatch.undo()
    dir_lock.take_lock(path, str(tmp_path)).close()   # a fresh one is granted


def test_readers_recover_what_a_kill_left_when_no_trainer_is_there(tmp_path):
    import numpy as np
    run = rd.RunDir(str(tmp_path / "run"))
    run.create()
    run.write_config(TINY)
    final = run.save({"w": np.arange(8.0, dtype=np.float32)}, 32, {"config": TINY.to_dict()}, keep=1)
    os.replace(final, final + ".old")   # a kill between a same-iteration save's renames, --keep-checkpoints 1
    trainer = rd.RunDir(run.path)
    trainer.lock()
    try:
        assert rd.RunDir(run.path).recover_when_idle() == [] and run.checkpoints() == []   # in use: left alone
    finally:
        trainer.unlock()
    lines = rd.RunDir(run.path).recover_when_idle()
    assert len(lines) == 1 and "kept its previous save (.old)" in lines[0]
    assert [it for it, _ in run.checkpoints()] == [32]


def test_the_readmes_cpu_line_builds_the_measured_config():
    """The README's CPU cartpole line (docs/BENCHMARKS.md, 'A CPU line that learns') parses to the
    set-up measured there, and its schedule warns of nothing."""
    import re
    import shlex

    from cibc_jax.program.schedule import make_schedule
    from paths import REPO
    readme = open(os.path.join(REPO, "README.md")).read()
    [args] = re.findall(r"make train TASK=cartpole_balance ARGS='([^']*)'", readme)
    cfg = cli.config_from_flags(vars(cli.build_parser().parse_args(["--task", "cartpole_balance", *shlex.split(args)])))
    assert (cfg.agent_name, cfg.cibc, cfg.frames, cfg.seeds, cfg.action_repeat, cfg.height) == \
        ("drqv2", None, 60000, 3, 8, 32)
    assert (cfg.agent.std_steps, cfg.agent.lr, cfg.init_steps) == (2500, 3e-4, 250)
    assert make_schedule(cfg).warnings == ()
