"""Are the demo downlink's products byte for byte the same at two git revisions?

For a change meant to leave behaviour alone (a refactoring): checks out each revision into a
temporary git worktree, runs ``mitk demo`` there into its own store (own Prefect home, so no
cache is shared), and compares every file under the stores' rover folders. Images, maps and
other binary products are compared by SHA-256; JSON records too, after dropping the fields
that say when, where and how fast they were made (``created_at``, ``host``, timings, run ids)
and writing the store's own path as ``<store>``.

    .venv/bin/python bench/demo_identical.py BEFORE [AFTER]   # AFTER: the working tree

Prints the number of files compared and every difference; exits 1 if there is any.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
#: JSON fields that record the making of a product, not its content.
_CIRCUMSTANTIAL = {"created_at", "host", "started_at", "finished_at", "updated_at", "wall_s",
                   "elapsed_s", "compute_s", "flow_run_id", "task_run_id", "seconds"}
#: Store entries that are records of runs, not products.
_NOT_PRODUCTS = {"reports", "quarantine", "demo-inbox", ".results"}


def _strip(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _strip(v) for k, v in value.items() if k not in _CIRCUMSTANTIAL}
    if isinstance(value, list):
        return [_strip(v) for v in value]
    return value


def _leaves(value: Any, prefix: str = "") -> dict[str, Any]:
    """Dotted path -> value of every leaf of a JSON document."""
    if isinstance(value, dict):
        items = [(f"{prefix}.{key}", item) for key, item in value.items()]
    elif isinstance(value, list):
        items = [(f"{prefix}[{i}]", item) for i, item in enumerate(value)]
    else:
        return {prefix: value}
    return {k: v for path, item in items for k, v in _leaves(item, path).items()}


def product_hashes(store: Path, json_docs: dict[str, Any] | None = None) -> dict[str, str]:
    """Relative path -> SHA-256 of every product file in `store` (JSON without timings);
    the JSON documents as compared go into `json_docs` if given."""
    out: dict[str, str] = {}
    for path in sorted(store.rglob("*")):
        rel = path.relative_to(store)
        if not path.is_file() or rel.parts[0] in _NOT_PRODUCTS or len(rel.parts) < 2:
            continue
        data = path.read_bytes()
        if path.suffix == ".json":  # where the store is is not what it holds
            text = data.decode().replace(str(store.resolve()), "<store>")
            doc = _strip(json.loads(text))
            if json_docs is not None:
                json_docs[rel.as_posix()] = doc
            data = json.dumps(doc, sort_keys=True).encode()
        out[rel.as_posix()] = hashlib.sha256(data).hexdigest()
    return out


def run_demo(tree: Path, store: Path) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env.update(PYTHONPATH=str(tree), PREFECT_HOME=str(store.parent / f"prefect-{tree.name}"),
               PREFECT_SERVER_ANALYTICS_ENABLED="false")
    run = subprocess.run([sys.executable, "-m", "flows.cli", "demo", "--store", str(store)],
                         cwd=tree, env=env, capture_output=True, text=True)
    if run.returncode not in (0, 1):  # the demo's corrupt file is quarantined, not a failure
        raise SystemExit(f"mitk demo at {tree} exited {run.returncode}:\n{run.stderr[-3000:]}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("before", help="git revision")
    parser.add_argument("after", nargs="?", help="git revision (default: the working tree)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="mitk-demo-identical-") as tmp:
        root = Path(tmp)
        trees = {}
        for name, rev in (("before", args.before), ("after", args.after)):
            if rev is None:
                trees[name] = ROOT
                continue
            trees[name] = root / f"tree-{name}"
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q",
                            str(trees[name]), rev], check=True)
        try:
            hashes, docs = {}, {}
            for name, tree in trees.items():
                # both runs at the same path: records that name their inputs by absolute path
                # (the stack's stack.json) must not differ for that
                store = root / "store"
                run_demo(tree, store)
                docs[name] = {}
                hashes[name] = product_hashes(store, docs[name])
                store.rename(root / f"store-{name}")
                print(f"{name}: {len(hashes[name])} product files ({tree})")
        finally:
            for tree in trees.values():
                if tree != ROOT:
                    subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force",
                                    str(tree)], check=False)
    before, after = hashes["before"], hashes["after"]
    differ = sorted(p for p in before.keys() & after.keys() if before[p] != after[p])
    only = sorted(before.keys() ^ after.keys())
    for path in differ:
        print(f"  differs: {path}")
        if path in docs["before"]:
            a, b = _leaves(docs["before"][path]), _leaves(docs["after"][path])
            for key in sorted(a.keys() | b.keys()):
                if a.get(key) != b.get(key):
                    print(f"    {key}: {a.get(key)!r} -> {b.get(key)!r}")
                    break
    for path in only:
        print(f"  only in {'before' if path in before else 'after'}: {path}")
    same = len(before.keys() & after.keys()) - len(differ)
    print(f"{same} identical, {len(differ)} different, {len(only)} in one store only")
    return 1 if differ or only else 0


if __name__ == "__main__":
    sys.exit(main())
