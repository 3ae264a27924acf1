"""Server render time of MI Browser pages (target: a 50-stack sol page <= 100 ms).

Builds a store with one sol of 50 published stacks (plus some failed ones) through the store
API, then times GET requests in-process (the ASGI app with its catalog queries, file lookups and
template rendering; no network) and prints the median and 90th percentile per page.

    .venv/bin/python bench/bench_browser.py [--stacks 50] [--repeat 50] [--store DIR]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from browser_fixtures import add_done_stack  # noqa: E402

from browser.app import create_app  # noqa: E402
from store.catalog import Catalog  # noqa: E402

TARGET_MS = 100.0


def build_store(root: Path, n_stacks: int, n_failed: int = 5) -> None:
    """One sol (sim 100) with `n_stacks` stacks, `n_failed` of them failed at merge."""
    with Catalog(root) as catalog:
        for i in range(n_stacks - n_failed):
            add_done_stack(
                root, catalog, "sim", 100, f"bench-{i:03d}", n_images=5, shape=(64, 64),
                full_products=(i == 0),
            )  # fmt: skip
        for i in range(n_stacks - n_failed, n_stacks):
            stack_id = f"bench-{i:03d}"
            catalog.upsert_stack(stack_id, rover="sim", sol=100, n_images=5, members=list("abcde"))
            catalog.set_step(stack_id, "register", "done", algorithm_version="1")
            catalog.set_step(stack_id, "merge", "failed", error="injected fault for the bench")


def time_get(client, url: str, repeat: int) -> list[float]:
    for _ in range(5):  # warm up: template compilation, caches, connection pool
        assert client.get(url).status_code == 200, url
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        response = client.get(url)
        times.append((time.perf_counter() - t0) * 1000)
        assert response.status_code == 200, url
    return times


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stacks", type=int, default=50)
    parser.add_argument("--repeat", type=int, default=50)
    parser.add_argument("--store", type=Path, help="reuse/keep the store here")
    args = parser.parse_args(argv)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from fastapi.testclient import TestClient

    with tempfile.TemporaryDirectory() as tmp:
        root = args.store or Path(tmp)
        if not (root / "catalog.sqlite").exists():
            t0 = time.perf_counter()
            build_store(root, args.stacks)
            print(f"built {args.stacks} stacks in {time.perf_counter() - t0:.1f} s at {root}")
        with TestClient(create_app(root)) as client:
            pages = {
                f"sol page ({args.stacks} stacks)": "/rovers/sim/sols/100",
                "rover page": "/rovers/sim",
                "stack page": "/rovers/sim/sols/100/stacks/bench-000",
                "preview PNG": "/previews/sim/100/bench-000/registered_2.png",
            }
            results = {name: time_get(client, url, args.repeat) for name, url in pages.items()}
    for name, times in results.items():
        p90 = statistics.quantiles(times, n=10)[-1]
        print(f"{name:24s} median {statistics.median(times):6.1f} ms   p90 {p90:6.1f} ms")
    sol_median = statistics.median(next(iter(results.values())))
    verdict = "meets" if sol_median <= TARGET_MS else "MISSES"
    print(f"sol page median {sol_median:.1f} ms {verdict} the {TARGET_MS:.0f} ms target")
    return 0 if sol_median <= TARGET_MS else 1


if __name__ == "__main__":
    sys.exit(main())
