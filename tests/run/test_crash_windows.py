"""A run of the README's tiny line killed (SIGKILL) at each step that changes its directory: of a
checkpoint save, of an --overwrite up to the new run's first checkpoint, and of the recovery that
the next start runs after either, killed itself at each of its steps. After any of these the next
start leaves one whole run: the old one or the new one (config, rows and checkpoints of the same
run, never a mixture), every checkpoint no older than the last save that completed, bit for bit,
and no leftover folder. Each case runs in a process forked from one that imported orbax once
(tests/crash_run.py): about 0.1 s a case.

Also: the order of a save's syncs (what a power cut can undo is never what a removal relies on),
and the recovery of a published checkpoint that a power cut left damaged beside a whole `.old`.
"""
import dataclasses
import json
import os
import shutil

import jax
import numpy as np
import pytest

import crash_run
from cibc_jax.run import checkpoint_files, checkpoints, durable, driver as runner
from cibc_jax.run import prepare, finish
from cibc_jax import envs
from cibc_jax import train as cli
from cibc_jax.program import seeds
from cibc_jax.run import run_dir as rd
from cibc_jax.agent import make_agent

pytestmark = pytest.mark.slow   # the tiny line's fresh carry (~20 s) and ~300 forked cases

README_TINY = ["--task", "walker_walk", "--agent", "drqv2", "--frames", "256", "--num-envs", "2", "--init-steps", "32",
               "--batch-size", "16", "--size", "32", "--hidden-dim", "32"]
OLD_ROWS = [{"kind": "eval", "eval": 0, "iteration": 0, "frames": 0, "logged_at": 1, "eval_return": [1.0]},
            {"kind": "train", "iteration": 64, "frames": 256, "logged_at": 64, "critic_loss": [0.5]}]
NEW_ROWS = [{"kind": "eval", "eval": 0, "iteration": 0, "frames": 0, "logged_at": 1, "eval_return": [7.0]}]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """The tiny line's config and fresh carry (by checkpoint name, in an npz), and the old run: its
    config, rows and checkpoints of iterations 32 (tree + 0) and 64 (tree + 1)."""
    root = tmp_path_factory.mktemp("crash")
    cfg = cli.config_from_flags(vars(cli.build_parser().parse_args(README_TINY)))
    agent = make_agent(cfg)
    env = envs.make(cfg.task, **cfg.env_kwargs())
    layout = prepare.layout_of(cfg, prepare.make_schedule(cfg), env)
    carry = prepare.fresh_carry(cfg, agent, env, layout, seeds.resolve_devices("all", cfg.seeds))
    flat = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(carry)[0]:
        flat[checkpoints._leaf_name(path)] = np.asarray(leaf)
    npz = str(root / "tree.npz")
    np.savez(npz, **flat)
    old = rd.RunDir(str(root / "old"))
    old.create()
    old.write_config(cfg)
    old.append_rows(OLD_ROWS)
    for it, shift in ((32, 0.0), (64, 1.0)):
        old.save(crash_run.load_tree(npz, shift), it, {"config": cfg.to_dict(), "shift": shift}, cfg.keep_checkpoints)
    new_cfg = dataclasses.replace(cfg, seed=1)
    return {"root": root, "npz": npz, "cfg": cfg, "new_cfg": new_cfg, "old": old.path, "ctx": crash_run.children()}


def _restored(world, directory, iteration):
    template = crash_run.load_tree(world["npz"], 0.0)
    tree, it, _ = checkpoints.restore(directory, template, world["cfg"] if iteration != 16 else world["new_cfg"],
                                      warn=pytest.fail, iteration=iteration, quarantine=False)
    return tree


def _restores_as(world, tree):
    """Which tree + shift a restored tree is, bit for bit (None: neither)."""
    for shift in (0.0, 1.0, 2.0, 3.0):
        want = crash_run.load_tree(world["npz"], shift)
        if all(np.array_equal(a, b, equal_nan=np.asarray(a).dtype.kind == "f")
               for a, b in zip(jax.tree.leaves(want), jax.tree.leaves(tree))):
            return shift
    return None


