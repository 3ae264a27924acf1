"""The compression study of a sol's stacks, on demand (`tasks.plan`).

``compression_study_flow(store, rover, sol)`` runs `mitk_ops.compression.compression_study` on
every stack of the sol (or the ones named) from their ``raw/`` copies and writes each one's
``plan/compression.json`` and ``plan/compression.png``, which the MI Browser's plan page shows.
Stacks run one after the other: each study already uses every core, and a study is an
occasional planning question, not part of the downlink. A stack that fails is reported and the
others go on; a study already made under the same key (inputs, parameters, algorithm
versions) is kept unless ``force``.
"""

from __future__ import annotations

from prefect import flow, get_run_logger

from flows.downlink import store_settings
from mitk_ops.compression import CODECS, DEFAULT_RATES
from mitk_ops.errors import BadInputError
from tasks.common import open_catalog, short_error
from tasks.plan import study_stack_compression

__all__ = ["compression_study_flow"]


@flow(name="compression-study", log_prints=False)
def compression_study_flow(
    store: str,
    rover: str,
    sol: int,
    stack_ids: list[str] | None = None,
    rates: list[float] | None = None,
    codecs: list[str] | None = None,
    force: bool = False,
    catalog_url: str | None = None,
) -> dict[str, dict]:
    """Study what compression does to each stack of `rover` sol `sol` in `store`.

    Returns
    -------
    dict
        Per stack id: ``recommended_bits_per_pixel``, ``study`` (store path), ``reused``; or
        ``error`` for a stack whose study failed.

    Raises
    ------
    BadInputError
        If the catalog has no such sol, or a named stack is not in it.
    """
    logger = get_run_logger()
    settings = store_settings(store, catalog_url)
    catalog = open_catalog(settings)
    known = [s.stack_id for s in catalog.stacks(rover, sol)]
    if not known:
        raise BadInputError(f"no stacks of {rover} sol {sol} in the catalog of {settings.root}")
    missing = sorted(set(stack_ids or []) - set(known))
    if missing:
        raise BadInputError(f"not stacks of {rover} sol {sol}: {', '.join(missing)}")
    results: dict[str, dict] = {}
    for stack_id in stack_ids or known:
        state = study_stack_compression(
            rover,
            sol,
            stack_id,
            settings,
            list(rates or DEFAULT_RATES),
            list(codecs or CODECS),
            force,
            return_state=True,
        )
        if state.is_completed():
            record = state.result()
            results[stack_id] = {
                "recommended_bits_per_pixel": record.recommended_bits_per_pixel,
                "study": record.study.path,
                "reused": record.reused,
            }
            logger.info(
                "stack %s: recommended %s bpp%s",
                stack_id,
                record.recommended_bits_per_pixel,
                " (kept)" if record.reused else "",
            )
        else:
            error = state.result(raise_on_failure=False)
            results[stack_id] = {"error": short_error(error)}
            logger.error("stack %s: compression study failed: %s", stack_id, results[stack_id])
    return results
