"""Rewrite tests/golden/tiny_default_jax<VERSION>.json from a fresh tiny run (see README.md)."""
import json
import os
import sys
import tempfile

here = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(here))

import jax  # noqa: E402

from cibc_jax import runner  # noqa: E402
from tiny import TINY, without_timings  # noqa: E402

if __name__ == "__main__":
    out = os.path.join(tempfile.mkdtemp(), "run")
    result = runner.train(TINY, out, progress=False, say=lambda _: None)
    path = os.path.join(here, f"tiny_default_jax{jax.__version__}.json")
    with open(path, "w") as f:
        json.dump({"jax": jax.__version__, "rows": without_timings(result.rows)}, f, indent=0)
    print("wrote", path)
