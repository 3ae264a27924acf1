"""Unchanged reruns of `mitk downlink`, recognised before Prefect starts.

A downlink run's outcome is a function of its inbox's content, its parameters, mitk's code and
the products already in the store for the sols it touches: that is what every step's cache key
is made of. When all of these are exactly as they were right after the last run that completed
without a failed stack, a new run would find every step cached and report what that run
reported. In embedded mode (no Prefect server, so no dashboard that could show the run) the
command then prints that report and stops, instead of spending seconds booting Prefect's
temporary server to confirm it. ``--force`` always runs; so does any run against a server.

The record, ``<store>/reports/last-downlink.json``, holds two digests of that state and the
report. The cheap one (file names and sizes, the code, the parameters, the stat of every file
in the touched sols) is compared first; the inbox's content is hashed only when it matches.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from mitk_ops import __version__
from mitk_ops.files import sha256_file
from store.layout import CATALOG_FILENAME, REPORTS_DIR, sol_dirname

__all__ = ["UNCHANGED_RECORD", "downlink_state", "record_unchanged_state", "unchanged_report"]

#: The record of the state after the last clean downlink run, relative to the store root.
UNCHANGED_RECORD = f"{REPORTS_DIR}/last-downlink.json"
#: The packages whose source decides what a run computes.
_CODE_PACKAGES = ("mitk_ops", "schemas", "store", "tasks", "flows")
_FORMAT = "mitk-unchanged-downlink-v1"


def _files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.is_file()) if folder.is_dir() else []


def _code_files() -> Iterable[tuple[str, Path]]:
    for package in _CODE_PACKAGES:
        spec = importlib.util.find_spec(package)
        for root in (spec.submodule_search_locations or []) if spec else []:
            for path in sorted(Path(root).rglob("*.py")):
                yield f"{package}/{path.relative_to(root).as_posix()}", path


def _listing_digest(inbox: Path, parameters: dict[str, Any], store: Path,
                    sols: Iterable[tuple[str, int]]) -> str:
    h = hashlib.sha256()

    def add(*parts: Any) -> None:
        h.update(json.dumps(parts, sort_keys=True, default=str).encode() + b"\n")

    add(_FORMAT, __version__, parameters)
    for name, path in _code_files():
        add("code", name, sha256_file(path))
    add("catalog", (store / CATALOG_FILENAME).is_file())
    for path in _files(inbox):
        add("inbox", path.relative_to(inbox).as_posix(), path.stat().st_size)
    for rover, sol in sorted(set(map(tuple, sols))):
        sol_dir = store / rover / sol_dirname(sol)
        for path in _files(sol_dir):
            stat = path.stat()
            add("store", path.relative_to(store).as_posix(), stat.st_size, stat.st_mtime_ns)
    return h.hexdigest()


def _content_digest(inbox: Path) -> str:
    h = hashlib.sha256()
    for path in _files(inbox):
        h.update(f"{path.relative_to(inbox).as_posix()} {sha256_file(path)}\n".encode())
    return h.hexdigest()


def downlink_state(inbox: Path, parameters: dict[str, Any], store: Path,
                   sols: Iterable[tuple[str, int]]) -> dict[str, str]:
    """Digests of what a downlink run's outcome depends on.

    Parameters
    ----------
    inbox : Path
        The downlink folder (every file under it counts, by name, size and content).
    parameters : dict
        The flow's parameters (JSON-serialisable).
    store : Path
        The store root.
    sols : iterable of (rover, sol)
        The sols whose stored files count (by name, size and modification time).

    Returns
    -------
    dict
        ``{"listing": hex, "content": hex}``: names, sizes, code, parameters and the store
        files' stat; the inbox files' SHA-256.
    """
    return {"listing": _listing_digest(inbox, parameters, store, sols),
            "content": _content_digest(inbox)}


def record_unchanged_state(store: Path, inbox: Path, parameters: dict[str, Any],
                           report: Any) -> None:
    """After a run that completed with no failed stack, record the state and its report."""
    from store.atomic import write_json_atomic

    digests = downlink_state(inbox, parameters, store, report.sols)
    write_json_atomic(store / UNCHANGED_RECORD,
                      {"format": _FORMAT, "digests": digests,
                       "report": report.model_dump(mode="json")},
                      allow_replace=True)


def unchanged_report(store: Path, inbox: Path, parameters: dict[str, Any]) -> Any:
    """The last clean run's report if nothing it depended on has changed since; else None.

    Returns
    -------
    RunReport or None
    """
    from schemas.pipeline import RunReport

    path = store / UNCHANGED_RECORD
    try:
        record = json.loads(path.read_bytes())
        report = RunReport.model_validate(record["report"])
        digests = record["digests"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if record.get("format") != _FORMAT or report.failed:
        return None
    # the cheap digest first: the inbox is hashed only when its listing is unchanged
    if _listing_digest(inbox, parameters, store, report.sols) != digests.get("listing"):
        return None
    if _content_digest(inbox) != digests.get("content"):
        return None
    return report
