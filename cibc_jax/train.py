"""Training from pixels on device: `python -m cibc_jax.train --task walker_walk [--frames 500000] ...`.

The pieces: `cibc_jax.loop` (the compiled program), `cibc_jax.runner.train` (the host loop),
`cibc_jax.run_dir` (the run directory), `cibc_jax.cli` (flags). This module keeps the entry
point and the names a user reaches for.
"""
from __future__ import annotations

import sys

from cibc_jax.cli import build_parser, main
from cibc_jax.config import CIBCConfig, ConfigError, SACConfig, TrainConfig
from cibc_jax.runner import TrainingError, TrainResult, train

__all__ = ["CIBCConfig", "ConfigError", "SACConfig", "TrainConfig", "TrainResult", "TrainingError", "build_parser", "main",
           "train"]

if __name__ == "__main__":
    sys.exit(main())
