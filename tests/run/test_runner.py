"""Training end to end: artefacts, resume (also after a kill), in-loop evaluation (also under DMC-GB's
colour shifts), another agent.

One tiny run (tests/tiny.py) is trained once per module; the other tests reuse its directory
or its compiled program (the persistent compilation cache makes the later compiles cheap).
"""
import contextlib
import dataclasses
import glob
import json
import os
import shutil
import subprocess
import sys
import time

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from cibc_jax import envs, evaluate
from cibc_jax.program import episodes, loop, seeds
from cibc_jax.run import driver as runner, timeleft
from cibc_jax.run import prepare, chunks
from cibc_jax.run import run_dir as rd
from cibc_jax.agent import BatchSpec, make_agent, protocol
from tiny import TINY, TINY_FLAGS, as_logged, without_timings
from paths import TESTS

pytestmark = pytest.mark.slow


SAID = []  # what the full run said


def _fresh_carry(cfg, agent):
    """(the run's first carry, its env, its layout): the carry from the program the run itself kept
    (a restore template of the run's types, and what evaluation 0 ran), without compiling again."""
    env = envs.make(cfg.task, **cfg.env_kwargs())
    layout = prepare.layout_of(cfg, prepare.make_schedule(cfg), env)
    return prepare.fresh_carry(cfg, agent, env, layout, seeds.resolve_devices("all", cfg.seeds)), env, layout


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("full") / "run")
    return out, runner.train(TINY, out, progress=False, say=SAID.append)


def test_the_projection_comes_from_the_first_iteration_of_updates(full_run):
    """No time left is said during the random warm-up (its speed says nothing of the updates'); the
    projection follows the first timed iteration with updates, and says so. (The note a first
    iteration says while it runs long is tested with the second agent below; on a busy machine it
    can come between the two here, and nothing else may.)"""
    notes = [m for m in SAID if m.startswith("note:")]
    warm = [i for i, m in enumerate(notes) if "warm-up done at frame 496" in m]   # iterations 0..30 of 16 frames: update 1 is in 31
    projected = [i for i, m in enumerate(notes) if "projected" in m]
    assert len(warm) == 1 and len(projected) == 1 and projected[0] > warm[0]
    between = notes[warm[0] + 1:projected[0]]
    assert all(m.startswith("note: the first iteration of updates is still running after") for m in between), between
    assert "over the first 1 iteration(s) with updates" in notes[projected[0]]


def _pinned_mismatches(row: dict, pinned: dict) -> list[str]:
    if row.keys() != pinned.keys():
        return [f"keys {sorted(row.keys() ^ pinned.keys())}"]
    wrong = []
    for name, value in pinned.items():
        if isinstance(value, list):
            got, want = np.asarray(row[name], float), np.asarray(value, float)
            if not np.allclose(got, want, rtol=2e-3, atol=1e-6, equal_nan=True):
                wrong.append(f"{name}: {got.tolist()} against {want.tolist()}")
        elif row[name] != value:
            wrong.append(f"{name}: {row[name]} against {value}")
    return wrong