def _shift_of(world, directory, iteration):
    """The shift of the tree that the checkpoint of `iteration` holds, where every one of its files is
    the one that save wrote (sizes and CRC-32 against its meta.json: bit for bit); one case in 20 is
    also read back by orbax and compared with that tree."""
    path = os.path.join(directory, f"iter_{iteration:09d}")
    assert checkpoint_files.verifies(path), f"{path} does not verify"
    shift = checkpoint_files.read_meta(path)["shift"]
    world["reads"] = world.get("reads", 0) + 1
    if world["reads"] % 20 == 1:
        assert _restores_as(world, _restored(world, directory, iteration)) == shift
    return shift


def _which_run(world, path):
    """'old' or 'new' where the directory holds that run whole (config, rows, checkpoints and nothing
    else of a save or a replacement); AssertionError naming what is mixed otherwise."""
    run = rd.RunDir(path)
    assert not os.path.exists(run.aside), f"{run.aside} is left"
    base = os.path.basename(os.path.realpath(path))
    left = [n for n in os.listdir(os.path.dirname(os.path.realpath(path))) if n.startswith(base + ".")]
    assert not left, f"left beside the run: {left}"
    config = run.read_config()
    which = "old" if config == world["cfg"] else "new" if config == world["new_cfg"] else None
    assert which, "config.json is neither run's"
    assert rd.read_rows(path) == (OLD_ROWS if which == "old" else NEW_ROWS), f"rows of another run beside the {which} config"
    names = sorted(os.listdir(run.checkpoint_dir))
    want = {"old": [(32, 0.0), (64, 1.0)], "new": [(16, 3.0)]}[which]
    assert names == [f"iter_{it:09d}" for it, _ in want], (which, names)
    for it, shift in want:
        assert _shift_of(world, run.checkpoint_dir, it) == shift, (which, it)
    return which


def _trace(world, fn, *args):
    trace = str(world["root"] / "trace.json")
    if os.path.exists(trace):
        os.remove(trace)
    assert crash_run.run_child(world["ctx"], fn, *args, None, "before", trace) == 0
    return json.load(open(trace)) if os.path.exists(trace) else []


def _kills(names):
    """(index, mode) of every kill point: before each step, and midway through removals and meta.json."""
    out = []
    for i, name in enumerate(names):
        out.append((i, "before"))
        if name.startswith(("remove_tree", "meta.json")):
            out.append((i, "midway"))
    return out


def _kill(world, fn, args, kill):
    code = crash_run.run_child(world["ctx"], fn, *args, kill[0], kill[1], None)
    assert code == -9, (fn.__name__, kill, code)


def _each_recovery(world, state_dir, check):
    """Recovery of `state_dir` killed at each of its steps, then a whole one: `check(path)` holds after each."""
    for kill in [None] + _kills(_trace(world, crash_run.recover, _copy(world, state_dir, "trace_state"))):
        case = _copy(world, state_dir, "recovering")
        if kill is not None:
            _kill(world, crash_run.recover, (case,), kill)
        assert crash_run.run_child(world["ctx"], crash_run.recover, case, None, "before", None) == 0
        check(case, kill)
        assert crash_run.run_child(world["ctx"], crash_run.recover, case, None, "before", None) == 0
        check(case, kill)   # a second start changes nothing


def _copy(world, source, name):
    target = str(world["root"] / name)
    shutil.rmtree(target, ignore_errors=True)
    if os.path.exists(target + rd.ASIDE):
        shutil.rmtree(target + rd.ASIDE)
    if os.path.isdir(source):   # a kill between an overwrite's rename and its new folder leaves none
        shutil.copytree(source, target, ignore=shutil.ignore_patterns(rd.LOCK), copy_function=_link_data)
    if os.path.isdir(source + rd.ASIDE):
        shutil.copytree(source + rd.ASIDE, target + rd.ASIDE, ignore=shutil.ignore_patterns(rd.LOCK),
                        copy_function=_link_data)
    return target


def _link_data(src, dst):
    """A checkpoint's array files as hard links (never written in place: renamed or removed whole);
    everything else (rows, configs, meta.json) copied."""
    if os.sep + "ocdbt.process_" in src and not src.endswith(".json"):
        os.link(src, dst)
    else:
        shutil.copy2(src, dst)


