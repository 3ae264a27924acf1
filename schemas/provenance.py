"""Provenance of products: what a file was made from, how, and by which code.

Every product in the store carries a `Provenance` record (docs/design.md): the content hashes of its
inputs, the parameters, the mitk version and the algorithm version of the step that made it.
`ProductRef` is the small descriptor passed between pipeline steps instead of arrays.
"""

from __future__ import annotations

import hashlib
import json
import socket
from datetime import UTC, datetime
from importlib import metadata
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, field_validator

__all__ = ["InputRef", "Provenance", "ProductRef", "mitk_version"]

_SHA256_PATTERN = r"^[0-9a-f]{64}$"


def mitk_version() -> str:
    """Return the installed mitk version (``"unknown"`` when run from an uninstalled tree)."""
    try:
        return metadata.version("mitk")
    except metadata.PackageNotFoundError:
        return "unknown"


def _utc_now() -> datetime:
    return datetime.now(UTC)


class InputRef(BaseModel):
    """One input of a product, identified by content rather than by name.

    Parameters
    ----------
    path : str
        Where the input was read from (relative to the store root when it is in the store).
    sha256 : str
        Hex SHA-256 of the input file's bytes.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    path: str
    sha256: str = Field(pattern=_SHA256_PATTERN)


class Provenance(BaseModel):
    """How a product was made.

    Parameters
    ----------
    inputs : list of InputRef
        Every file the product depends on, in the order the step used them.
    parameters : dict
        The step's parameters (JSON-serialisable values).
    mitk_version : str
        Version of the mitk package that wrote the product.
    algorithm_version : str
        Explicit version of the step's algorithm; bumping it makes older products stale.
    created_at : datetime
        When the record was made (UTC).
    host : str
        Machine that made it.
    """

    model_config = ConfigDict(extra="forbid")

    inputs: list[InputRef] = Field(default_factory=list)
    parameters: dict[str, Any] = Field(default_factory=dict)
    mitk_version: str = Field(default_factory=mitk_version)
    algorithm_version: str
    created_at: datetime = Field(default_factory=_utc_now)
    host: str = Field(default_factory=socket.gethostname)

    @field_validator("created_at")
    @classmethod
    def _as_utc(cls, value: datetime) -> datetime:
        # Naive datetimes (e.g. read back from SQLite) are UTC by our own convention.
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)

    def input_hash(self) -> str:
        """Hash of what determines the product's content: inputs, parameters, versions.

        ``created_at`` and ``host`` are left out, so the same work done twice gives the same
        hash; this is the value to store as a step's ``input_hash`` in the catalog.
        """
        payload = {
            "inputs": [ref.model_dump() for ref in self.inputs],
            "parameters": self.parameters,
            "mitk_version": self.mitk_version,
            "algorithm_version": self.algorithm_version,
        }
        text = json.dumps(payload, sort_keys=True, separators=(",", ":"), default=str)
        return hashlib.sha256(text.encode()).hexdigest()


class ProductRef(BaseModel):
    """A product file in the store, by path and content.

    Parameters
    ----------
    path : str
        POSIX path relative to the store root, e.g. ``sim/sol0001/<stack>/merge/merged.tif``.
    sha256 : str
        Hex SHA-256 of the file's bytes.
    kind : str
        What the product is (``"registered"``, ``"merged"``, ``"depth_index"``, ``"preview"``...).
    shape : tuple of int, optional
        Array shape for image products.
    dtype : str, optional
        NumPy dtype name of the stored pixels (``"uint16"``, ``"float32"``...).
    units : str, optional
        Pixel units (``"DN"``, ``"px"``, ``"mm"``, ``"index"``).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    path: str
    sha256: str = Field(pattern=_SHA256_PATTERN)
    kind: str
    shape: tuple[int, ...] | None = None
    dtype: str | None = None
    units: str | None = None
