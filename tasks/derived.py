"""Products the store does not keep, made on demand: registered and de-parallaxed images and
the parallax magnitude.

Each is a raw image (shadow-corrected where a cast shadow was found) resampled through what the
store does keep: the registration (``registered/registration.json``) and the correspondence
maps (``parallax/map_<i>.tif``). Making them takes a fraction of a second per stack, storing
them took more than the raw images themselves.

Two ways in, one computation (`mitk_ops.process.registered_images`, `parallax_magnitude`):

- `sources_of_steps`: from the pipeline's step descriptors (the publish step's previews);
- `sources_in_store`: from a stack folder alone, its manifest and records (``mitk export``).
  The inputs are the ones the stored registration and maps were made from (their provenance
  names them by content); a file changed since is refused, not silently used.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mitk_ops.errors import BadInputError
from mitk_ops.files import atomic_write_bytes, sha256_file
from schemas.pipeline import (
    IngestedStack,
    ParallaxProducts,
    RegistrationProducts,
    ShadowProducts,
    StoreSettings,
)
from schemas.provenance import InputRef
from schemas.store import Manifest
from store.layout import StackPaths
from store.manifest import read_manifest

__all__ = [
    "EXPORTS",
    "export_stack",
    "StackSources",
    "sources_of_steps",
    "sources_in_store",
    "registered_images_of",
    "deparallaxed_images_of",
    "parallax_magnitude_of",
]

#: What ``mitk export --what`` can write.
EXPORTS = ("registered", "parallax", "merged")

REGISTRATION_RECORD = "registered/registration.json"


@dataclass
class StackSources:
    """What a stack's derived images are made of.

    Attributes
    ----------
    images : list of (H, W) float32 or None
        Stack order, DN; shadow-corrected where a shadow was found (what registration saw).
        None: not read yet, `image` reads it with `loader` (so that reading one image and
        resampling another overlap).
    registrations : list of `mitk_ops.register.Registration`
    used : list of int
        Images the products may use (trusted registrations, the reference among them); the
        others' registered images are NaN.
    reference_index : int
    maps : list of (H, W, 2) float32 or None
        The stored correspondence maps (None: the parallax step has not run).
    inputs, map_inputs : list of InputRef
        By content, what the registered images (image sources and the registration record)
        and the maps were read from (`sources_in_store` only: provenance of exports).
    """

    images: list[np.ndarray]
    registrations: list
    used: list[int]
    reference_index: int
    maps: list[np.ndarray] | None = None
    inputs: list[InputRef] = field(default_factory=list)
    map_inputs: list[InputRef] = field(default_factory=list)
    loader: Callable[[int], np.ndarray] | None = None

    def image(self, index: int) -> np.ndarray:
        """Image `index`, read now if it was not yet (each index from one thread at a time)."""
        if self.images[index] is None:
            self.images[index] = self.loader(index)
        return self.images[index]

    @property
    def shape(self) -> tuple[int, int]:
        """The reference grid's (rows, cols)."""
        return self.image(self.reference_index).shape


def sources_of_steps(
    stack: IngestedStack,
    shadow: ShadowProducts,
    registration: RegistrationProducts,
    store: StoreSettings,
    parallax: ParallaxProducts | None = None,
) -> StackSources:
    """`StackSources` from the pipeline's step descriptors (maps read from the store)."""
    from tasks.common import load_map
    from tasks.register import registrations_of
    from tasks.shadow import stack_images

    maps = None if parallax is None else [load_map(store, p) for p in parallax.maps]
    return StackSources(stack_images(stack, shadow, store), registrations_of(registration),
                        registration.used, stack.reference_index, maps)


def registered_images_of(sources: StackSources, *, workers: int | None = None) -> list[np.ndarray]:
    """Every image on the reference grid by its homography, in the reference photometry.

    Parameters
    ----------
    sources : StackSources
    workers : int, optional
        Images resampled at once (threads; default one per core).

    Returns
    -------
    list of (H, W) float32
        DN, NaN where the image does not see the pixel (all NaN for images not used).
    """
    from mitk_ops.process import homography_maps

    shape = sources.shape

    def one(i: int) -> np.ndarray:
        reg = sources.registrations[i]
        [grid] = homography_maps([reg], shape, [0] if i in sources.used else [])
        return _resampled(sources, i, grid)

    return _per_image(one, len(sources.images), workers)


def deparallaxed_images_of(
    sources: StackSources, *, workers: int | None = None
) -> list[np.ndarray]:
    """Every image resampled through its correspondence map, in the reference photometry.

    Parameters
    ----------
    sources : StackSources
    workers : int, optional
        Images resampled at once (threads; default one per core).

    Returns
    -------
    list of (H, W) float32
        DN, NaN where the image does not see the pixel.
    """
    maps = _maps(sources)
    return _per_image(lambda i: _resampled(sources, i, maps[i]), len(sources.images), workers)


def _resampled(sources: StackSources, i: int, cmap: np.ndarray) -> np.ndarray:
    from mitk_ops.process import registered_images

    [image] = registered_images([sources.image(i)], [sources.registrations[i]], [cmap])
    return image