def test_a_kill_at_any_step_of_a_same_iteration_save_then_of_its_recovery_loses_nothing(world):
    """Iteration 64 saved again (tree + 2: a stop, then the end): the newest whole copy of 64 survives,
    32 is untouched."""
    args = lambda case: (case, world["npz"], 2.0, 64, world["cfg"].to_dict(), 2)  # noqa: E731
    steps = _trace(world, crash_run.save, *args(_copy(world, world["old"], "traced")))
    assert [s.split()[0] for s in steps] == ["make_dir", "arrays", "meta.json", "replace", "replace", "remove_tree"], steps
    meta = next(i for i, s in enumerate(steps) if s.startswith("meta.json"))   # its end: the new copy is whole
    for kill in _kills(steps):
        state = _copy(world, world["old"], "killed")
        _kill(world, crash_run.save, args(state), kill)

        def check(path, recovery_kill, kill=kill):
            run = rd.RunDir(path)
            assert sorted(os.listdir(run.checkpoint_dir)) == ["iter_000000032", "iter_000000064"], (kill, recovery_kill)
            assert _shift_of(world, run.checkpoint_dir, 32) == 0.0
            # Killed before meta.json was whole: the previous save of 64; after: the new one.
            got = _shift_of(world, run.checkpoint_dir, 64)
            assert got == (1.0 if kill[0] <= meta else 2.0), (steps[kill[0]], kill, recovery_kill, got)
        _each_recovery(world, state, check)


def test_a_kill_during_a_new_iterations_save_keeps_the_one_before_or_the_new_one_whole(world):
    args = lambda case: (case, world["npz"], 2.0, 96, world["cfg"].to_dict(), 2)  # noqa: E731
    steps = _trace(world, crash_run.save, *args(_copy(world, world["old"], "traced")))
    assert [s.split()[0] for s in steps] == ["make_dir", "arrays", "meta.json", "replace", "remove_tree"], steps
    meta = next(i for i, s in enumerate(steps) if s.startswith("meta.json"))
    for kill in _kills(steps):
        state = _copy(world, world["old"], "killed")
        _kill(world, crash_run.save, args(state), kill)

        def check(path, recovery_kill, kill=kill):
            run = rd.RunDir(path)
            have = [it for it, _ in run.checkpoints()]
            assert sorted(os.listdir(run.checkpoint_dir)) == [f"iter_{it:09d}" for it in have], (kill, recovery_kill)
            if kill[0] > meta:   # whole once meta.json is: published (by the save or the recovery); 32 pruned or not yet
                assert have in ([64, 96], [32, 64, 96]), (steps[kill[0]], kill, recovery_kill, have)
                assert _shift_of(world, run.checkpoint_dir, 96) == 2.0
            else:
                assert have == [32, 64], (steps[kill[0]], kill, recovery_kill, have)
            assert _shift_of(world, run.checkpoint_dir, 64) == 1.0
        _each_recovery(world, state, check)


def test_a_kill_at_any_step_of_an_overwrite_leaves_the_old_run_or_the_new_one(world):
    """`--overwrite` up to the new run's first checkpoint (iteration 16, tree + 3), killed at each
    step, then the next start's recovery killed at each of its steps: the old run, whole, while the
    new one has no whole checkpoint; the new run, whole, from the moment its first one is published."""
    args = lambda case: (case, world["npz"], 3.0, world["new_cfg"].to_dict(), NEW_ROWS, 16, 2)  # noqa: E731
    steps = _trace(world, crash_run.overwrite, *args(_copy(world, world["old"], "traced")))
    kinds = [s.split()[0] for s in steps]
    assert kinds == ["make_dir", "write_atomic", "replace", "write_atomic", "replace", "replace", "replace",   # set_aside
                     "write_atomic", "replace", "append",                                                    # config, rows
                     "make_dir", "arrays", "meta.json", "replace",                                           # the checkpoint
                     "replace", "remove_tree", "remove_file"], steps                                         # drop_aside
    meta = next(i for i, s in enumerate(steps) if s.startswith("meta.json"))   # the new run's first checkpoint whole
    seen = set()
    for kill in _kills(steps):
        state = _copy(world, world["old"], "killed")
        _kill(world, crash_run.overwrite, args(state), kill)

        def check(path, recovery_kill, kill=kill):
            which = _which_run(world, path)
            assert which == ("old" if kill[0] <= meta else "new"), (steps[kill[0]], kill, recovery_kill)
            seen.add(which)
        _each_recovery(world, state, check)
    assert seen == {"old", "new"}


