"""The compression study of one stored stack (`mitk_ops.compression.compression_study`).

Not a pipeline step: `flows.plan` runs it on demand. It reads the stack's ``raw/`` copies,
runs the study and writes ``plan/compression.json`` (the document ``mitk plan compression``
writes, plus the key it was made under) and ``plan/compression.png``. The key is the raw
inputs' content, the parameters and the versions of every algorithm the study runs; a study
already on disk under the same key is kept (unless forced).
"""

from __future__ import annotations

import json

from prefect import task

from mitk_ops.files import sha256_file
from schemas.pipeline import CompressionStudyRecord, StoreSettings
from schemas.provenance import InputRef
from store.atomic import encode_json, encode_png
from store.manifest import read_manifest, store_product
from tasks.cache import algorithm_version, step_digest
from tasks.common import (
    Timer,
    limit_threads,
    load_image,
    open_catalog,
    provenance_for,
    retry_if_transient,
    stack_paths,
)

__all__ = ["study_stack_compression", "STUDY_JSON", "STUDY_PNG"]

STUDY_JSON = "plan/compression.json"
STUDY_PNG = "plan/compression.png"
#: The algorithms a study runs: a new version of any of them makes older studies stale.
_STUDY_STEPS = ("shadow", "register", "parallax", "merge", "compression")


def _kept_study(paths, key: str, store: StoreSettings) -> CompressionStudyRecord | None:
    """The study on disk, when it was made under `key` and both its files are intact."""
    manifest = read_manifest(paths).products
    folder = paths.relative(paths.dir)
    entries = [manifest.get(f"{folder}/{name}") for name in (STUDY_JSON, STUDY_PNG)]
    if any(e is None for e in entries):
        return None
    for entry in entries:
        file = store.root_path / entry.product.path
        if not file.is_file() or sha256_file(file) != entry.product.sha256:
            return None
    document = json.loads((store.root_path / entries[0].product.path).read_text())
    if document.get("cache_key") != key:
        return None
    return CompressionStudyRecord(
        stack_id=paths.stack_id, rover=paths.rover, sol=paths.sol, step="compression",
        cache_key=key, provenance=entries[0].provenance, elapsed_s=0.0,
        study=entries[0].product, chart=entries[1].product,
        recommended_bits_per_pixel=document.get("recommended_bits_per_pixel"), reused=True,
    )


@task(name="compression-study", retries=1, retry_delay_seconds=[5],
      retry_condition_fn=retry_if_transient, task_run_name="compression-{stack_id}")
def study_stack_compression(
    rover: str,
    sol: int,
    stack_id: str,
    store: StoreSettings,
    rates: list[float],
    codecs: list[str],
    force: bool = False,
) -> CompressionStudyRecord:
    """Run (or keep) the compression study of stack `stack_id`.

    Raises
    ------
    BadInputError
        If the stack's raw copies are missing or unusable (named).
    """
    from mitk_ops import __version__
    from mitk_ops.compression import compression_study, study_chart
    from tasks.ingest import job_from_store

    limit_threads()
    job = job_from_store(store, rover, sol, stack_id)
    paths = stack_paths(store, rover, sol, stack_id)
    parameters = {
        "rates": sorted(float(r) for r in rates),
        "codecs": list(codecs),
        "reference_index": job.reference,
        "versions": {step: algorithm_version(step) for step in _STUDY_STEPS},
    }
    key = f"mitk-compression-{step_digest('compression', {'job': job, **parameters})}"
    if not force:
        kept = _kept_study(paths, key, store)
        if kept is not None:
            return kept
    catalog = open_catalog(store)
    with Timer() as timer:
        images = [load_image(member.path) for member in job.members]
        study = compression_study(
            images, job.reference, rates=parameters["rates"], codecs=parameters["codecs"],
            names=[member.name for member in job.members],
        )
        inputs = [InputRef(path=paths.relative(m.path), sha256=m.sha256) for m in job.members]
        provenance = provenance_for("compression", inputs, parameters)
        document = study.to_dict() | {
            "reference": job.reference,
            "inputs": [ref.model_dump(mode="json") for ref in inputs],
            "parameters": parameters,
            "mitk_version": __version__,
            "cache_key": key,
        }
        document.pop("timings_s")  # wall times would make every run's bytes different
        chart = study_chart(study)[..., ::-1]  # RGB -> OpenCV's BGR
        study_ref, _ = store_product(paths, STUDY_JSON, encode_json(document),
                                     kind="compression_study", provenance=provenance,
                                     step="compression", catalog=catalog)
        chart_ref, _ = store_product(paths, STUDY_PNG, encode_png(chart),
                                     kind="compression_chart", provenance=provenance,
                                     step="compression", catalog=catalog)
    return CompressionStudyRecord(
        stack_id=stack_id, rover=rover, sol=sol, step="compression", cache_key=key,
        provenance=provenance, elapsed_s=timer.elapsed, study=study_ref, chart=chart_ref,
        recommended_bits_per_pixel=study.recommended_bits_per_pixel,
    )
