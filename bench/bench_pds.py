"""Read time of the real 2 MB MI frame (target: <= 50 ms per full read).

Times `mitk_ops.pds.read_product` on ``tests/data/mer/1m581290805ilfd2fcp2907m2m1.img``
(attached label; 1024x1024 16-bit pixels): file read, sha256, label parse, record, pixels to
float32. Each read is cold for mitk (nothing is cached between reads; the OS page cache is
warm). Also shows a labels-only read and the full-label parse that `read_label` does.

    .venv/bin/python bench/bench_pds.py [--repeat 30]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mitk_ops.pds import read_label, read_product  # noqa: E402

MI_FRAME = ROOT / "tests" / "data" / "mer" / "1m581290805ilfd2fcp2907m2m1.img"
TARGET_MS = 50.0


def time_ms(function, repeat: int) -> list[float]:
    function()  # warm up imports and the page cache
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        function()
        times.append((time.perf_counter() - t0) * 1000)
    return times


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=30)
    args = parser.parse_args(argv)
    rows = [
        ("read_product (pixels + record)", lambda: read_product(MI_FRAME)),
        ("read_product(labels_only=True)", lambda: read_product(MI_FRAME, labels_only=True)),
        ("read_label (every key, full pvl)", lambda: read_label(MI_FRAME)),
    ]
    print(f"{MI_FRAME.name} ({MI_FRAME.stat().st_size / 1e6:.2f} MB), {args.repeat} reads each")
    medians = {}
    for name, function in rows:
        times = time_ms(function, args.repeat)
        medians[name] = statistics.median(times)
        print(f"  {name:34s} median {medians[name]:6.1f} ms   min {min(times):6.1f} ms")
    full = medians[rows[0][0]]
    verdict = "meets" if full <= TARGET_MS else "MISSES"
    print(f"MI frame read: median {full:.1f} ms ({verdict} the {TARGET_MS:.0f} ms target)")
    return 0 if full <= TARGET_MS else 1


if __name__ == "__main__":
    sys.exit(main())
