"""The run directory: named checkpoints restored strictly, fallback from unreadable ones, rows, the lock."""
import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cibc_jax.run import run_dir as rd
from tiny import TINY
from paths import TESTS


def tree(scale=1.0):
    return {"agents": {"critic": {"w": jnp.arange(6.0).reshape(2, 3) * scale}, "step": jnp.int32(7)},
            "buffers": {"frames": jnp.ones((2, 4), jnp.uint8)}, "empty": jnp.zeros((0, 3))}


@pytest.fixture
def run(tmp_path):
    r = rd.RunDir(str(tmp_path / "run"))
    r.create()
    for it in (1, 2, 3):
        r.save(tree(it), it, {"config": TINY.to_dict()}, keep=2)
    return r


def test_newest_k_checkpoints_are_kept_and_restore_by_name(run):
    assert [it for it, _ in run.checkpoints()] == [2, 3]
    restored, iteration = run.restore(tree(), TINY)
    assert iteration == 3
    np.testing.assert_array_equal(restored["agents"]["critic"]["w"], np.arange(6.0).reshape(2, 3) * 3)
    assert restored["empty"].shape == (0, 3)
    # Names, not positions: the same leaves in another order of the tree still restore.
    swapped = {"buffers": tree()["buffers"], "empty": tree()["empty"], "agents": tree()["agents"]}
    again, _ = run.restore(swapped, TINY)
    np.testing.assert_array_equal(again["agents"]["critic"]["w"], restored["agents"]["critic"]["w"])


@pytest.mark.parametrize("template, message", [
    ({**tree(), "extra_leaf": jnp.zeros(2)}, "missing extra_leaf"),
    ({k: v for k, v in tree().items() if k != "buffers"}, "unexpected buffers/frames"),
    ({**tree(), "agents": {"critic": {"w": jnp.zeros((3, 2))}, "step": jnp.int32(0)}},
     r"mismatched agents/critic/w \(2, 3\)/float32 != \(3, 2\)/float32"),
    ({**tree(), "buffers": {"frames": jnp.ones((2, 4), jnp.float32)}}, "mismatched buffers/frames"),
    ({**tree(), "empty": jnp.zeros((0, 4))}, r"mismatched empty \(0, 3\) != \(0, 4\)"),
])
def test_a_mismatched_template_is_a_one_line_error_naming_the_leaf(run, template, message):
    with pytest.raises(rd.CheckpointError, match=message) as err:
        run.restore(template, TINY)
    assert "\n" not in str(err.value)
    assert [it for it, _ in run.checkpoints()] == [2, 3]  # nothing moved or re-initialised


def test_another_config_is_refused_naming_the_field(run):
    other = dataclasses.replace(TINY, batch_size=16)
    with pytest.raises(rd.CheckpointError, match="batch_size: 32 != 16"):
        run.restore(tree(), other)


def _largest_data_file(path):
    files = [os.path.join(root, n) for root, _, names in os.walk(path) for n in names if n != "meta.json"]
    return max(files, key=os.path.getsize)