def test_default_agent_metrics_are_pinned(full_run):
    """CIBC on SAC, the default, reproduces the recorded metrics of this tiny run (the first
    train row: 33 updates, 3 transfer steps). tests/golden/README.md says when to rewrite them.
    The row comes from a process of its own at XLA's default optimisation level: the tests' own -O0
    (tests/conftest.py) rounds differently, and 33 updates amplify that to percents, as large as an
    agent change's; so this process's run is only checked to log the same row (its keys, 33 updates)."""
    path = os.path.join(TESTS, "golden", f"tiny_default_jax{jax.__version__}.json")
    if not os.path.exists(path):
        pytest.skip(f"no pinned metrics for jax {jax.__version__}")
    with open(path) as f:
        golden = json.load(f)
    from conftest import default_xla_flags
    proc = subprocess.run([sys.executable, os.path.join(TESTS, "golden", "make_golden.py"), "--first-row"],
                          env=dict(os.environ, XLA_FLAGS=default_xla_flags()), capture_output=True, text=True,
                          timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    row = json.loads(proc.stdout.strip().splitlines()[-1])
    here = without_timings(full_run[1].rows)[0]
    assert here.keys() == row.keys() and here["updates"] == row["updates"] == 33
    # XLA:CPU's code differs by instruction set, and 33 updates amplify its rounding: one row per kind
    # of machine on record (README), each matched within 2e-3 relative; an agent change moves every
    # metric by percents, away from all of them.
    variants = [golden["rows"][0]] + [v["row"] for v in golden.get("machines", [])]
    mismatches = [_pinned_mismatches(row, pinned) for pinned in variants]
    assert any(not m for m in mismatches), "\n".join(
        f"against pinned row {i}: " + "; ".join(m) for i, m in enumerate(mismatches))


def test_pinned_rows_tell_an_agent_change_from_rounding():
    """The comparison itself: a row within 2e-3 of one pinned variant passes, a 1% change fails."""
    pinned = {"kind": "train", "updates": 33, "critic_loss": [16.6, 11.5], "train_return": [None, None]}
    assert not _pinned_mismatches(dict(pinned, critic_loss=[16.6 * 1.001, 11.5]), pinned)
    assert _pinned_mismatches(dict(pinned, critic_loss=[16.6 * 1.01, 11.5]), pinned)
    assert _pinned_mismatches(dict(pinned, updates=34), pinned)
    assert _pinned_mismatches(dict(pinned, extra=1.0), pinned)


def test_the_buffers_hold_what_the_run_stores_and_say_so(full_run):
    """TINY stores 256 transitions per seed of its --replay-capacity 2000: its buffers hold 256 and one
    note line says so (that the cap samples what the full buffer would: test_replay)."""
    assert TINY.replay_size == 256 and TINY.replay_capacity == 2000
    assert any(m.startswith("note: the replay buffers hold 256 transitions per seed") for m in SAID)


def test_while_chunks_run_a_first_signal_is_acknowledged_and_a_second_stops_now(full_run, tmp_path, monkeypatch,
                                                                                capsys):
    """The tiny run again (its programs kept from the run above: no compile), both signals sent during
    the first chunk's wait: the first is one line at once (stop after this chunk), the second raises
    StopNow out of the wait; what is left resumes. (The CLI's line and exit code: test_cli.)"""
    import signal
    wait, sent = runner.stopping.wait, []

    def signalled_wait(tree, *args, **kwargs):
        if not sent:
            sent.append(True)
            os.kill(os.getpid(), signal.SIGINT)   # handled before the next line runs
            os.kill(os.getpid(), signal.SIGINT)
        return wait(tree, *args, **kwargs)
    monkeypatch.setattr(runner.stopping, "wait", signalled_wait)
    out = str(tmp_path / "run")
    before = signal.getsignal(signal.SIGINT)   # SIG_IGN where pytest was started in the background
    assert before in (signal.default_int_handler, signal.SIG_IGN)   # no earlier test left its handler
    with pytest.raises(runner.stopping.StopNow):
        runner.train(TINY, out, progress=False, say=lambda _: None, tensorboard=False)
    assert sent and "SIGINT: stopping after this chunk" in capsys.readouterr().err
    assert signal.getsignal(signal.SIGINT) is before   # the handlers are given back
    prepare.prepare(TINY, out, runner.make_agent(TINY), resume=True, devices="all")


def test_the_checkpoint_estimate_is_within_20_percent_of_the_disk(full_run):
    """The line a run says before it writes anything estimates each checkpoint within 20% of what the
    run's last checkpoint (its fullest replay buffers) takes on disk."""
    out, result = full_run
    (line,) = [m for m in SAID if m.startswith("checkpoints: about ")]
    number, unit = line[len("checkpoints: about "):].split()[:2]
    estimate = float(number) * {"GB": 1e9, "MB": 1e6, "kB": 1e3}[unit]
    last = rd.RunDir(out).checkpoints()[-1][1]
    on_disk = sum(os.path.getsize(os.path.join(here, f)) for here, _, files in os.walk(last) for f in files)
    assert abs(estimate - on_disk) <= 0.2 * on_disk, (line, on_disk)


def test_tiny_run_writes_every_artefact(full_run):
    out, result = full_run
    assert result.complete and result.stopped is None and result.frames == 2048
    for name in (rd.CONFIG, rd.METRICS, rd.CURVE, rd.VIDEO, rd.TRANSFER):
        assert os.path.getsize(os.path.join(out, name)) > 0, name
    train_rows = [r for r in result.rows if r["kind"] == "train"]
    eval_rows = [r for r in result.rows if r["kind"] == "eval"]
    assert [r["frames"] for r in train_rows] == [1024, 2048]
    # Warm-up: 64 random agent steps = 32 iterations of 2 envs; updates run from the 32nd on.
    assert [r["updates"] for r in train_rows] == [33, 64]
    assert [(r["eval"], r["frames"]) for r in eval_rows] == [(0, 0), (1, 1024), (2, 2048)]  # 0: before training
    for row in eval_rows:
        assert len(row["eval_return"]) == 2 and all(0 <= r <= 1000 for r in row["eval_return"])
    assert np.isfinite(train_rows[-1]["critic_loss"]).all()
    assert train_rows[-1]["critic_loss"][0] != train_rows[-1]["critic_loss"][1]  # seeds are independent
    assert rd.read_rows(out) == result.rows
    # Checkpoints every 32 iterations, the newest 2 kept; the config round-trips.
    assert [it for it, _ in rd.RunDir(out).checkpoints()] == [96, 128]
    assert rd.RunDir(out).read_config() == TINY
    # The gif plays in real time: one frame per agent step = 0.01 s x action repeat 8.
    assert Image.open(os.path.join(out, rd.VIDEO)).info["duration"] == 80


def test_resume_equals_an_uninterrupted_run_and_evaluates_the_snapshot(full_run, tmp_path):
    out_full, full = full_run
    out = str(tmp_path / "paused")
    first = runner.train(TINY, out, progress=False, stop_after_iterations=64, say=lambda _: None)
    assert not first.complete and first.frames == 1024 and first.checkpoint.endswith("iter_000000064")
    template, _, _ = _fresh_carry(TINY, make_agent(TINY))
    at_64, _ = rd.RunDir(out).restore(template, TINY)
    # A restored carry has the fresh one's types, weak types included, so the resumed run's program
    # is the fresh run's and hits the compilation cache (a weakly typed leaf once made it recompile).
    avals = lambda tree: jax.tree.map(lambda x: (x.shape, x.dtype, getattr(x, "weak_type", False)), tree)  # noqa: E731
    assert avals(at_64) == avals(template)
    # A resume that logs nothing (one iteration, then a stop) writes no event file, empty or not.
    events = lambda: sorted(glob.glob(os.path.join(out, "tb", "*", "events.out.tfevents.*")))  # noqa: E731
    before = events()
    brief = runner.train(TINY, out, resume=True, progress=False, stop_after_iterations=1, say=lambda _: None)
    assert brief.rows == [] and brief.checkpoint.endswith("iter_000000065") and events() == before
    second = runner.train(TINY, out, resume=True, progress=False, say=lambda _: None)
    assert second.complete
    assert as_logged(first.rows + second.rows) == as_logged(full.rows)
    # Evaluation 1 ran the agent exactly as it was after iteration 64 (in cohort slot 1 % 2).
    final, _ = rd.RunDir(out).restore(template, TINY)
    frozen = jax.tree.map(lambda x: x[:, 1], final.evals.policy)
    chex.assert_trees_all_equal(frozen.encoder, {k: v for k, v in at_64.agents.base.critic["encoder"].items()
                                                 if k.startswith("conv")})
    chex.assert_trees_all_equal(frozen.actor, at_64.agents.base.actor)


def test_resume_after_a_kill_between_checkpoints_logs_nothing_twice(full_run, tmp_path):
    """Killed after iteration 96's checkpoint, with later rows (and half a row) already written, the
    final evaluation's row among them: the final save is what makes a run complete, so the run is
    not complete; its resume says it redoes the end, and the rows it logs again replace the others."""
    out_full, full = full_run
    out = str(tmp_path / "killed")
    shutil.copytree(out_full, out)
    for name in (rd.VIDEO, rd.TRANSFER):
        os.remove(os.path.join(out, name))
    shutil.rmtree(os.path.join(out, rd.CHECKPOINTS, "iter_000000128"))
    with open(os.path.join(out, rd.METRICS), "a") as f:
        f.write('{"kind": "train", "iterat')
    assert not prepare.is_complete(TINY, out) and prepare.is_complete(TINY, out_full)
    said = []
    resumed = runner.train(TINY, out, resume=True, progress=False, say=said.append)
    assert [m for m in said if "its final checkpoint is missing" in m] == [
        f"note: {out} logged its final evaluation but its final checkpoint is missing (a kill or a full disk during "
        f"the last save): redoing the end from frame 1536; the rows logged since are logged again (the earlier "
        f"ones move to {rd.DROPPED})"]
    assert prepare.is_complete(TINY, out) and all(os.path.getsize(os.path.join(out, n)) > 0 for n in (rd.VIDEO, rd.TRANSFER))
    rows = rd.read_rows(out)
    assert as_logged(rows) == as_logged(full.rows)
    assert len({(r["kind"], r["frames"]) for r in rows}) == len(rows)  # no row twice
    dropped = open(os.path.join(out, rd.DROPPED)).read().splitlines()
    # Every row logged after the checkpoint (the train row at 2048 and the eval rows that ended after
    # iteration 96) and the cut line.
    assert len(dropped) == sum(r["logged_at"] > 96 for r in full.rows) + 1 >= 4
    assert resumed.complete


def _files(path):
    return {os.path.relpath(os.path.join(here, f), path): open(os.path.join(here, f), "rb").read()
            for here, _, files in os.walk(path) for f in files if f != rd.LOCK}


def test_overwrite_keeps_the_old_run_aside_until_the_new_runs_first_checkpoint(full_run, tmp_path, monkeypatch):
    """`--overwrite` of a run of ours: set aside in one rename once every check has passed, removed at
    the new run's first whole checkpoint. A run that ends before it (here its first save fails) puts
    the old run back, byte for byte, in one line."""
    out_full, _ = full_run
    out = str(tmp_path / "replaced")
    shutil.copytree(out_full, out)
    before = _files(out)
    aside = os.path.abspath(out) + rd.ASIDE
    real_save = rd.RunDir.save

    def failing_save(self, *args, **kwargs):
        marked = _files(aside)
        assert marked.pop(".overwritten-by") and marked == before   # the old run, whole, aside, with its mark
        raise RuntimeError("the first save fails")
    monkeypatch.setattr(rd.RunDir, "save", failing_save)
    said = []
    with pytest.raises(RuntimeError, match="the first save fails"):
        runner.train(TINY, out, overwrite=True, progress=False, stop_after_iterations=32, say=said.append)
    assert _files(out) == before and not os.path.exists(aside)
    assert said[-1] == f"note: this run ended before its first checkpoint; the run it was to replace is back in {out}"
    monkeypatch.setattr(rd.RunDir, "save", real_save)
    seen = []

    def watching_save(self, *args, **kwargs):
        seen.append(os.path.isdir(aside))
        return real_save(self, *args, **kwargs)
    monkeypatch.setattr(rd.RunDir, "save", watching_save)
    result = runner.train(TINY, out, overwrite=True, progress=False, stop_after_iterations=32, say=said.append)
    assert seen == [True] and not os.path.exists(aside) and result.checkpoint.endswith("iter_000000032")
    assert [it for it, _ in rd.RunDir(out).checkpoints()] == [32]
    assert {r["logged_at"] for r in rd.read_rows(out)} <= set(range(33)) and not os.path.exists(os.path.join(out, rd.DROPPED))
    assert any(m == f"note: the run in {out} is set aside as {aside} until this run's first checkpoint" for m in said)


def test_a_run_directory_deleted_while_the_run_goes_is_one_write_error(full_run, tmp_path):
    out = str(tmp_path / "deleted")

    def say(message):
        if message.startswith("compiled in"):
            shutil.rmtree(out)
    with pytest.raises(runner.diskfull.WriteError) as err:
        runner.train(TINY, out, progress=False, say=say, tensorboard=False)
    assert err.value.gone and "the directory is gone (deleted, moved or unmounted)" in str(err.value)
    assert not os.path.exists(out)


def test_in_loop_evaluation_equals_separate_deterministic_episodes(full_run):
    """The overlapped evaluation is the protocol's: E greedy episodes of the frozen policy, from
    restarts keyed by the evaluation's index, rolled out here by `evaluate`'s program (no training
    loop) from the keys `loop.start_evaluation` gives evaluation i: fold_in(eval_key, i), split E
    ways, each split once more as the auto-reset splits an env's rng before its reset."""
    out, result = full_run
    agent = make_agent(TINY)
    fresh, env, layout = _fresh_carry(TINY, agent)
    carry, _ = rd.RunDir(out).restore(fresh, TINY)
    rollout = episodes.episodes_program(TINY, agent, env, TINY.eval_episodes)

    def evaluation(policy, index):
        """(S,) mean returns of evaluation `index` of every seed's `policy` (seeds on the leading axis)."""
        rng = jax.vmap(lambda k: jax.random.split(jax.random.fold_in(k, index), TINY.eval_episodes))(carry.eval_key)
        returns, _ = rollout(policy, jax.vmap(jax.vmap(lambda r: jax.random.split(r)[1]))(rng))
        return returns.mean(1)

    eval_rows = [r for r in result.rows if r["kind"] == "eval"]
    # Evaluation 0 ran the fresh carry's agents; the last K evaluations' frozen policies are in their slots.
    initial = loop.policies(agent, fresh.agents, TINY.seeds)
    assert layout.cohorts == 2
    for index in (0, 1, 2):
        frozen = initial if index == 0 else jax.tree.map(lambda x: x[:, index % layout.cohorts], carry.evals.policy)
        np.testing.assert_allclose(eval_rows[index]["eval_return"], evaluation(frozen, index), rtol=1e-4, atol=1e-3)


@dataclasses.dataclass(frozen=True)
class RandomAgent:
    """A second agent through the same loop: uniform actions, an update that only counts."""
    config: tuple = ()
    batch_spec: BatchSpec = BatchSpec(keys=("reward",))
    update_block: int = 1

    def init(self, key, obs_shape, action_size):
        return {"key": key, "updates": jnp.zeros((), jnp.int32), "action_size": jnp.zeros((action_size,))}

    def policy_params(self, state):
        return {"action_size": state["action_size"]}

    def act(self, policy, obs, key, deterministic=False):
        shape = obs.shape[:-3] + policy["action_size"].shape
        return jnp.zeros(shape) if deterministic else jax.random.uniform(key, shape, minval=-1, maxval=1)

    def update(self, state, batch, key):
        return {**state, "updates": state["updates"] + 1}, {"mean_reward": jnp.mean(batch["reward"])}

    def update_many(self, state, batches, keys):
        return protocol.scan_updates(self.update, state, batches, keys)

    def shared_axes(self, state):
        return jax.tree.map(lambda _: 0, state)


def test_a_second_agent_plugs_into_the_loop_with_one_update_every_other_iteration(tmp_path, monkeypatch):
    """Also: a first iteration of updates that runs past FIRST_UPDATE_NOTE_SECONDS says a lower bound
    on the time left while it runs, once, before the projection. (Here every wait for a chunk of
    updates polls once after 0.15 s, as a slow chunk's wait would; stopping.wait's own polling is
    tests/test_stopping.py's.)"""
    # One env and 0.5 updates per agent step (DrQ-v2's rate): one update every other iteration.
    cfg = dataclasses.replace(TINY, seeds=1, num_envs=1, frames=256, eval_every=256, ckpt_every=256, eval_episodes=1,
                              init_steps=8, updates_per_step=0.5)
    out = str(tmp_path / "random")
    monkeypatch.setattr(timeleft, "FIRST_UPDATE_NOTE_SECONDS", 0.1)
    wait = runner.stopping.wait

    def slow_wait(tree, on_poll=None):
        if on_poll is not None:
            time.sleep(0.15)
            on_poll(0.15)
        return wait(tree, on_poll=on_poll)
    monkeypatch.setattr(runner.stopping, "wait", slow_wait)
    said = []
    result = runner.train(cfg, out, agent=RandomAgent(), progress=False, say=said.append)
    assert result.complete
    notes = [m for m in said if m.startswith("note:")]
    running = [i for i, m in enumerate(notes) if "still running after" in m]
    warm = [i for i, m in enumerate(notes) if "warm-up done at frame 56" in m]  # iteration 7 is the first to update
    projected = [i for i, m in enumerate(notes) if "projected" in m]
    assert len(running) == 1 and warm[0] < running[0] < projected[0], notes
    assert "if each of the 25 left takes as long" in notes[running[0]]  # iterations 7..31
    train_row = [r for r in result.rows if r["kind"] == "train"][-1]
    assert set(train_row) >= {"mean_reward", "train_return"}
    assert 0 < train_row["mean_reward"][0] <= 8  # cartpole rewards, 8 control steps per agent step
    # 32 iterations of 8 frames; updates from iteration 7 on (8 agent steps in the buffer), on the odd
    # iterations 7, 9, ..., 31: 13 updates, counted by the agent itself and by the row.
    template, _, _ = _fresh_carry(cfg, RandomAgent())
    final, _ = rd.RunDir(out).restore(template, cfg)
    assert int(final.agents["updates"][0]) == 13 and train_row["updates"] == 13
    with pytest.raises(TypeError, match="lacks"):
        runner.train(cfg, str(tmp_path / "bad"), agent=object(), progress=False)
    assert not os.path.exists(tmp_path / "bad")


def _stats(**overrides):
    base = dict(metric_sums={"critic_loss": np.array([6.0, 9.0]), "style_infonce": np.array([0.0, 0.0])},
                metric_counts={"critic_loss": np.array([3.0, 3.0]), "style_infonce": np.array([0.0, 0.0])},
                update_iterations=np.int32(3), updates=np.int32(3), return_sum=np.array([30.0, 0.0]),
                episodes=np.array([2, 0]),
                physics_finite=np.array([True, True]))
    return loop.Stats(**{**base, **overrides})


def test_train_rows_hold_interval_means_by_hand():
    schedule = prepare.make_schedule(TINY)
    row = chunks.train_row(_stats(), 64, schedule, seconds=2.0, frames_in_interval=1024)
    assert row["critic_loss"] == [2.0, 3.0] and row["train_return"] == [15.0, None]
    assert row["style_infonce"] == [None, None]  # not computed in this interval: no value, not a zero
    assert row["frames"] == 1024 and row["fps_per_seed"] == 512.0 and row["updates"] == 3
    assert json.loads(json.dumps(row, allow_nan=False)) == row  # strict JSON
    chunks.check_finite(_stats(), None)  # a part that did not run is not a NaN


def test_nan_stops_training_naming_where():
    nan = _stats(metric_sums={"critic_loss": np.array([1.0, np.nan]), "style_infonce": np.zeros(2)})
    with pytest.raises(runner.TrainingError, match=r"NaN in critic_loss \(seeds \[1\]\)"):
        chunks.check_finite(nan, None)
    rows = [{"kind": "train", "frames": 512, "critic_loss": [0.5, 0.7], "actor_loss": [-2.0, -3.0]},
            {"kind": "eval", "frames": 512, "eval_return": [1.0, 2.0]},
            {"kind": "train", "frames": 1024, "critic_loss": [1e9, None], "actor_loss": [None, -3.0]}]
    with pytest.raises(runner.TrainingError) as err:
        chunks.check_finite(_stats(physics_finite=np.array([False, True])), "c", rows)
    line = str(err.value)
    assert line.startswith("NaN in the physics state of seed(s) [0] (the agent's actions were NaN: it diverged); "
                           "likely causes, in order: a learning rate too high (the --*-lr flags), then bfloat16")
    assert line.endswith("; the last finite train row (frames 512): critic_loss 0.6, actor_loss -2.5; "
                         "the newest checkpoint is c") and "\n" not in line


def test_evaluate_from_a_checkpoint_reads_the_agents_and_writes_returns_and_a_video(full_run, capsys):
    """`python -m cibc_jax.evaluate RUN`: the newest checkpoint, deterministic episodes per seed, the
    same returns twice, an older checkpoint by its frames, a larger video; bad input is one line."""
    out, _ = full_run
    assert evaluate.main([out, "--episodes", "2", "--video", "--video-size", "48"]) == 0
    printed = capsys.readouterr().out
    assert "seed 1: mean return" in printed and "eval_2048.json" in printed
    record = json.load(open(os.path.join(out, "eval_2048.json")))
    assert record["frames"] == 2048 and record["episodes"] == 2 and len(record["returns"]) == TINY.seeds
    assert all(0 <= r <= 1000 for seed in record["returns"] for r in seed)
    gif = Image.open(os.path.join(out, "eval_2048.gif"))
    assert gif.size == (48, 48) and gif.n_frames > 10  # (the gif merges repeated frames)
    again = evaluate.evaluate(out, episodes=2, say=lambda _: None)
    assert again["returns"] == record["returns"]  # deterministic: same policy, same episode keys
    older = evaluate.evaluate(out, frames=1536, episodes=2, say=lambda _: None)
    assert older["frames"] == 1536 and older["iteration"] == 96
    assert evaluate.main([out, "--frames", "100"]) == 2
    err = capsys.readouterr().err
    assert "no checkpoint at 100 frames" in err and "1536, 2048" in err and "Traceback" not in err
    assert evaluate.main([os.path.dirname(out), "--episodes", "2"]) == 2
    assert "no config.json" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:
        evaluate.main([out, "--episodes", "two"])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and err.count("\n") == 1 and err.startswith("error: argument --episodes")


def test_a_finished_run_says_it_is_complete_and_extends_only_with_more_frames(full_run, tmp_path, capsys):
    """A finished run with nothing to extend says so before building anything; another flag than
    --frames is refused. (Extending itself, rows kept, the grid continued and the config and
    checkpoints saying N, runs in tests/test_checkpoints.py on a run whose evaluations overlap.)"""
    from cibc_jax import train as cli
    out, first = full_run
    copy = str(tmp_path / "extended")
    shutil.copytree(out, copy)
    before = rd.read_rows(copy)
    assert cli.main(["--resume", copy, "--no-progress"]) == 0
    assert "already complete (2048 frames)" in capsys.readouterr().out
    assert cli.main(["--resume", copy, "--frames", "4096", "--batch-size", "16", "--no-progress"]) == 2
    assert "only a larger --frames extends a run" in capsys.readouterr().err
    assert rd.read_rows(copy) == before and rd.RunDir(copy).read_config() == TINY  # nothing touched


def _events(directory):
    """(tag, step, kind) of every summary value in a directory's TensorBoard event files."""
    import struct
    from tensorboardX.proto import event_pb2
    out = []
    for name in sorted(os.listdir(directory)):
        data = open(os.path.join(directory, name), "rb").read()
        at = 0
        while at < len(data):  # TFRecord: length (8), its crc (4), the record, its crc (4)
            (length,) = struct.unpack("<Q", data[at:at + 8])
            event = event_pb2.Event.FromString(data[at + 12:at + 12 + length])
            at += 16 + length
            for value in event.summary.value:
                out.append((value.tag, event.step, value.WhichOneof("value")))
    return out


def test_tensorboard_events_hold_each_seeds_scalars_and_the_pictures(full_run):
    out, result = full_run
    seed0, seed1 = (_events(os.path.join(out, "tb", f"seed_{s}")) for s in (0, 1))
    evals = sorted(step for tag, step, _ in seed1 if tag == "eval/return")
    assert evals == [0, 1024, 2048]
    assert {step for tag, step, _ in seed0 if tag == "train/critic_loss"} == {1024, 2048}
    rows = [r for r in result.rows if r["kind"] == "eval"]
    assert len(rows) == 3
    kinds = {tag: kind for tag, _, kind in seed0}
    assert kinds["eval/episode"] == "image" and kinds["transfer"] == "image" and kinds["eval/return"] == "simple_value"


# ---- evaluation under DMC-GB's colour shifts (`--eval-colors`): the tiny run with eval_colors=("hard",),
# stopped after 64 iterations and resumed, against the plain tiny run above.
# The colour run also probes its encoder at every evaluation (cibc_jax.probe, small): beside the
# evaluations, neither changes learning (the first test below).
CFG = dataclasses.replace(TINY, eval_colors=("hard",), probe_every=1024, probe_states=16, probe_settings=4)
SHIFTED = "eval_return_color_hard"


@pytest.fixture(scope="module")
def colour_run(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("colours") / "run")
    first = runner.train(CFG, out, progress=False, stop_after_iterations=64, say=lambda _: None)
    second = runner.train(CFG, out, resume=True, progress=False, say=lambda _: None)
    assert not first.complete and second.complete
    return out, first.rows + second.rows


def test_shifted_evaluation_leaves_learning_and_the_default_evaluation_alone(full_run, colour_run):
    """The shifted episodes only add envs (their own reset keys, their own colour rows): the training
    envs, the updates and the default-colour returns are the plain run's, row for row, through a
    stop and a resume."""
    _, plain = full_run
    _, rows = colour_run
    assert as_logged([{k: v for k, v in r.items() if k != SHIFTED} for r in rows if r["kind"] != "probe"]) == \
        as_logged(plain.rows)


def test_the_probe_beside_the_evaluations_reaches_rows_tensorboard_and_the_curve(colour_run):
    """--probe-every 1024: a probe row at frames 0, 1024 and 2048 (one through the stop and resume),
    each figure per seed, in metrics.jsonl, TensorBoard and a second panel of curve.png."""
    from PIL import Image

    from cibc_jax.probing.stats import METRICS
    out, rows = colour_run
    probes = sorted((r for r in rd.read_rows(out, "probe")), key=lambda r: r["frames"])
    assert [r["frames"] for r in probes] == [0, 1024, 2048] and probes == sorted(
        (r for r in rows if r["kind"] == "probe"), key=lambda r: r["frames"])
    for r in probes:
        assert all(len(r[m]) == TINY.seeds for m in METRICS)
        assert all(v is None or np.isfinite(v) for m in METRICS for v in r[m])
    tags = {tag for tag, _, _ in _events(os.path.join(out, "tb", "seed_1"))}
    assert {f"probe/{m}" for m in METRICS} <= tags
    assert Image.open(os.path.join(out, rd.CURVE)).size[1] > 800    # two panels (one is about 500 px high)


def test_each_evaluation_reports_the_shift_per_seed_everywhere(colour_run):
    out, rows = colour_run
    evals = sorted((r for r in rows if r["kind"] == "eval"), key=lambda r: r["frames"])
    assert [r["frames"] for r in evals] == [0, 1024, 2048]
    for r in evals:
        assert len(r[SHIFTED]) == TINY.seeds and all(0 <= v <= 1000 for v in r[SHIFTED])
    assert any(r[SHIFTED] != r["eval_return"] for r in evals)   # other colours, other episodes
    # TensorBoard, run_summary and the curve carry the shifted curve beside the default one.
    tags = _events(os.path.join(out, "tb", "seed_1"))
    assert sorted(step for tag, step, _ in tags if tag == "eval/return_color_hard") == [0, 1024, 2048]
    import importlib.util
    spec = importlib.util.spec_from_file_location(
        "run_summary", os.path.join(TESTS, "..", "experiments", "run_summary.py"))
    summary = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(summary)
    s = summary.summarise(out)
    assert [f for f, _ in s["evals_color_hard"]] == [0, 1024, 2048] and s["final_eval_color_hard"] == evals[-1][SHIFTED]
    assert rd.eval_keys(out) == ["eval_return", SHIFTED]
    frames, returns = rd.eval_curve(out, SHIFTED)
    np.testing.assert_array_equal(returns, [r[SHIFTED] for r in evals])
    assert os.path.getsize(os.path.join(out, rd.CURVE)) > 0


def test_in_loop_shifted_episodes_are_evaluates_episodes_under_the_set(colour_run):
    """Evaluation i's shifted envs restart from the default ones' keys (fold_in(eval_key, i), split E
    ways, split once more by the auto-reset) and draw their setting from that key: `evaluate`'s
    program under `--colors hard` from the same keys gives the same returns."""
    out, rows = colour_run
    agent = make_agent(CFG)
    env = envs.make(CFG.task, **CFG.env_kwargs())
    layout = prepare.layout_of(CFG, prepare.make_schedule(CFG), env)
    fresh = prepare.fresh_carry(CFG, agent, env, layout, seeds.resolve_devices("all", CFG.seeds))
    carry, _ = rd.RunDir(out).restore(fresh, CFG)
    shifted_env = envs.make(CFG.task, **episodes.env_kwargs(CFG, "hard"))
    rollout = episodes.episodes_program(CFG, agent, shifted_env, CFG.eval_episodes, "hard")
    evals = sorted((r for r in rows if r["kind"] == "eval"), key=lambda r: r["frames"])
    initial = loop.policies(agent, fresh.agents, CFG.seeds)
    for index in (0, 2):
        frozen = initial if index == 0 else jax.tree.map(lambda x: x[:, index % layout.cohorts], carry.evals.policy)
        rng = jax.vmap(lambda k: jax.random.split(jax.random.fold_in(k, index), CFG.eval_episodes))(carry.eval_key)
        returns, _ = rollout(frozen, jax.vmap(jax.vmap(lambda r: jax.random.split(r)[1]))(rng))
        np.testing.assert_allclose(evals[index][SHIFTED], returns.mean(1), rtol=1e-4, atol=1e-3)


def test_evaluate_from_a_checkpoint_under_colours_names_the_shift(colour_run, capsys):
    out, _ = colour_run
    assert evaluate.main([out, "--colors", "hard", "--episodes", "2", "--video"]) == 0
    printed = capsys.readouterr().out
    assert "under DMC-GB color_hard" in printed and "eval_2048_color_hard.json" in printed
    record = json.load(open(os.path.join(out, "eval_2048_color_hard.json")))
    assert record["colors"] == "hard" and record["episodes"] == 2 and len(record["returns"]) == TINY.seeds
    assert os.path.getsize(os.path.join(out, "eval_2048_color_hard.gif")) > 0
    with pytest.raises(SystemExit) as exit_:
        evaluate.main([out, "--colors", "medium"])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and err.count("\n") == 1 and "invalid choice: 'medium'" in err


# ---- disk and file-system faults for real (root: a small tmpfs, a read-only mount; skipped elsewhere)
@contextlib.contextmanager
def _tmpfs(path, size: str):
    os.makedirs(path, exist_ok=True)
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                                           capture_output=True).returncode != 0:
        pytest.skip("mounting a tmpfs needs root (CI runs as root)")
    try:
        yield str(path)
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


