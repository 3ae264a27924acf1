"""Superseded versions of a stack: what the store held before late images joined it.

A stack's images can arrive over several downlinks. When new members join a stack that was
already processed, its current products (everything but ``raw/``, which only grows) move into
``versions/v<k>/`` with a ``version.json`` saying which images they were made from, and the
stack's steps run again with all members. Nothing is deleted: the earlier products stay with
their manifest and provenance, and the browser lists them ("v2, 4 images; v1, 2 images").
"""

from __future__ import annotations

import os
from datetime import UTC, datetime
from pathlib import Path

from pydantic import BaseModel, Field

from store.atomic import write_json_atomic
from store.layout import StackPaths

__all__ = [
    "VERSION_RECORD",
    "VersionRecord",
    "list_versions",
    "supersede_current_version",
    "version_dir",
]

VERSION_RECORD = "version.json"
# What stays in place: the inputs (they only grow), the history itself, lock files.
_KEPT = {"raw", "versions"}


class VersionRecord(BaseModel):
    """``versions/v<k>/version.json``: one superseded version of a stack's products."""

    version: int = Field(description="1 for the first products the stack had")
    n_images: int
    members: list[str] = Field(description="the members' names in stack order")
    superseded_at: datetime
    superseded_by: list[str] = Field(description="the members of the version that replaced it")
    reason: str


def list_versions(paths: StackPaths) -> list[VersionRecord]:
    """The stack's superseded versions, oldest first (empty when it never grew)."""
    if not paths.versions.is_dir():
        return []
    records = [
        VersionRecord.model_validate_json((d / VERSION_RECORD).read_bytes())
        for d in paths.versions.iterdir()
        if (d / VERSION_RECORD).is_file()
    ]
    return sorted(records, key=lambda r: r.version)


def supersede_current_version(
    paths: StackPaths, *, members: list[str], new_members: list[str], reason: str
) -> VersionRecord | None:
    """Move the stack's current products into ``versions/v<k>/``; return its record.

    Parameters
    ----------
    paths : StackPaths
    members : list of str
        The members the current products were made from.
    new_members : list of str
        The members of the version about to be made.
    reason : str
        Why (e.g. "2 late image(s) joined").

    Returns
    -------
    VersionRecord or None
        None when the stack folder holds no products yet (nothing to keep).

    Notes
    -----
    Each entry is renamed, which is atomic per entry on one file system; ``version.json`` is
    written last, so a version folder without it is one whose move was interrupted, and
    `list_versions` does not show it until a rerun completes it.
    """
    if not paths.dir.is_dir():
        return None
    current = [
        entry for entry in sorted(paths.dir.iterdir())
        if entry.name not in _KEPT and not entry.name.startswith(".")
    ]
    if not current:
        return None
    number = len(list_versions(paths)) + 1
    target = version_dir(paths, number)
    target.mkdir(parents=True, exist_ok=True)
    for entry in current:
        os.replace(entry, target / entry.name)
    record = VersionRecord(
        version=number, n_images=len(members), members=list(members),
        superseded_at=datetime.now(UTC), superseded_by=list(new_members), reason=reason,
    )
    write_json_atomic(target / VERSION_RECORD, record)
    return record


def version_dir(paths: StackPaths, version: int) -> Path:
    """Folder of superseded version `version`."""
    return paths.versions / f"v{version}"
