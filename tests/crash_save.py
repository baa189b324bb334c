"""A checkpoint save killed (SIGKILL) at one step: the helper of tests/test_crash_windows.py.

    python tests/crash_save.py DIR ITERATION VALUE STEP

Saves {"w": arange(1000) + VALUE} as ITERATION's checkpoint in DIR and kills this process at STEP:
  arrays       orbax has written the arrays; meta.json not yet
  meta         halfway through writing meta.json
  rename-old   before the rename of the existing iter_N to iter_N.old (the .tmp is whole)
  renamed-old  after it, before the rename of iter_N.tmp to iter_N
  renamed      after iter_N.tmp became iter_N, before iter_N.old is removed
  removing     while iter_N.old is being removed
  none         not at all
"""
import json
import os
import shutil
import signal
import sys

import numpy as np

from cibc_jax import checkpoint_files, checkpoints
from tiny import TINY


def kill():
    sys.stdout.flush()
    os.kill(os.getpid(), signal.SIGKILL)


def tree(value: int) -> dict:
    return {"w": np.arange(1000, dtype=np.float32) + value, "step": np.full((1,), value, np.int32)}


def main(directory: str, iteration: int, value: int, step: str) -> None:
    real_replace, real_rmtree, real_dump, real_sums = os.replace, shutil.rmtree, json.dump, checkpoint_files.file_sums
    renames = []

    def replace(src, dst):
        if step == "rename-old" and str(dst).endswith(".old"):
            kill()
        real_replace(src, dst)
        renames.append(dst)
        if step == "renamed-old" and str(dst).endswith(".old"):
            kill()
        if step == "renamed" and not str(dst).endswith(".old"):
            kill()

    def rmtree(path, *args, **kwargs):
        if step == "removing" and str(path).endswith(".old"):
            files = sorted(os.path.join(here, f) for here, _, fs in os.walk(path) for f in fs)
            os.remove(files[0])   # part of it gone
            kill()
        return real_rmtree(path, *args, **kwargs)

    def sums(path):
        if step == "arrays":
            kill()
        return real_sums(path)

    def dump(obj, f, **kwargs):
        if step == "meta":
            text = json.dumps(obj, **kwargs)
            f.write(text[: len(text) // 2])
            f.flush()
            os.fsync(f.fileno())
            kill()
        return real_dump(obj, f, **kwargs)

    os.replace, shutil.rmtree, json.dump, checkpoint_files.file_sums = replace, rmtree, dump, sums
    checkpoints.save(directory, tree(value), iteration, {"config": TINY.to_dict()}, keep=3)


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4])