def _cli(*args):
    env = dict(os.environ, PYTHONUNBUFFERED="1")   # the suite's compilation cache: tests/conftest.py
    return subprocess.run([sys.executable, "-m", "cibc_jax.train", *args], capture_output=True, text=True, env=env,
                          timeout=900)


def _cli_filling_the_disk(disk: str, leave: int, *args):
    """The CLI, with the disk filled (a file) right after the run's checkpoint estimate passed, so that
    `leave` bytes are left: (return code, stderr)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")   # the suite's compilation cache: tests/conftest.py
    proc = subprocess.Popen([sys.executable, "-m", "cibc_jax.train", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, env=env)
    lines = []
    for line in proc.stderr:
        lines.append(line)
        if line.startswith("checkpoints: about"):
            with open(os.path.join(disk, "filler"), "wb") as f:
                f.write(b"\0" * max(0, shutil.disk_usage(disk).free - leave))
            break
    lines.append(proc.stderr.read())
    return proc.wait(timeout=900), "".join(lines)


def test_a_full_disk_stops_in_one_line_and_a_resume_after_freeing_space_continues_bit_for_bit(full_run, tmp_path):
    """The tiny run on a 60 MB disk, which its checkpoints' estimate fits (no --ignore-disk-space);
    then the disk fills (another writer) so that its second checkpoint does not fit. One `error:`
    line (what, where, the room left, the checkpoint to resume from and the command), exit 2, no
    traceback and no asyncio noise; the intact checkpoint stays and no partial folder does. With more
    room (and a leftover of a killed save planted), the resume says what it removed in one line and
    logs exactly the uninterrupted run's rows."""
    _, full = full_run
    with _tmpfs(tmp_path / "disk", "60m") as disk:
        out = os.path.join(disk, "run")
        code, stderr = _cli_filling_the_disk(disk, 18_000_000, *TINY_FLAGS, "--out", out, "--no-progress")
        first = subprocess.CompletedProcess([], code, "", stderr)
        errors = [line for line in first.stderr.splitlines() if line.startswith("error:")]
        assert first.returncode == 2 and len(errors) == 1, first.stderr[-3000:]
        assert errors[0].startswith(f"error: disk full writing a checkpoint in {out}/checkpoints (needs about ")
        assert f"free); the newest intact checkpoint is {out}/checkpoints/iter_" in errors[0]
        assert errors[0].endswith(f"-m cibc_jax.train --resume {out}")
        assert "Traceback" not in first.stderr and "Exception ignored" not in first.stderr
        assert [line for line in first.stderr.splitlines() if line.startswith("checkpoints:")][0].startswith(
            "checkpoints: about 13.7 MB each")
        kept = rd.RunDir(out).checkpoints()
        assert kept and sorted(os.listdir(os.path.join(out, rd.CHECKPOINTS))) == [os.path.basename(p) for _, p in kept]
        os.makedirs(os.path.join(out, rd.CHECKPOINTS, "iter_000000096.tmp.orbax-checkpoint-tmp-1"))   # a killed save
        subprocess.run(["mount", "-o", "remount,size=300m", disk], check=True)
        second = _cli("--resume", out, "--no-progress")
        assert second.returncode == 0, second.stderr[-3000:]
        notes = [line for line in second.stderr.splitlines() if "checkpoint saves that did not end" in line]
        assert len(notes) == 1 and "iteration 96: no whole copy; removed iter_000000096.tmp.orbax-checkpoint-tmp-1" \
            in notes[0]
        assert "Attempted to create temporary directory" not in second.stderr and "Traceback" not in second.stderr
        assert as_logged(rd.read_rows(out)) == as_logged(full.rows)


