"""Rewrite tests/golden/tiny_default_jax<VERSION>.json from a fresh tiny run (see README.md).

    python tests/golden/make_golden.py             # a new agent: the run's rows, other machines' rows dropped
    python tests/golden/make_golden.py --machine   # the same agent on another kind of CPU: add its first row
    python tests/golden/make_golden.py --first-row # print the first train row only (the pinned test's run)

The first train row is logged at iteration 64 (33 updates); `--first-row` trains to there only.
"""
import json
import os
import platform
import sys
import tempfile

here = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(here))

import jax  # noqa: E402

from cibc_jax.run import driver as runner  # noqa: E402
from tiny import TINY, without_timings  # noqa: E402


def cpu_name() -> str:
    """The CPU's model and its widest vector extension (what XLA:CPU's code depends on)."""
    model, flags = platform.processor() or platform.machine(), set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "model name":
                    model = value.strip()
                elif key.strip() == "flags":
                    flags = set(value.split())
    except OSError:
        pass
    vector = "avx512f" if "avx512f" in flags else "avx2" if "avx2" in flags else "other"
    return f"{model} ({vector})"


FIRST_ROW_ITERATIONS = 64


def first_row() -> dict:
    """The tiny run's first train row, trained only as far as it (the rest of the run cannot change it)."""
    out = os.path.join(tempfile.mkdtemp(), "run")
    result = runner.train(TINY, out, progress=False, say=lambda _: None, tensorboard=False,
                          stop_after_iterations=FIRST_ROW_ITERATIONS)
    return next(r for r in without_timings(result.rows) if r["kind"] == "train")


if __name__ == "__main__":
    if "--first-row" in sys.argv[1:]:
        print(json.dumps(first_row()))
        sys.exit(0)
    out = os.path.join(tempfile.mkdtemp(), "run")
    rows = without_timings(runner.train(TINY, out, progress=False, say=lambda _: None).rows)
    path = os.path.join(here, f"tiny_default_jax{jax.__version__}.json")
    if "--machine" in sys.argv[1:]:
        with open(path) as f:
            golden = json.load(f)
        golden.setdefault("machines", []).append({"cpu": cpu_name(), "row": rows[0]})
    else:
        golden = {"jax": jax.__version__, "cpu": cpu_name(), "rows": rows}
    with open(path, "w") as f:
        json.dump(golden, f, indent=0)
    print("wrote", path)
