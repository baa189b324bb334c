"""The run directory as a process other than process 0 of a run sees it: read, never written.

Process 0 alone locks, recovers and writes the run directory (`processes`); every other process
runs the same driver over a `FollowerView` of the same directory, whose writing steps do nothing
(a save returns the path process 0 writes) and whose restores never rename an unreadable
checkpoint aside (process 0 has already done so, before the others read).
"""
from __future__ import annotations

import os
from typing import Any, Iterable

from cibc_jax.config import TrainConfig
from cibc_jax.run import checkpoints as ck
from cibc_jax.run import run_dir as rd


class FollowerView(rd.RunDir):
    """`RunDir` for a process that reads the run directory process 0 writes."""

    writes = False

    def lock(self) -> None:
        pass

    def give_up(self) -> None:
        pass

    def recover(self) -> list[str]:
        return []   # process 0 recovered it (and said so)

    def set_aside(self) -> None:
        pass

    def put_back(self) -> None:
        pass

    def drop_aside(self, synced: str | None = None) -> None:
        pass

    def write_config(self, cfg: TrainConfig) -> None:
        pass

    def append_rows(self, rows: Iterable[dict]) -> None:
        pass

    def drop_rows_after(self, iteration: int) -> int:
        return 0

    def save(self, tree: Any, iteration: int, meta: dict, keep: int) -> str:
        return os.path.join(self.checkpoint_dir, f"{ck.PREFIX}{iteration:09d}")

    def restore(self, template: Any, cfg: TrainConfig, warn=print, part: str | None = None,
                iteration: int | None = None, quarantine: bool = True) -> tuple[Any, int]:
        tree, it, _ = ck.restore(self.checkpoint_dir, template, cfg, lambda _: None, part, iteration, quarantine=False)
        return tree, it

    def restore_extending(self, template: Any, cfg: TrainConfig, older, warn=print):
        return ck.restore(self.checkpoint_dir, template, cfg, lambda _: None, older=older, quarantine=False)