def test_evaluate_on_a_read_only_run_is_one_line_and_out_writes_elsewhere(full_run, tmp_path, capsys):
    source, _ = full_run
    with _tmpfs(tmp_path / "ro", "100m") as mounted:
        run = os.path.join(mounted, "run")
        shutil.copytree(source, run, ignore=shutil.ignore_patterns("tb"))
        subprocess.run(["mount", "-o", "remount,ro", mounted], check=True)
        assert evaluate.main([run, "--episodes", "2"]) == 2
        err = capsys.readouterr().err
        assert err.strip() == (f"error: cannot write the evaluation's record in {run}: the run directory is "
                               "read-only; pass --out DIR to write it elsewhere")
        elsewhere = str(tmp_path / "elsewhere")
        assert evaluate.main([run, "--episodes", "2", "--out", elsewhere]) == 0
        assert json.load(open(os.path.join(elsewhere, "eval_2048.json")))["episodes"] == 2


def test_probe_reads_a_checkpoint_and_writes_its_record(full_run, colour_run, tmp_path, capsys):
    """`python -m cibc_jax.probe RUN` on the tiny run's newest checkpoint: its trained and its initial
    encoders (the run's own frame-0 agents) at every layer, the summary with intervals, the commit
    of the probe's code, a table; two runs on their pooled states, each with its difference from the
    other. (Its time: docs/BENCHMARKS.md.)"""
    from cibc_jax import probe
    out, _ = full_run
    colour, _ = colour_run
    # The colour run's probe settings (its programs are in the compilation cache by now).
    assert probe.main([out, "--states", "16", "--episodes", "8", "--settings", "4", "--out", str(tmp_path)]) == 0
    record = json.loads((tmp_path / "probe_2048.json").read_text())
    assert record["frames"] == 2048 and record["agent"] == "sac" and record["cibc"] == {"style": True, "content": True}
    assert record["states_from"] == [out] and record["probe_commit"] and record["pooled"]["states"] == 2 * 8 * 2
    layers = {"pixels", "conv", "representation", "action", "q"}
    for kind in ("trained", "initial", "trained_minus_initial"):
        assert set(record["summary"][kind]) == layers
    for kind in ("trained", "initial"):
        assert len(record["per_seed"][kind]) == TINY.seeds and set(record["per_seed"][kind][0]) == layers
    # The initial encoders are the run's own first agents (what evaluation 0 ran): the same draw, to
    # the last bits that two separately compiled programs may round differently (XLA:CPU at the
    # tests' -O0 differs by ~1e-7; another key's draw differs by the weights' whole size).
    source = probe.load_source(out, None, lambda m: None)
    first, _, _ = _fresh_carry(TINY, make_agent(TINY))
    chex.assert_trees_all_close(jax.device_get(source["initial"]), jax.device_get(first.agents), rtol=1e-5, atol=1e-6)
    text = capsys.readouterr().out
    assert "style sensitivity" in text and "trained - initial" in text and "wrote" in text
    assert probe.main([out, "--checkpoint", "999"]) == 2 and "no checkpoint at 999 frames" in capsys.readouterr().err
    # Two runs: one pooled set of states, each run's record with its difference from the other.
    both = tmp_path / "both"
    assert probe.main([out, colour, "--states", "16", "--episodes", "8", "--settings", "4", "--out", str(both)]) == 0
    names = sorted(os.listdir(both))
    assert names == ["probe_2048_1_run.json", "probe_2048_2_run.json"]
    pair = [json.loads((both / n).read_text()) for n in names]
    assert all(p["pooled"]["states"] == 2 * 2 * 8 * 2 and len(p["paired"]) == 1 for p in pair)

