"""Pieces shared by the 2-D commands: their stack inputs and progress lines on stderr (kept off
stdout, which scripts parse)."""

from __future__ import annotations

import argparse
import sys
import time


def add_stack_inputs(parser: argparse.ArgumentParser) -> None:
    """The ``IMG... [--reference K]`` arguments of ``mitk register`` and ``mitk merge``."""
    parser.add_argument("images", nargs="+", metavar="IMG", help="PDS3 .IMG, PNG or TIFF files")
    parser.add_argument(
        "--reference",
        type=int,
        default=None,
        metavar="K",
        help="index of the reference image (default: farthest camera from the labels, else 0)",
    )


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

    def warn(self, message: str) -> None:
        """``mitk <command>: warning: <message>`` on stderr, even when quiet."""
        print(f"mitk {self.command}: warning: {message}", file=sys.stderr, flush=True)


def warn_untrusted(
    progress: StageProgress, names: list[str], reasons: dict[int, str], what: str
) -> None:
    """One warning line per image named in `reasons` (left out, or kept with a caution)."""
    for i, reason in reasons.items():
        progress.warn(f"{names[i]}: {what} ({reason})")