def _per_image(function, n: int, workers: int | None) -> list:
    from mitk_ops.parallel import map_in_threads

    done = map_in_threads(function, list(range(n)), workers=workers)
    return [done[i] for i in range(n)]


def parallax_magnitude_of(sources: StackSources) -> np.ndarray:
    """(H, W) float32: per reference pixel the largest parallax over the stack, px."""
    from mitk_ops.process import parallax_magnitude

    return parallax_magnitude(_maps(sources), sources.registrations, sources.reference_index)


def _maps(sources: StackSources) -> list[np.ndarray]:
    if sources.maps is None:
        raise BadInputError("the stack has no correspondence maps yet (parallax step not done)")
    return sources.maps


# --------------------------------------------------------------------- from a stack folder
def sources_in_store(paths: StackPaths, *, with_maps: bool = True) -> StackSources:
    """`StackSources` of a stack from its folder: manifest, registration record, maps.

    Parameters
    ----------
    paths : StackPaths
        The stack.
    with_maps : bool
        Also read the correspondence maps (needed for the de-parallaxed images).

    Returns
    -------
    StackSources

    Raises
    ------
    BadInputError
        The stack has no registration (or no maps when asked for), or an input of the
        registration or a map has other content than when it was used.
    """
    from mitk_ops.imageio import read_correspondence_map, read_image

    manifest = read_manifest(paths)
    record_path = f"{paths.relative(paths.dir)}/{REGISTRATION_RECORD}"
    entry = manifest.products.get(record_path)
    if entry is None:
        raise BadInputError("the stack has not been registered (no registration.json)", paths.dir)
    document = _checked_json(paths, record_path, entry.product.sha256)
    reference = int(document["reference"])
    records = document["images"]
    inputs = {ref.path: ref.sha256 for ref in entry.provenance.inputs}
    used_inputs = [InputRef(path=record_path, sha256=entry.product.sha256)]
    files = []
    for i, image_record in enumerate(records):
        # registration saw the shadow-corrected image wherever one is among its inputs
        corrected = f"{paths.relative(paths.shadow)}/corrected_{i}.tif"
        files.append(corrected if corrected in inputs else str(image_record["path"]))

    def load(i: int) -> np.ndarray:
        _check_hash(paths, files[i], inputs.get(files[i]))
        return read_image(paths.root / files[i])

    images: list[np.ndarray | None] = [None] * len(records)
    used_inputs += [InputRef(path=file, sha256=inputs.get(file) or sha256_file(paths.root / file))
                    for file in files]
    registrations = [_registration(r) for r in records]
    used = [i for i, r in enumerate(records) if i == reference or r.get("trusted", True)]
    maps, map_inputs = None, []
    if with_maps:
        maps = []
        for i in range(len(records)):
            map_path = _map_path(manifest, paths, i)
            map_entry = manifest.products[map_path]
            made_from = {ref.path: ref.sha256 for ref in map_entry.provenance.inputs}
            if made_from.get(record_path) != entry.product.sha256:
                raise BadInputError("made from another registration than the stored one: "
                                    "reprocess the stack", paths.root / map_path)
            _check_hash(paths, map_path, map_entry.product.sha256)
            maps.append(read_correspondence_map(paths.root / map_path))
            map_inputs.append(InputRef(path=map_path, sha256=map_entry.product.sha256))
    return StackSources(images, registrations, used, reference, maps, used_inputs, map_inputs,
                        loader=load)


def _map_path(manifest: Manifest, paths: StackPaths, index: int) -> str:
    folder = paths.relative(paths.parallax)
    for name in (f"map_{index}.tif", f"map_{index}.npy"):  # .npy: stores written before
        if f"{folder}/{name}" in manifest.products:
            return f"{folder}/{name}"
    raise BadInputError(f"the stack has no correspondence map of image {index} "
                        "(parallax step not done)", paths.parallax)


def _check_hash(paths: StackPaths, relpath: str, sha256: str | None) -> None:
    file = paths.root / relpath
    if not file.is_file():
        raise BadInputError("missing from the store: reprocess the stack", file)
    if sha256 is not None and sha256_file(file) != sha256:
        raise BadInputError("changed since the stack's products were made (sha256 differs): "
                            "reprocess the stack", file)


def _checked_json(paths: StackPaths, relpath: str, sha256: str) -> dict:
    _check_hash(paths, relpath, sha256)
    return json.loads((paths.root / relpath).read_text())


def _registration(record: dict):
    from mitk_ops.register import Registration

    rms = record.get("rms_dn")
    return Registration(
        homography_ref_to_img=np.asarray(record["homography_ref_to_img"], np.float64),
        gain=float(record["gain"]), offset=float(record["offset"]),
        rms_dn=float("inf") if rms is None else float(rms),
        overlap=float(record.get("overlap", 1.0)), converged=bool(record.get("converged", True)),
        confidence=float(record.get("confidence", 1.0)), flags=list(record.get("flags", [])),
    )


