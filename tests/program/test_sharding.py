"""Seeds sharded over 4 (forced host) devices give the same per-seed metrics as unsharded."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from tiny import TIMINGS
from paths import TESTS

HERE = TESTS
# XLA:CPU of jax 0.11.2 segfaults compiling the 4-forced-device program (SIGSEGV inside
# backend_compile_and_load, with this code and with the code of 2026-12-14 alike; jax 0.10.2
# compiles and runs it). CI runs this module on Python 3.11 / jax 0.10.2 (`make test-sharding-py311`).
JAX_011_CPU = tuple(int(x) for x in __import__("jax").__version__.split(".")[:2]) >= (0, 11)
pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(JAX_011_CPU, reason="XLA:CPU of jax 0.11 segfaults compiling the forced "
                                                     "4-device program; run by make test-sharding-py311")]


def _run(devices, out):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([HERE, os.path.dirname(HERE), os.environ.get("PYTHONPATH", "")]),
               JAX_COMPILATION_CACHE_DIR=os.environ.get("JAX_COMPILATION_CACHE_DIR", os.path.join(HERE, "..", ".jax_cache")))
    proc = subprocess.run([sys.executable, os.path.join(HERE, "sharded_run.py"), str(devices), out],
                          capture_output=True, text=True, env=env, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [l for l in proc.stdout.splitlines() if l.startswith("ROWS")][-1]
    return json.loads(line[4:])


def test_four_sharded_seeds_match_unsharded(tmp_path):
    sharded = _run(4, str(tmp_path / "sharded"))
    single = _run(1, str(tmp_path / "single"))
    assert [r["kind"] for r in sharded] == [r["kind"] for r in single] == ["train", "eval", "eval"]
    a, b = sharded[0], single[0]
    assert set(a) == set(b) and len(a["critic_loss"]) == 4
    a["eval_return"], b["eval_return"] = sharded[2]["eval_return"], single[2]["eval_return"]
    # Evaluation 0 (the initial policies) runs before any update: the same to rounding.
    np.testing.assert_allclose(sharded[1]["eval_return"], single[1]["eval_return"], rtol=1e-4)
    for key in set(a) - TIMINGS - {"kind"}:
        if a[key] == b[key]:
            continue
        # Each device runs the one-seed program (shard_map), compiled differently from the
        # four-seed one, so values agree to rounding that the updates and 125-step eval episodes amplify (seen after 5 updates: entropy 0.2%,
        # eval return 0.7%), not bit for bit. Mixed or swapped seeds differ by far more (below).
        # Metrics that cross zero (alpha_loss) get an absolute tolerance at the same 2% of their scale.
        want = np.asarray(b[key], float)
        np.testing.assert_allclose(np.asarray(a[key], float), want, rtol=2e-2,
                                   atol=max(1e-5, 2e-2 * float(np.max(np.abs(want)))), err_msg=key)
    assert float(np.max(np.abs(a["critic_loss"]))) > 0  # updates did run
    # The seeds themselves differ well beyond that tolerance, so a mix-up would be caught.
    entropy = np.asarray(b["entropy"])
    assert np.ptp(entropy) > 0.1 * np.max(np.abs(entropy))
