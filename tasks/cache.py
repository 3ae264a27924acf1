"""Cache keys of the pipeline's steps, in one place, and the check that cached products are real.

A step's key is the sha256 of: the step name, its algorithm version (read at call time, so a
bump makes every older result a miss), the mitk version, the store's product format
(`mitk_ops.imageio.PRODUCT_FORMAT`: the same work stored another way is other bytes), and its
arguments as *content* —
for a `schemas.pipeline` descriptor its `fingerprint()` (the sha256 of every product file and
the result metadata), for plain parameters their JSON value. Where things are written
(`StoreSettings`) is left out: the same inputs give the same key in any store.

Why not Prefect's own policies: ``INPUTS`` hashes a descriptor's fields, i.e. paths, so a
product regenerated at the same path would keep hitting the old result; ``TASK_SOURCE`` sees
only the task function's source, not the `mitk_ops` code it calls.

A cache hit is only trusted when the products behind it are intact: `outputs_intact` checks
that the catalog has the step *done under this very key* and that every product it recorded
for the step still exists with the recorded sha256. The stack driver (`tasks.stack`) asks it
before each step and passes ``refresh_cache=True`` when it fails, so a product that went
missing or was changed on disk is recomputed, not trusted.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from mitk_ops.files import sha256_file
from mitk_ops.imageio import PRODUCT_FORMAT
from schemas.pipeline import StoreSettings, canonical_hash
from schemas.provenance import mitk_version

__all__ = [
    "ALGORITHM_MODULES",
    "EXCLUDED_ARGUMENTS",
    "algorithm_version",
    "algorithm_versions",
    "fingerprint",
    "step_digest",
    "step_key",
    "cache_key_fn",
    "outputs_intact",
]

#: Where each step's algorithm version lives (module, attribute, fallback when absent).
ALGORITHM_MODULES: dict[str, tuple[str, str, str]] = {
    "ingest": ("tasks.ingest", "INGEST_VERSION", "ingest-1"),
    "shadow": ("mitk_ops.shadow", "ALGORITHM_VERSION", "shadow-0"),
    "register": ("mitk_ops.register", "ALGORITHM_VERSION", "register-0"),
    "parallax": ("mitk_ops.parallax", "ALGORITHM_VERSION", "parallax-0"),
    "merge": ("mitk_ops.merge", "ALGORITHM_VERSION", "merge-0"),
    "publish": ("tasks.publish", "PUBLISH_VERSION", "publish-1"),
    # not a pipeline step: the on-demand compression study (flows.plan)
    "compression": ("mitk_ops.compression", "ALGORITHM_VERSION", "compression-0"),
    "stereo": ("mitk_ops.stereo", "ALGORITHM_VERSION", "stereo-0"),
    "mesh": ("mitk_ops.mesh", "ALGORITHM_VERSION", "mesh-0"),
    "mosaic": ("mitk_ops.mosaic", "ALGORITHM_VERSION", "mosaic-0"),
    "drape": ("mitk_ops.drape", "ALGORITHM_VERSION", "drape-0"),
}

#: Task arguments that say where to write, not what to compute.
EXCLUDED_ARGUMENTS = frozenset({"store"})


def algorithm_version(step: str) -> str:
    """The current algorithm version of `step` (looked up now, not at import)."""
    module_name, attribute, fallback = ALGORITHM_MODULES[step]
    return str(getattr(importlib.import_module(module_name), attribute, fallback))


def algorithm_versions() -> dict[str, str]:
    """Every step's current algorithm version."""
    return {step: algorithm_version(step) for step in ALGORITHM_MODULES}


def fingerprint(value: Any) -> Any:
    """The content of a task argument as it enters a cache key (JSON-ready).

    Descriptors with a ``fingerprint()`` method give it; other pydantic models their JSON
    dump; lists, tuples and dicts are walked; anything else is taken as it is.
    """
    method = getattr(value, "fingerprint", None)
    if callable(method):
        return method()
    if isinstance(value, BaseModel):
        return value.model_dump(mode="json")
    if isinstance(value, list | tuple):
        return [fingerprint(v) for v in value]
    if isinstance(value, dict):
        return {str(k): fingerprint(v) for k, v in value.items()}
    if isinstance(value, Path):
        return value.as_posix()
    return value


def step_digest(step: str, arguments: Mapping[str, Any]) -> str:
    """Hex sha256 identifying the work of `step` on `arguments` (64 characters).

    This is what the catalog stores as the step's ``input_hash``.
    """
    payload = {
        "step": step,
        "algorithm_version": algorithm_version(step),
        "mitk_version": mitk_version(),
        "product_format": PRODUCT_FORMAT,
        "arguments": {
            name: fingerprint(value)
            for name, value in sorted(arguments.items())
            if name not in EXCLUDED_ARGUMENTS
        },
    }
    return canonical_hash(payload)


def step_key(step: str, arguments: Mapping[str, Any]) -> str:
    """Prefect cache key of `step` on `arguments`: ``mitk-<step>-<digest>``."""
    return f"mitk-{step}-{step_digest(step, arguments)}"


def cache_key_fn(step: str) -> Callable[[Any, dict[str, Any]], str]:
    """A Prefect ``cache_key_fn`` for `step` (``(task_run_context, parameters) -> key``)."""

    def key(_context: Any, parameters: dict[str, Any]) -> str:
        return step_key(step, parameters)

    key.__name__ = f"{step}_cache_key"
    return key


def outputs_intact(
    catalog: Any, store: StoreSettings, stack_id: str, step: str, digest: str
) -> bool:
    """Whether `step` of `stack_id` is done under `digest` with all its products unchanged.

    Parameters
    ----------
    catalog : store.catalog.Catalog
        The store's catalog.
    store : StoreSettings
        The store (product paths are relative to its root).
    stack_id, step : str
    digest : str
        `step_digest` of the work about to be done.

    Returns
    -------
    bool
        False when the stack or step is unknown, the step is not ``done``, was done under
        another digest (other inputs, parameters or versions), or any product it recorded is
        missing or has other content than recorded. True otherwise: a cached result can be
        trusted.
    """
    summary = catalog.stack(stack_id)
    if summary is None:
        return False
    record = summary.steps.get(step)
    if record is None or record.status != "done" or record.input_hash != digest:
        return False
    root = store.root_path
    for product in catalog.products(stack_id):
        if product.step != step:
            continue
        path = root / product.path
        try:
            if sha256_file(path) != product.sha256:
                return False
        except OSError:
            return False
    return True
