"""Helper for test_sharding: run the tiny config on N forced host devices, print its rows as JSON."""
import dataclasses
import json
import os
import sys

devices, out = int(sys.argv[1]), sys.argv[2]
os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir", os.environ.get("JAX_COMPILATION_CACHE_DIR", ".jax_cache"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
from cibc_jax.run import driver as runner  # noqa: E402
from tiny import TINY  # noqa: E402

assert len(jax.devices()) == 4, jax.devices()
# A short run with a few updates (5 per seed): sharded and unsharded programs are compiled differently, so
# float rounding differs (~1e-7) and long RL runs would diverge chaotically.
cfg = dataclasses.replace(TINY, seeds=4, frames=512, eval_every=512, ckpt_every=512, init_steps=56)
result = runner.train(cfg, out, progress=False, devices=devices, say=lambda _: None)
print("ROWS" + json.dumps(result.rows))