def _corrupt(path, how):
    """garbage/truncate: every file; the others: the largest data file alone (metadata intact)."""
    if how in ("truncate_largest", "delete_largest", "random_largest"):
        target = _largest_data_file(path)
        if how == "truncate_largest":
            os.truncate(target, os.path.getsize(target) // 2)
        elif how == "delete_largest":
            os.remove(target)
        else:
            with open(target, "r+b") as f:
                f.write(np.random.default_rng(0).integers(0, 256, os.path.getsize(target), np.uint8).tobytes())
        return
    for root, _, files in os.walk(path):
        for name in files:
            full = os.path.join(root, name)
            if how == "garbage":
                with open(full, "wb") as f:
                    f.write(b"garbage")
            elif how == "truncate" and name != "meta.json":
                os.truncate(full, 0)


def big_tree(scale=1.0):
    """A tree whose buffers dominate the checkpoint's data files, as a run's replay does."""
    return {**tree(scale), "buffers": {"frames": (jnp.arange(200_000) % 251).astype(jnp.uint8).reshape(400, 500)
                                       + jnp.uint8(scale)}}


@pytest.mark.parametrize("how", ["garbage", "truncate", "truncate_largest", "delete_largest", "random_largest"])
def test_an_unreadable_newest_checkpoint_falls_back_to_the_previous_one(tmp_path, how, capfd):
    run = rd.RunDir(str(tmp_path / "run"))
    run.create()
    for it in (1, 2, 3):
        run.save(big_tree(it), it, {"config": TINY.to_dict()}, keep=2)
    newest = run.checkpoints()[-1][1]
    _corrupt(newest, how)
    warnings = []
    restored, iteration = run.restore(big_tree(), TINY, warn=warnings.append)
    assert iteration == 2
    np.testing.assert_array_equal(restored["agents"]["critic"]["w"], np.arange(6.0).reshape(2, 3) * 2)
    np.testing.assert_array_equal(restored["buffers"]["frames"], np.asarray(big_tree(2)["buffers"]["frames"]))
    assert len(warnings) == 1 and newest in warnings[0] and "iter_000000002" in warnings[0]
    assert "\n" not in warnings[0]
    assert os.path.isdir(newest + ".unreadable")  # kept for the user, out of the way
    out, err = capfd.readouterr()
    assert len(err.splitlines()) < 3, err[-2000:]  # no TensorStore wall


def test_a_second_damage_of_the_same_iteration_takes_a_free_quarantine_name(tmp_path):
    """iter_3 damaged, set aside, saved again and damaged again: `iter_3.unreadable.2`, no OSError;
    the unreadable ones go once every checkpoint kept is newer."""
    run = rd.RunDir(str(tmp_path / "run"))
    run.create()
    for it in (1, 2):
        run.save(tree(it), it, {"config": TINY.to_dict()}, keep=2)
    for round_ in (1, 2):
        run.save(tree(3), 3, {"config": TINY.to_dict()}, keep=2)
        _corrupt(run.checkpoints()[-1][1], "garbage")
        _, iteration = run.restore(tree(), TINY, warn=lambda m: None)
        assert iteration == 2
    names = sorted(os.listdir(run.checkpoint_dir))
    assert names == ["iter_000000002", "iter_000000003.unreadable", "iter_000000003.unreadable.2"]
    for it in (4, 5):
        run.save(tree(it), it, {"config": TINY.to_dict()}, keep=2)
    assert sorted(os.listdir(run.checkpoint_dir)) == ["iter_000000004", "iter_000000005"]


@pytest.mark.parametrize("intact", [True, False])
def test_a_corrupt_checkpoint_leaves_no_traceback_on_stderr_at_exit(tmp_path, intact):
    """In a process of its own, as the CLI runs: one line (the warning, or the error when no
    checkpoint is intact), no asyncio/TensorStore traceback at exit."""
    import subprocess
    import sys
    script = f"""
import sys
sys.path[:0] = [{TESTS!r}, {os.path.join(TESTS, "run")!r}]
from test_run_dir import big_tree, _corrupt
from tiny import TINY
from cibc_jax.run import run_dir as rd
r = rd.RunDir({str(tmp_path / "run")!r}); r.create()
for it in (1, 2):
    r.save(big_tree(it), it, {{"config": TINY.to_dict()}}, keep=2)
for _, path in r.checkpoints()[-1 if {intact!r} else 0:]:
    _corrupt(path, "truncate_largest")
try:
    _, it = r.restore(big_tree(), TINY, warn=lambda m: print(m, file=sys.stderr))
    print("restored", it)
except rd.CheckpointError as err:
    print(f"error: {{err}}", file=sys.stderr)
    sys.exit(2)
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    if intact:
        assert done.returncode == 0 and "restored 1" in done.stdout, done.stderr[-3000:]
        assert len(lines) == 1 and lines[0].startswith("warning: checkpoint"), done.stderr[-3000:]
    else:
        assert done.returncode == 2, done.stderr[-3000:]
        assert len(lines) == 1 and lines[0].startswith("error: checkpoint"), done.stderr[-3000:]
        assert "no intact checkpoint" in lines[0] and "(and 1 older one(s))" in lines[0]


def test_the_agents_alone_restore_from_a_checkpoint(run):
    agents, iteration = run.restore(tree()["agents"], TINY, part="agents", quarantine=False)
    assert iteration == 3 and set(agents) == {"critic", "step"}
    np.testing.assert_array_equal(agents["critic"]["w"], np.arange(6.0).reshape(2, 3) * 3)
    older, iteration = run.restore(tree()["agents"], TINY, part="agents", iteration=2)
    assert iteration == 2 and float(older["critic"]["w"][0, 1]) == 2.0
    with pytest.raises(rd.CheckpointError, match="no checkpoint of iteration 1"):
        run.restore(tree()["agents"], TINY, part="agents", iteration=1)


def test_no_readable_checkpoint_is_one_line(tmp_path):
    r = rd.RunDir(str(tmp_path / "one"))
    r.create()
    r.save(tree(), 5, {"config": TINY.to_dict()}, keep=2)
    _corrupt(r.checkpoints()[-1][1], "garbage")
    with pytest.raises(rd.CheckpointError, match="unreadable.*no intact checkpoint") as err:
        r.restore(tree(), TINY)
    assert "\n" not in str(err.value)
    with pytest.raises(rd.CheckpointError, match="no checkpoint in"):
        rd.RunDir(str(tmp_path / "empty")).restore(tree(), TINY)


def test_rows_after_a_checkpoint_move_aside_not_away(tmp_path):
    r = rd.RunDir(str(tmp_path / "rows"))
    r.create()
    r.append_rows([{"kind": "train", "iteration": 64, "logged_at": 64},
                   {"kind": "eval", "eval": 0, "iteration": 64, "logged_at": 100},
                   {"kind": "train", "iteration": 128, "logged_at": 128}])
    assert r.drop_rows_after(64) == 2
    assert [row["logged_at"] for row in r.read_rows()] == [64]
    dropped = [json.loads(line) for line in open(r.file(rd.DROPPED))]
    assert [row["logged_at"] for row in dropped] == [100, 128]
    with pytest.raises(ValueError):  # rows are strict JSON: NaN is written as null by the caller
        r.append_rows([{"x": float("nan")}])


def test_a_second_process_on_the_same_directory_is_refused(tmp_path):
    first, second = rd.RunDir(str(tmp_path / "locked")), rd.RunDir(str(tmp_path / "locked"))
    first.lock()
    try:
        with pytest.raises(rd.RunDirError, match=f"in use by another process \\(pid {os.getpid()}\\)"):
            second.lock()
    finally:
        first.unlock()
    second.lock()  # free again once the first lets go
    second.unlock()


def test_unusable_directories_are_refused_before_anything_is_written(tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("x")
    with pytest.raises(rd.RunDirError, match="is a file"):
        rd.RunDir(str(afile)).check_usable()
    with pytest.raises(rd.RunDirError, match="cannot be created"):
        rd.RunDir("/proc/cibc_jax_cannot_be_here/run").create()
    with pytest.raises(rd.RunDirError, match="no config.json"):
        rd.RunDir(str(tmp_path)).read_config()
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(rd.RunDirError, match="not valid JSON"):
        rd.RunDir(str(tmp_path)).read_config()
    (tmp_path / "config.json").write_text(json.dumps({**TINY.to_dict(), "colour": "red"}))
    with pytest.raises(rd.RunDirError, match="unknown config field"):
        rd.RunDir(str(tmp_path)).read_config()


def test_named_leaves_follow_the_pytree_path():
    arrays, empty = rd.named(tree())
    assert set(arrays) == {"agents", "buffers"} and set(arrays["agents"]) == {"critic", "step"}
    assert empty == {"empty": [[0, 3], "float32"]}
    shapes, _ = rd.named(jax.eval_shape(tree))  # templates may be shapes only
    assert shapes["agents"]["critic"]["w"].shape == (2, 3)
