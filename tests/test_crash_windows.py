"""A checkpoint save killed at each of its steps (SIGKILL, in a subprocess: tests/crash_save.py): the
next start keeps the newest whole copy, a resume reads a checkpoint no older than the last save that
completed, bit for bit, and nothing a resume could have used is deleted."""
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from cibc_jax import checkpoints
from tiny import TINY

HERE = os.path.dirname(__file__)
pytestmark = pytest.mark.slow   # a subprocess (orbax's import, a save) per case: ~3 s each


def _save(directory, iteration, value, step="none"):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([HERE, os.path.join(HERE, ".."), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run([sys.executable, os.path.join(HERE, "crash_save.py"), str(directory), str(iteration),
                           str(value), step], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == (0 if step == "none" else -9), proc.stderr[-2000:]


def _restored(directory):
    template = {"w": np.zeros(1000, np.float32), "step": np.zeros((1,), np.int32)}
    tree, iteration, _ = checkpoints.restore(str(directory), template, TINY, warn=pytest.fail)
    return iteration, int(tree["step"][0]), tree


# (the step the save of iteration 32 again, value 2, is killed at) -> the value a resume reads
SAME_ITERATION = {"arrays": 1, "meta": 1, "rename-old": 2, "renamed-old": 2, "renamed": 2, "removing": 2, "none": 2}


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """Checkpoints of iterations 16 (value 0) and 32 (value 1): the last save that completed."""
    directory = tmp_path_factory.mktemp("saved") / "checkpoints"
    _save(directory, 16, 0)
    _save(directory, 32, 1)
    return directory


@pytest.mark.parametrize("step", list(SAME_ITERATION))
def test_a_kill_at_any_step_of_a_same_iteration_save_loses_nothing(step, saved, tmp_path):
    directory = tmp_path / "checkpoints"
    shutil.copytree(saved, directory)
    _save(directory, 32, 2, step)
    before = sorted(os.listdir(directory))
    lines = checkpoints.recover_interrupted(str(directory))
    assert (lines == []) == (step == "none"), before
    assert len(lines) <= 1 and all("\n" not in line for line in lines)
    assert sorted(os.listdir(directory)) == ["iter_000000016", "iter_000000032"], (before, lines)
    iteration, value, tree = _restored(directory)
    assert (iteration, value) == (32, SAME_ITERATION[step]), (before, lines)
    np.testing.assert_array_equal(tree["w"], np.arange(1000, dtype=np.float32) + value)   # bit for bit
    assert checkpoints.recover_interrupted(str(directory)) == []


@pytest.mark.parametrize("step,value", [("arrays", 1), ("meta", 1), ("renamed", 2)])
def test_a_kill_during_a_new_iterations_save_keeps_the_one_before_or_the_new_one_whole(step, value, saved, tmp_path):
    directory = tmp_path / "checkpoints"
    shutil.copytree(saved, directory)
    _save(directory, 64, 2, step)
    checkpoints.recover_interrupted(str(directory))
    iteration, restored, _ = _restored(directory)
    assert (iteration, restored) == ((32, 1) if value == 1 else (64, 2))
    assert os.path.isdir(directory / "iter_000000032")   # never deleted
