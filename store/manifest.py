"""A stack's ``manifest.json``: every product of the stack with its provenance.

`store_product` is the one call a pipeline step needs to put a full-precision product into the
store: it writes the file atomically, records the product and its provenance in the manifest
(keeping the record of any version it replaced), and optionally in the catalog.
"""

from __future__ import annotations

import fcntl
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from schemas.provenance import ProductRef, Provenance
from schemas.store import Manifest, ManifestEntry
from store.atomic import (
    ProductConflictError,
    WriteResult,
    encode_tiff,
    sha256_bytes,
    write_bytes_atomic,
    write_json_atomic,
)
from store.layout import StackPaths

if TYPE_CHECKING:
    from store.catalog import Catalog

__all__ = ["read_manifest", "record_in_manifest", "store_product"]

_LOCK_NAME = ".manifest.lock"


def read_manifest(stack_paths: StackPaths) -> Manifest:
    """Return the stack's manifest, or an empty one if none has been written yet."""
    if not stack_paths.manifest.exists():
        return Manifest(rover=stack_paths.rover, sol=stack_paths.sol, stack_id=stack_paths.stack_id)
    return Manifest.model_validate_json(stack_paths.manifest.read_bytes())


@contextmanager
def _manifest_lock(stack_paths: StackPaths) -> Iterator[None]:
    # Two workers may finish products of one stack at once (e.g. a retried run beside a
    # stale one): an exclusive lock makes each read-modify-write of the manifest whole.
    stack_paths.dir.mkdir(parents=True, exist_ok=True)
    fd = os.open(stack_paths.dir / _LOCK_NAME, os.O_CREAT | os.O_RDWR, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def record_in_manifest(
    stack_paths: StackPaths, product: ProductRef, provenance: Provenance
) -> bool:
    """Add or update one product's entry in ``manifest.json``.

    Parameters
    ----------
    stack_paths : StackPaths
        The stack the product belongs to.
    product : ProductRef
        The product (path relative to the store root).
    provenance : Provenance
        How it was made.

    Returns
    -------
    changed : bool
        False when the manifest already held exactly this entry (nothing was written).

    Raises
    ------
    ProductConflictError
        If the manifest holds the product with other content under the *same* provenance
        record: different bytes need a new record (docs/design.md).
    """
    with _manifest_lock(stack_paths):
        manifest = read_manifest(stack_paths)
        old = manifest.products.get(product.path)
        if old is not None and old.product == product and old.provenance == provenance:
            return False
        history = []
        if old is not None:
            history = list(old.history)
            if old.product.sha256 != product.sha256:
                if old.provenance == provenance:
                    raise ProductConflictError(
                        f"{product.path}: new content under the provenance record of the old "
                        "content; make a new provenance record"
                    )
                history.append(
                    {
                        "sha256": old.product.sha256,
                        "provenance": old.provenance.model_dump(mode="json"),
                    }
                )
        manifest.products[product.path] = ManifestEntry(
            product=product, provenance=provenance, history=history
        )
        write_json_atomic(stack_paths.manifest, manifest, allow_replace=True)
        return True


def store_product(
    stack_paths: StackPaths,
    relpath: str,
    data: np.ndarray | bytes,
    *,
    kind: str,
    provenance: Provenance,
    units: str | None = None,
    step: str | None = None,
    catalog: Catalog | None = None,
) -> tuple[ProductRef, WriteResult]:
    """Write one product of a stack: file (atomic), manifest entry and catalog row.

    Parameters
    ----------
    stack_paths : StackPaths
        The stack.
    relpath : str
        Path inside the stack folder, e.g. ``"merge/merged.tif"``. An array is written as TIFF
        (so `relpath` should end in ``.tif``); bytes are written as they are.
    data : ndarray or bytes
        uint8/uint16/float32 pixels (DN units kept), or a file's bytes (raw inputs, JSON).
    kind : str
        Product kind recorded in the manifest and catalog (``"merged"``, ``"registered"``...).
    provenance : Provenance
        How the content was made. Replacing different content needs a record other than the
        one stored with the old content.
    units : str, optional
        Pixel units for image products (``"DN"``, ``"px"``, ``"mm"``, ``"index"``).
    step : str, optional
        The pipeline step that made it (catalog column).
    catalog : Catalog, optional
        When given, the product is also recorded in the catalog.

    Returns
    -------
    product : ProductRef
    result : WriteResult
        ``status`` says whether the file was written, unchanged or replaced.
    """
    target = _inside_stack(stack_paths, relpath)
    if isinstance(data, np.ndarray):
        payload = encode_tiff(data)
        shape, dtype = tuple(int(n) for n in data.shape), data.dtype.name
    else:
        payload, shape, dtype = bytes(data), None, None
    product = ProductRef(
        path=stack_paths.relative(target),
        sha256=sha256_bytes(payload),
        kind=kind,
        shape=shape,
        dtype=dtype,
        units=units,
    )
    old = read_manifest(stack_paths).products.get(product.path)
    if old is not None and old.product.sha256 != product.sha256 and old.provenance == provenance:
        # Checked before touching the file, so a refused write leaves the old product whole.
        raise ProductConflictError(
            f"{product.path}: new content under the old content's provenance record"
        )
    result = write_bytes_atomic(target, payload, provenance=provenance)
    record_in_manifest(stack_paths, product, provenance)
    if catalog is not None:
        catalog.record_product(
            product.path,
            product.sha256,
            kind,
            stack_id=stack_paths.stack_id,
            step=step,
            provenance=provenance,
        )
    return product, result


def _inside_stack(stack_paths: StackPaths, relpath: str) -> Path:
    parts = Path(relpath).parts
    if not parts or Path(relpath).is_absolute() or any(p in ("..", ".", "") for p in parts):
        raise ValueError(f"product path must be relative inside the stack folder: {relpath!r}")
    return stack_paths.dir.joinpath(*parts)
