"""Helper for test_sharding: run the tiny config on N forced host devices, print JSON metrics."""
import json
import os
import sys

devices, out = int(sys.argv[1]), sys.argv[2]
os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir", os.environ.get("JAX_COMPILATION_CACHE_DIR", ".jax_cache"))
from test_train import TINY  # noqa: E402
import dataclasses  # noqa: E402
from cibc_jax import train as T  # noqa: E402

assert len(jax.devices()) == 4, jax.devices()
# A short run with a few updates (5 per seed): sharded and unsharded programs are compiled differently, so
# float rounding differs (~1e-7) and long RL runs would diverge chaotically.
cfg = dataclasses.replace(TINY, seeds=4, frames=512, chunk_frames=512, eval_every=512, init_steps=56)
rows = T.train(cfg, out, progress=False, devices=devices)
print("ROWS" + json.dumps(rows))