def test_an_overwrite_that_ends_in_process_before_its_first_checkpoint_puts_the_old_run_back(world, tmp_path):
    """The in-process ending (an error, a stop): `put_back` alone, the old run byte for byte."""
    path = _copy(world, world["old"], "in_process")
    run = rd.RunDir(path)
    run.lock()
    run.set_aside()
    run.write_config(world["new_cfg"])
    run.append_rows(NEW_ROWS)
    assert run.holds_aside() and os.path.isdir(run.aside)
    run.put_back()
    run.unlock()
    assert _which_run(world, path) == "old"


def test_a_save_syncs_what_it_publishes_before_it_removes_what_that_replaces(world, monkeypatch):
    """Every file and folder of the new copy is synced before its rename; the directory is synced
    after each rename and removal, and before any removal that the rename makes safe."""
    path = _copy(world, world["old"], "synced")
    events = []
    real_fsync, real_replace, real_rmtree = durable.fsync_path, os.replace, shutil.rmtree
    monkeypatch.setattr(durable, "fsync_path", lambda p, enabled=True: (events.append(("sync", os.path.abspath(p))),
                                                                        real_fsync(p, enabled)))
    monkeypatch.setattr(os, "replace", lambda a, b: (events.append(("rename", os.path.abspath(a), os.path.abspath(b))),
                                                     real_replace(a, b)))
    monkeypatch.setattr(shutil, "rmtree", lambda p, *a, **k: (events.append(("remove", os.path.abspath(p))),
                                                              real_rmtree(p, *a, **k)))
    directory = rd.RunDir(path).checkpoint_dir
    checkpoints.save(directory, crash_run.load_tree(world["npz"], 2.0), 64, {"config": world["cfg"].to_dict(), "shift": 2.0},
                     keep=1)
    tmp = os.path.join(directory, "iter_000000064.tmp")
    renames = [i for i, e in enumerate(events) if e[0] == "rename"]
    publish = next(i for i in renames if events[i][1] == tmp)
    synced = {e[1] for e in events[:publish] if e[0] == "sync"}
    final = os.path.join(directory, "iter_000000064")
    for here, dirs, files in os.walk(final):   # what was under .tmp, now under the final name
        for name in files + [""]:
            rel = os.path.relpath(os.path.join(here, name), final)
            assert os.path.normpath(os.path.join(tmp, rel)) in synced, rel
    for i in renames:
        assert events[i + 1] == ("sync", directory), events[i:i + 2]
    removals = [i for i, e in enumerate(events) if e[0] == "remove" and i > publish]
    assert {events[i][1] for i in removals} == {final + ".old", os.path.join(directory, "iter_000000032")}
    for i in removals:
        assert events[i + 1] == ("sync", directory) and publish < i


def test_a_damaged_published_copy_beside_a_whole_old_one_keeps_the_whole_one(world, tmp_path):
    """As a power cut can leave a same-iteration save: `iter_N` published with an empty meta.json,
    `.old` whole. The recovery keeps `.old` as iter_N and the damaged copy as *.unreadable (a second
    such damage gets a free name); later saves prune them with the checkpoints around them."""
    path = _copy(world, world["old"], "power_cut")
    directory = rd.RunDir(path).checkpoint_dir
    for round_ in (1, 2):
        final = os.path.join(directory, "iter_000000064")
        shutil.copytree(final, final + ".old")
        open(os.path.join(final, checkpoint_files.META), "w").close()
        lines = checkpoints.recover_interrupted(directory)
        assert len(lines) == 1 and "kept its previous save (.old) as iter_000000064" in lines[0], lines
        assert _shift_of(world, directory, 64) == 1.0
    assert sorted(os.listdir(directory)) == ["iter_000000032", "iter_000000064", "iter_000000064.unreadable",
                                             "iter_000000064.unreadable.2"]
    rd.RunDir(path).save(crash_run.load_tree(world["npz"], 2.0), 96, {"config": world["cfg"].to_dict()}, keep=1)
    assert sorted(os.listdir(directory)) == ["iter_000000096"]


