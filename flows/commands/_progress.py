"""Progress lines on stderr for long CLI commands (kept off stdout, which scripts parse)."""

from __future__ import annotations

import sys
import time


class StageProgress:
    """Prints ``mitk <command>: <stage> k/n (elapsed)`` lines; quiet with ``enabled=False``."""

    def __init__(self, command: str, enabled: bool = True):
        self.command = command
        self.enabled = enabled
        self.start = time.perf_counter()

    def __call__(self, stage: str, done: int | None = None, total: int | None = None) -> None:
        if not self.enabled:
            return
        count = f" {done}/{total}" if done is not None and total is not None else ""
        elapsed = time.perf_counter() - self.start
        print(f"mitk {self.command}: {stage}{count} ({elapsed:.1f} s)", file=sys.stderr, flush=True)

    def stage(self, stage: str):
        """A ``progress(done, total)`` callback for `mitk_ops` functions, labelled `stage`."""
        return lambda done, total: self(stage, done, total)