def test_every_picture_of_a_run_reads_whole(full_run, tmp_path, monkeypatch):
    """curve.png, transfer.png (both drawn again from the tiny run: its rows, its final agents) and
    eval.gif's first frame: no title, label, legend or tick text of a figure extends past its canvas
    (matplotlib's window extents against the canvas, at each figure's saved size)."""
    import matplotlib.figure

    from cibc_jax.run import artefacts, finish

    out, _ = full_run
    clipped, saved = {}, matplotlib.figure.Figure.savefig

    def spy(fig, path, *args, **kwargs):
        clipped[os.path.basename(path)] = artefacts.clipped_text(fig)
        return saved(fig, path, *args, **kwargs)
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", spy)
    copy = str(tmp_path / "run")
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("checkpoints", "tb"))
    artefacts.learning_curve(copy)
    agent = make_agent(TINY)
    fresh, env, _ = _fresh_carry(TINY, agent)
    carry, _ = rd.RunDir(out).restore(fresh, TINY)
    finish.final_artefacts(TINY, agent, env, carry, rd.RunDir(copy))
    assert clipped == {rd.CURVE: [], rd.TRANSFER: []}
    with Image.open(os.path.join(copy, rd.VIDEO)) as gif:
        first = np.asarray(gif.convert("RGB"))
    assert first.shape == (TINY.height, TINY.width, 3) and first.std() > 0   # a whole frame, not a blank one