def test_an_overwrite_through_a_symlink_replaces_the_directory_it_names(world, tmp_path):
    target = _copy(world, world["old"], "linked_target")
    link = str(world["root"] / "link")
    if os.path.lexists(link):
        os.remove(link)
    os.symlink(target, link)
    run = rd.RunDir(link)
    run.lock()
    run.set_aside()
    assert os.path.islink(link) and os.path.isdir(target + rd.ASIDE) and run.aside == target + rd.ASIDE
    run.write_config(world["new_cfg"])
    run.append_rows(NEW_ROWS)
    run.save(crash_run.load_tree(world["npz"], 3.0), 16, {"config": world["new_cfg"].to_dict(), "shift": 3.0}, 2)
    run.unlock()
    assert os.path.islink(link) and os.path.realpath(link) == os.path.realpath(target)
    assert _which_run(world, link) == "new" and not os.path.exists(target + rd.ASIDE)


def test_another_process_making_the_directory_mid_replacement_loses_nothing(world, monkeypatch):
    """Process B makes RUN (and locks it) between the old run's rename aside and the new folder's
    rename into place: the replacement stops in one line, B's folder and the old run stay whole;
    once B is gone, the next start puts the old run back."""
    from cibc_jax.run import dir_lock
    path = _copy(world, world["old"], "raced")
    real_replace = durable.replace
    b = {}

    def replace(src, dst, enabled=True):
        real_replace(src, dst, enabled)
        if dst == path + rd.ASIDE:   # the old run is aside: B comes in now
            os.mkdir(path)
            b["lock"] = dir_lock.take_lock(os.path.join(path, dir_lock.LOCK), path)
            open(os.path.join(path, "b.txt"), "w").write("B's")
    monkeypatch.setattr(durable, "replace", replace)
    run = rd.RunDir(path)
    run.lock()
    with pytest.raises(rd.RunDirError, match="could not take the name .* the old run is kept, whole, in"):
        run.set_aside()
    run.unlock()
    monkeypatch.undo()
    assert open(os.path.join(path, "b.txt")).read() == "B's" and rd.RunDir(path + rd.ASIDE).read_config() == world["cfg"]
    with pytest.raises(rd.RunDirError, match="in use by another process"):
        rd.RunDir(path).lock()
    b["lock"].close()
    shutil.rmtree(path)   # B is gone
    assert crash_run.run_child(world["ctx"], crash_run.recover, path, None, "before", None) == 0
    assert _which_run(world, path) == "old"


def test_a_stop_while_the_first_checkpoint_removes_the_old_run_keeps_the_new_one(world, monkeypatch):
    """A second Ctrl-C (StopNow) or an error while the old run is being removed, or its mark: the new
    run, whose checkpoint is whole, stands; the runner's ending does not put the old one back."""
    from cibc_jax.run import replacing, driver as runner, stopping
    for where in ("remove_tree", "remove_file"):
        path = _copy(world, world["old"], f"stopped_{where}")
        run = rd.RunDir(path)
        run.lock()
        run.set_aside()
        run.write_config(world["new_cfg"])
        run.append_rows(NEW_ROWS)
        real = getattr(durable, where)

        def stop(target, *args, real=real, **kwargs):
            if ".discarded-" in str(target) or str(target).endswith(replacing.NEW_MARK):
                raise stopping.StopNow(2)
            return real(target, *args, **kwargs)
        monkeypatch.setattr(durable, where, stop)
        with pytest.raises(stopping.StopNow):
            run.save(crash_run.load_tree(world["npz"], 3.0), 16, {"config": world["new_cfg"].to_dict(), "shift": 3.0}, 2)
        monkeypatch.undo()
        if run.holds_aside():   # what runner.train's ending does
            finish.put_back(run, pytest.fail)
        run.unlock()
        assert crash_run.run_child(world["ctx"], crash_run.recover, path, None, "before", None) == 0
        assert _which_run(world, path) == "new", where


def test_a_failure_setting_the_old_run_aside_leaves_it_as_it_was(world, monkeypatch):
    path = _copy(world, world["old"], "unsettable")
    real_make_dir = durable.make_dir

    def refused(folder, *args, **kwargs):
        if ".new-" in folder:
            raise PermissionError(13, "Permission denied", folder)
        return real_make_dir(folder, *args, **kwargs)
    monkeypatch.setattr(durable, "make_dir", refused)
    run = rd.RunDir(path)
    run.lock()
    with pytest.raises(rd.RunDirError, match="cannot set the run in .* aside \\(Permission denied\\); it is as it was"):
        run.set_aside()
    run.unlock()
    assert _which_run(world, path) == "old"