# --------------------------------------------------------------------- export
def export_stack(
    paths: StackPaths,
    what: str,
    out: str | Path | None = None,
    *,
    catalog=None,
    workers: int | None = None,
) -> list[Path]:
    """Write a stack's registered, de-parallaxed or merged images to a folder or the store.

    Parameters
    ----------
    paths : StackPaths
        The stack.
    what : {'registered', 'parallax', 'merged'}
        ``registered``: ``registered_<i>.tif`` (float32 DN, reference frame and photometry,
        NaN where unseen), and ``registration.json``; ``parallax``: ``deparallaxed_<i>.tif``
        (the same through the correspondence maps) and ``parallax_magnitude.tif`` (float32
        px); ``merged``: the stored ``merged.tif``, ``depth_index.tif``, ``depth_mm.tif``.
    out : str or Path, optional
        Folder to write to (uncompressed TIFF, as every command's output files). Default:
        cache them, compressed, in the stack's own folder
        (``registered/``, ``parallax/``), recorded in its manifest (and `catalog`) with their
        provenance; merge products are stored already and only listed.
    catalog : store.catalog.Catalog, optional
        Records products cached in the store.
    workers : int, optional
        Threads encoding files at once (default: one per core).

    Returns
    -------
    list of Path
        The files written (or, for merge products in the store, where they are).

    Raises
    ------
    BadInputError
        Unknown `what`, or the stack lacks the products it needs (see `sources_in_store`).

    Examples
    --------
    >>> paths = StackPaths("/data/store", "sim", 1, "sim-0001-a")
    >>> files = export_stack(paths, "registered", "out")  # doctest: +SKIP
    >>> [f.name for f in files]  # doctest: +SKIP
    ['registered_0.tif', ..., 'registered_4.tif', 'registration.json']
    """
    if what not in EXPORTS:
        raise BadInputError(f"--what must be one of {', '.join(EXPORTS)}, got {what!r}")
    if what == "merged":
        return _export_merged(paths, out)
    sources = sources_in_store(paths, with_maps=what == "parallax")
    n = len(sources.images)
    if what == "registered":
        folder, images = paths.registered, registered_images_of(sources)
        files = [(f"registered_{i}.tif", image, "registered", "DN") for i, image in
                 enumerate(images)]
        inputs, step = sources.inputs, "register"
    else:
        folder = paths.parallax
        files = [(f"deparallaxed_{i}.tif", image, "deparallaxed", "DN") for i, image in
                 enumerate(deparallaxed_images_of(sources))]
        files.append(("parallax_magnitude.tif", parallax_magnitude_of(sources),
                      "parallax_magnitude", "px"))
        inputs, step = sources.inputs + sources.map_inputs, "parallax"
    if out is not None:
        written = _write_files(Path(out), [(name, image) for name, image, _, _ in files],
                               workers)
        if what == "registered":
            record = Path(out) / "registration.json"
            atomic_write_bytes(record, (paths.registered / "registration.json").read_bytes())
            written.append(record)
        return written
    from tasks.common import provenance_for

    provenance = provenance_for(step, inputs, {"reference_index": sources.reference_index,
                                                "derived": what, "n_images": n})
    return [_cache_in_store(paths, folder, name, image, kind, units, provenance, catalog)
            for name, image, kind, units in files]


def _write_files(folder: Path, files: list[tuple[str, np.ndarray]],
                 workers: int | None) -> list[Path]:
    from mitk_ops.imageio import write_tiff
    from mitk_ops.parallel import map_in_threads

    folder.mkdir(parents=True, exist_ok=True)

    def one(k: int) -> Path:
        name, image = files[k]
        # uncompressed, as every command's output files (any tool reads them)
        write_tiff(folder / name, np.asarray(image, np.float32))
        return folder / name

    done = map_in_threads(one, list(range(len(files))), workers=workers)
    return [done[k] for k in range(len(files))]


def _cache_in_store(paths, folder, name, image, kind, units, provenance, catalog) -> Path:
    from store.manifest import store_product

    relpath = f"{folder.name}/{name}"
    store_product(paths, relpath, np.asarray(image, np.float32), kind=kind,
                  provenance=provenance, units=units, step="export", catalog=catalog)
    return paths.dir / relpath


def _export_merged(paths: StackPaths, out: str | Path | None) -> list[Path]:
    manifest = read_manifest(paths)
    folder = paths.relative(paths.merge)
    names = [name for name in ("merged.tif", "depth_index.tif", "depth_mm.tif")
             if f"{folder}/{name}" in manifest.products]
    if "merged.tif" not in names:
        raise BadInputError("the stack has no merge yet (merge step not done)", paths.merge)
    files = []
    for name in names:
        relpath = f"{folder}/{name}"
        _check_hash(paths, relpath, manifest.products[relpath].product.sha256)
        source = paths.root / relpath
        if out is None:
            files.append(source)
            continue
        target = Path(out) / name
        atomic_write_bytes(target, source.read_bytes())
        files.append(target)
    return files
