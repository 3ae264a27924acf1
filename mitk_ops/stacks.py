"""Sorting a downlink into stacks: focus stacks, stereo pairs, mosaics and singles.

Products are grouped by rover, sol, camera, sequence, filter and rover frame (site, drive of
the camera model's reference frame). Inside a group the camera models place every image:
where the centre of its field, at the camera's nominal working distance (70 mm for the MI),
falls in another image's field, in fractions of the image width. Images whose fields share a
centre (to 10 % of the field) are at one *station*: the camera moved along its axis, and two
or more of them form a focus stack, ordered far to near (docs/design.md: reference = farthest).
Single images whose fields overlap or touch (closer than 1.5 fields) form a stereo pair (two,
less than 0.6 field apart) or a mosaic. In a mosaic, images taken one after the other (clock
order) less than 0.6 field apart are a stereo pair; two or more such pairs make a *mosaic of
stereo pairs*: each pair is a stereo stack of its own, and a ``mosaic`` stack (id: its first
image's, ``-mosaic`` added) names them in `StackRecord.pairs` (their meshes are registered into
one, docs/mosaic.md); its unpaired images, if any, form a mosaic or single of their own.
A single image less than 0.6 field beside a focus stack
forms a stereo pair with the stack's member nearest to it along its axis (the same range: the
same scale and focus); that member is then in both stacks, and the pair's mesh is textured
with the stack's merge. Anything else is a single.

Nothing is dropped silently: unreadable files, duplicates, name/label conflicts and images
without a camera model are returned as `QuarantineEntry` objects with the reason.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mitk_ops import camera as cmod
from mitk_ops.errors import BadInputError
from mitk_ops.files import sha256_file
from mitk_ops.imageio import PDS_SUFFIXES, PLAIN_SUFFIXES
from mitk_ops.pds import LABEL_SUFFIXES, data_file_for_label, read_product
from schemas.products import ProductRecord, QuarantineEntry, StackRecord

log = logging.getLogger("mitk.stacks")

MANIFEST_NAME = "stacks.json"
SIMULATOR_TRUTH_NAME = "truth.json"  # marks `mitk simulate` ground-truth folders
NOMINAL_RANGE_M = {"MI": 0.07}
DEFAULT_RANGE_M = 2.0
SAME_STATION_FIELDS = 0.1
NEIGHBOUR_FIELDS = 1.5
STEREO_MAX_FIELDS = 0.6
STEREO_MAX_AXIAL = 0.2  # a mosaic's stereo pair: move along the axis / sideways move, at most

_SIGNATURES = (b"\x89PNG\r\n\x1a\n", b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+", b"\xff\xd8")


# --- geometry ---------------------------------------------------------------------------------
def _field_offsets(records: Sequence[ProductRecord]) -> np.ndarray:
    """``(n, n)`` symmetric matrix: how far apart the images' field centres are, in fields.

    Entry ``(i, j)`` is the larger of: where image j's field centre (its axis at the nominal
    range) lands in image i, measured from i's principal point in image widths, and the same
    with i and j swapped. Infinite when a centre is behind the other camera.
    """
    models = [cmod.from_record(r) for r in records]
    n = len(records)
    centres = np.array(
        [
            m.C + NOMINAL_RANGE_M.get(r.camera_family, DEFAULT_RANGE_M) * m.A
            for r, m in zip(records, models, strict=True)
        ]
    )
    out = np.zeros((n, n))
    for i, (rec_i, model_i) in enumerate(zip(records, models, strict=True)):
        offsets = model_i.project(centres) - np.array(model_i.principal_point)
        out[i] = np.linalg.norm(offsets, axis=1) / float(rec_i.samples or 1024)
    out = np.nan_to_num(out, nan=np.inf)
    return np.maximum(out, out.T)


def _clusters(linked: np.ndarray) -> list[list[int]]:
    """Connected components of a boolean adjacency matrix, each sorted, in order of first."""
    n = len(linked)
    parent = list(range(n))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, j in zip(*np.nonzero(np.triu(linked, 1)), strict=True):
        parent[root(int(i))] = root(int(j))
    groups: dict[int, list[int]] = defaultdict(list)
    for i in range(n):
        groups[root(i)].append(i)
    return sorted(groups.values(), key=lambda g: g[0])


def _stack_id(records: Sequence[ProductRecord]) -> str:
    first = min(records, key=lambda r: r.sclk)
    return (
        f"{first.rover}-sol{first.sol:04d}-{first.camera.lower()}-"
        f"{first.sequence_id or 'noseq'}-{int(first.sclk)}"
    )


def _make_stack(kind: str, members: list[ProductRecord], **extra: Any) -> StackRecord:
    first = members[0]
    return StackRecord(
        stack_id=_stack_id(members),
        rover=first.rover,
        sol=first.sol,
        kind=kind,
        camera=first.camera,
        sequence_id=first.sequence_id,
        filter=first.filter,
        members=[r.path for r in members],
        records=list(members),
        reference=0,
        source="label",
        **extra,
    )


def _focus_stack(members: list[ProductRecord]) -> StackRecord:
    models = [cmod.from_record(r) for r in members]
    mean_axis = np.mean([m.A for m in models], axis=0)
    mean_axis /= np.linalg.norm(mean_axis)
    # A points toward the target: the smallest position along it is the farthest camera.
    along = [float(m.C @ mean_axis) for m in models]
    order = sorted(range(len(members)), key=lambda k: (along[k], members[k].sclk))
    ref = models[order[0]]
    distances = [float((models[k].C - ref.C) @ ref.A) * 1000.0 for k in order]
    return _make_stack("focus", [members[k] for k in order], axis_distance_mm=distances)


def _lateral_stack(members: list[ProductRecord], fields_apart: float) -> StackRecord:
    members = sorted(members, key=lambda r: r.sclk)
    models = [cmod.from_record(r) for r in members]
    axis = np.mean([m.A for m in models], axis=0)
    axis /= np.linalg.norm(axis)
    baseline = max(
        float(np.linalg.norm((a.C - b.C) - ((a.C - b.C) @ axis) * axis))
        for a in models
        for b in models
    )
    kind = "stereo" if len(members) == 2 and fields_apart < STEREO_MAX_FIELDS else "mosaic"
    return _make_stack(kind, members, baseline_mm=baseline * 1000.0)


#: Suffix of a mosaic-of-pairs stack's id (its first pair's id would be the same otherwise).
MOSAIC_SUFFIX = "-mosaic"


def _stereo_pairs(members: list[ProductRecord], apart: np.ndarray) -> list[tuple[int, int]]:
    """Stereo pairs among a cluster's images: consecutive in clock order (the arm takes a
    pair's two images one after the other), less than `STEREO_MAX_FIELDS` apart, greedily
    from the first. `members` are in clock order, `apart` their field offsets."""
    models = [cmod.from_record(r) for r in members]
    pairs, k = [], 0
    while k + 1 < len(members):
        step = models[k + 1].C - models[k].C
        along = abs(float(step @ models[k].A))
        sideways = float(np.linalg.norm(step - (step @ models[k].A) * models[k].A))
        # a pair is a sideways move at one range (an arm move to a new standoff is not)
        if (SAME_STATION_FIELDS <= apart[k, k + 1] < STEREO_MAX_FIELDS
                and along < STEREO_MAX_AXIAL * sideways):
            pairs.append((k, k + 1))
            k += 2
        else:
            k += 1
    return pairs


def _lateral_stacks(members: list[ProductRecord], apart: np.ndarray) -> list[StackRecord]:
    """A cluster of overlapping lone images: a stereo pair, a mosaic of stereo pairs (the
    pairs and the mosaic naming them, then a stack of any unpaired images), or a mosaic."""
    order = sorted(range(len(members)), key=lambda k: members[k].sclk)
    members = [members[k] for k in order]
    apart = apart[np.ix_(order, order)]
    pairs = _stereo_pairs(members, apart) if len(members) > 3 else []
    if len(pairs) < 2:
        return [_lateral_stack(members, float(apart.max()))]
    stacks = [_lateral_stack([members[a], members[b]], float(apart[a, b])) for a, b in pairs]
    paired = sorted(k for pair in pairs for k in pair)
    mosaic = _lateral_stack([members[k] for k in paired], float(apart.max()))
    stacks.append(mosaic.model_copy(update={
        "kind": "mosaic", "stack_id": mosaic.stack_id + MOSAIC_SUFFIX,
        "pairs": [s.stack_id for s in stacks]}))
    rest = [k for k in range(len(members)) if k not in paired]
    if len(rest) == 1:
        stacks.append(_make_stack("single", [members[rest[0]]]))
    elif rest:
        stacks.append(_lateral_stack([members[k] for k in rest],
                                     float(apart[np.ix_(rest, rest)].max())))
    return stacks


def _pair_with_focus_station(
    records: list[ProductRecord], lone: int, stations: list[list[int]], apart: np.ndarray
) -> StackRecord | None:
    """The stereo pair of a lone image and the nearest focus station beside it, or None.

    The station's member is the one nearest to the lone image along the lone image's axis.
    The pair's id is the lone image's (its stack's would be the focus stack's when that
    member is the station's first image).
    """
    beside = [(float(apart[lone, station].min()), station) for station in stations]
    beside = [(d, st) for d, st in beside if SAME_STATION_FIELDS <= d < STEREO_MAX_FIELDS]
    if not beside:
        return None
    fields_apart, station = min(beside, key=lambda item: item[0])
    model = cmod.from_record(records[lone])
    along = [abs(float((cmod.from_record(records[j]).C - model.C) @ model.A)) for j in station]
    member = station[int(np.argmin(along))]
    pair = _lateral_stack([records[member], records[lone]], fields_apart)
    return pair.model_copy(update={"stack_id": _stack_id([records[lone]])})


def _sort_group(records: list[ProductRecord]) -> list[StackRecord]:
    records = sorted(records, key=lambda r: r.sclk)
    if len(records) == 1:
        return [_make_stack("single", records)]
    apart = _field_offsets(records)
    stations = _clusters(apart < SAME_STATION_FIELDS)
    stacks = [_focus_stack([records[k] for k in s]) for s in stations if len(s) > 1]
    lone = [s[0] for s in stations if len(s) == 1]
    if lone:
        sub = apart[np.ix_(lone, lone)]
        for cluster in _clusters(sub < NEIGHBOUR_FIELDS):
            members = [records[lone[k]] for k in cluster]
            if len(members) == 1:
                focus = [st for st in stations if len(st) > 1]
                pair = _pair_with_focus_station(records, lone[cluster[0]], focus, apart)
                stacks.append(pair or _make_stack("single", members))
            else:
                stacks += _lateral_stacks(members, sub[np.ix_(cluster, cluster)])
    return stacks


def _group_key(record: ProductRecord) -> tuple:
    model = record.camera_model
    frame: tuple = ()
    if model is not None and model.reference_index:
        # ROVER_FRAME moves with every drive (site, drive); SITE_FRAME only with the site
        depth = 1 if (model.reference_frame or "").upper() == "SITE_FRAME" else 2
        frame = ((model.reference_frame or "").upper(), tuple(model.reference_index[:depth]))
    return (record.rover, record.sol, record.camera, record.sequence_id, record.filter, frame)


def _stack_order(stack: StackRecord) -> tuple:
    """Sort key of sorted stacks: rover, sol, then the clock of the first image."""
    return (stack.rover or "", stack.sol or 0, min(r.sclk for r in stack.records))


def sort_downlink(
    records: Iterable[ProductRecord],
) -> tuple[list[StackRecord], list[QuarantineEntry]]:
    """Sort product records into stacks.

    Parameters
    ----------
    records : iterable of ProductRecord
        Typically from ``read_product(path, labels_only=True)``.

    Returns
    -------
    stacks : list of StackRecord
        Ordered by rover, sol and clock; members of a focus stack run far to near.
    quarantine : list of QuarantineEntry
        Records left out and why: duplicates (same content or same PRODUCT_ID), file name
        disagreeing with the label, unusable pixel data, no camera model.
    """
    quarantine: list[QuarantineEntry] = []
    usable: list[ProductRecord] = []
    by_hash: dict[str, ProductRecord] = {}
    by_id: dict[str, ProductRecord] = {}
    for record in sorted(records, key=lambda r: r.path):
        reason = None
        if record.sha256 in by_hash:
            reason = f"duplicate of {by_hash[record.sha256].path} (same content)"
        elif record.product_id and record.product_id.upper() in by_id:
            other = by_id[record.product_id.upper()]
            reason = (
                f"duplicate PRODUCT_ID {record.product_id} of {other.path} with different content"
            )
        elif record.data_problems:
            reason = "; ".join(record.data_problems)
        elif record.conflicts:
            reason = "file name and label disagree: " + "; ".join(record.conflicts)
        elif record.camera_model is None:
            reason = "no camera model (GEOMETRIC_CAMERA_MODEL) in the label: cannot place it"
        by_hash.setdefault(record.sha256, record)
        if record.product_id:
            by_id.setdefault(record.product_id.upper(), record)
        if reason is None:
            usable.append(record)
        else:
            log.info("%s: quarantined: %s", record.path, reason)
            quarantine.append(QuarantineEntry(path=record.path, reason=reason))

    groups: dict[tuple, list[ProductRecord]] = defaultdict(list)
    for record in usable:
        groups[_group_key(record)].append(record)
    stacks = [stack for group in groups.values() for stack in _sort_group(group)]
    stacks.sort(key=_stack_order)
    return stacks, quarantine


@dataclass(frozen=True)
class JoinedStacks:
    """New stacks of a downlink after joining the stacks already stored (`join_stored_stacks`).

    Attributes
    ----------
    stacks : list of StackRecord
        Every stack holding at least one new product. One that grew from a stored stack keeps
        that stack's id and holds all its members (old and new), sorted as if they had come in
        one downlink.
    grown : dict of str to int
        Stack id -> number of images the stored version had, for the stacks that grew.
    quarantine : list of QuarantineEntry
        New files with the PRODUCT_ID of a stored member but other content: set aside.

    A file already stored (a rerun of the same downlink, a re-sent copy) is a member like
    any other: its stack comes back with the members it had, and its steps are found done.
    """

    stacks: list[StackRecord]
    grown: dict[str, int]
    quarantine: list[QuarantineEntry]


def join_stored_stacks(
    new: Sequence[StackRecord],
    stored: Sequence[StackRecord],
    held: Sequence[ProductRecord] = (),
) -> JoinedStacks:
    """Sort a downlink's stacks together with the stacks already in the store.

    MER images of one stack may arrive in several downlinks, days or months apart. The new
    products of a (rover, sol, camera, sequence, filter, frame) group that already has stored
    stacks are sorted again with those stacks' members (`sort_downlink`'s station rules), so a
    late image joins its stack instead of starting a second one. A resulting stack that
    contains stored members keeps the id of the stored stack it grew from (the earliest, if
    it joins several), so its products and history stay in one place.

    Parameters
    ----------
    new : sequence of StackRecord
        Stacks sorted from the new downlink (labelled products only are joined; plain-image
        stacks pass through).
    stored : sequence of StackRecord
        Stacks already in the store, with their members' records (read from the raw copies).
    held : sequence of ProductRecord
        Products kept from earlier downlinks that made no stack yet (a lone image of a
        sequence): they join like stored members, but give no stack its id.

    Returns
    -------
    JoinedStacks

    Examples
    --------
    >>> join_stored_stacks([], []).stacks
    []
    """
    # a focus stack's member may also be in a stereo pair: a stack grows from stored stacks
    # of its own kind
    owner_of = {(r.sha256, s.kind): s.stack_id for s in stored for r in s.records}
    size_of = {s.stack_id: len(s.records) for s in stored}
    stored_hashes = {sha for sha, _kind in owner_of}
    # a held copy that has joined a stored stack since is that stack's member
    earlier = list({r.sha256: r for s in stored for r in s.records}.values())
    earlier += [r for r in held if r.sha256 not in stored_hashes]
    by_product_id = {r.product_id.upper(): r for r in earlier if r.product_id}
    where = {sha: stack_id for (sha, _kind), stack_id in owner_of.items()}
    where.update({r.sha256: "held" for r in earlier if r.sha256 not in where})
    quarantine: list[QuarantineEntry] = []
    passthrough: list[StackRecord] = []
    arrived: list[ProductRecord] = []
    for stack in new:
        if stack.pairs is not None:
            continue  # a mosaic of pairs: its records are its pairs', sorted again below
        if not stack.records:
            passthrough.append(stack)
            continue
        for record in stack.records:
            known = by_product_id.get((record.product_id or "").upper())
            if known is not None and known.sha256 != record.sha256:
                quarantine.append(QuarantineEntry(
                    path=record.path,
                    reason=f"PRODUCT_ID {record.product_id} is already in stack "
                    f"{where[known.sha256]} with different content ({Path(known.path).name}): "
                    "set aside, the stored products are kept",
                ))
            else:
                arrived.append(record)
    # a file that was stored before counts once, by its new path (a rerun, a re-send); only
    # the groups this downlink touches are sorted again
    arrived_hashes = {r.sha256 for r in arrived}
    groups: dict[tuple, list[ProductRecord]] = defaultdict(list)
    for record in arrived:
        groups[_group_key(record)].append(record)
    for record in earlier:
        key = _group_key(record)
        if key in groups and record.sha256 not in arrived_hashes:
            groups[key].append(record)
    stacks: list[StackRecord] = []
    grown: dict[str, int] = {}
    for records in groups.values():
        group = _sort_group(records)
        renamed: dict[str, str] = {}
        for k, stack in enumerate(group):
            owners = sorted({owner_of[r.sha256, stack.kind] for r in stack.records
                             if (r.sha256, stack.kind) in owner_of})
            if owners:
                renamed[stack.stack_id] = owners[0]
                group[k] = stack = stack.model_copy(update={"stack_id": owners[0]})
                touched = any(r.sha256 in arrived_hashes for r in stack.records)
                if touched and (len(stack.records) != size_of[owners[0]] or len(owners) > 1):
                    grown[owners[0]] = size_of[owners[0]]
        for stack in group:
            if not any(r.sha256 in arrived_hashes for r in stack.records):
                continue  # a stored stack this downlink did not touch
            if stack.pairs is not None:  # a mosaic names its pairs by their stored ids
                stack = stack.model_copy(update={"pairs": [renamed.get(p, p)
                                                           for p in stack.pairs]})
            stacks.append(stack)
    stacks.sort(key=_stack_order)
    return JoinedStacks(stacks + passthrough, grown, quarantine)


# --- plain images -----------------------------------------------------------------------------
def _natural_key(name: str) -> list:
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


def _plain_stack_id(prefix: str, label: str, paths: Sequence[Path]) -> str:
    digest = hashlib.sha256("".join(sha256_file(p) for p in paths).encode()).hexdigest()[:10]
    slug = re.sub(r"[^A-Za-z0-9]+", "-", label).strip("-").lower() or "root"
    return f"{prefix}-{slug}-{digest}"


def _plain_problem(path: Path) -> str | None:
    try:
        with open(path, "rb") as fh:
            head = fh.read(8)
    except OSError as exc:
        return f"unreadable ({exc.strerror})"
    if path.suffix.lower() == ".pgm":
        return None if head.startswith((b"P2", b"P5")) else "not a PGM file (bad signature)"
    if not head.startswith(_SIGNATURES):
        return "not a PNG, TIFF or JPEG file (bad signature): corrupt or misnamed"
    return None


def _read_manifest(manifest: Path) -> list[dict[str, Any]]:
    try:
        data = json.loads(manifest.read_text())
    except (OSError, ValueError) as exc:
        raise BadInputError(f"cannot read the stacks manifest ({exc})", manifest) from None
    entries = data.get("stacks") if isinstance(data, dict) else data
    if not isinstance(entries, list):
        raise BadInputError('manifest must be {"stacks": [...]} or a list of stacks', manifest)
    out = []
    for k, entry in enumerate(entries):
        if isinstance(entry, list):
            entry = {"members": entry}
        if not isinstance(entry, dict) or not isinstance(entry.get("members"), list):
            raise BadInputError(f"manifest stack {k} has no list of members", manifest)
        if not entry["members"]:
            raise BadInputError(f"manifest stack {k} has no members", manifest)
        out.append(entry)
    return out


def group_plain_images(
    paths: Iterable[str | Path],
    root: str | Path | None = None,
    manifest: str | Path | None = None,
) -> tuple[list[StackRecord], list[QuarantineEntry]]:
    """Group image files without metadata (PNG/TIFF/JPEG) into stacks.

    Parameters
    ----------
    paths : iterable of str or Path
        The image files.
    root : str or Path, optional
        Folder the stack ids are made relative to (default: no prefix folder).
    manifest : str or Path, optional
        JSON file ``{"stacks": [{"members": [...], "stack_id"?, "kind"?, "rover"?, "sol"?},
        ...]}`` (or a bare list of member lists); member paths are relative to the manifest's
        folder. Files it lists are taken in its order; the others go by folder.

    Returns
    -------
    stacks : list of StackRecord
        One per manifest entry, then one per folder (files in natural name order); the first
        image is the reference. Two or more images make a focus stack, one a single.
    quarantine : list of QuarantineEntry
        Files that are not images, and manifest members that do not exist.
    """
    quarantine: list[QuarantineEntry] = []
    remaining: dict[Path, Path] = {}
    for p in paths:
        p = Path(p)
        problem = _plain_problem(p)
        if problem:
            quarantine.append(QuarantineEntry(path=str(p), reason=problem))
        else:
            remaining[p.resolve()] = p
    stacks: list[StackRecord] = []
    if manifest is not None:
        manifest = Path(manifest)
        for k, entry in enumerate(_read_manifest(manifest)):
            members = []
            for name in entry["members"]:
                member = manifest.parent / name
                if not member.is_file():
                    quarantine.append(
                        QuarantineEntry(
                            path=str(member), reason=f"listed in {manifest} but not found"
                        )
                    )
                    continue
                members.append(remaining.pop(member.resolve(), member))
            if not members:
                continue
            kind = entry.get("kind") or ("focus" if len(members) > 1 else "single")
            stacks.append(
                StackRecord(
                    stack_id=entry.get("stack_id") or _plain_stack_id("manifest", str(k), members),
                    rover=entry.get("rover"),
                    sol=entry.get("sol"),
                    kind=kind,
                    members=[str(m) for m in members],
                    reference=int(entry.get("reference", 0)),
                    source="manifest",
                )
            )
    by_folder: dict[Path, list[Path]] = defaultdict(list)
    for p in remaining.values():
        by_folder[p.parent].append(p)
    for folder in sorted(by_folder, key=lambda f: str(f)):
        members = sorted(by_folder[folder], key=lambda p: _natural_key(p.name))
        label = os.path.relpath(folder, root) if root is not None else folder.name
        stacks.append(
            StackRecord(
                stack_id=_plain_stack_id("plain", label, members),
                kind="focus" if len(members) > 1 else "single",
                members=[str(m) for m in members],
                reference=0,
                source="folder",
            )
        )
    return stacks, quarantine


# --- a downlink folder ------------------------------------------------------------------------
def find_products(
    folder: str | Path,
) -> tuple[list[Path], list[Path], list[QuarantineEntry], list[QuarantineEntry]]:
    """List the files of a downlink folder (recursively; hidden files and folders skipped).

    A sub-folder holding a ``truth.json`` is a simulator's ground truth (``mitk simulate``
    writes depth maps and sharp references there): its files are not images of the target
    and are ignored, as is every file that is neither an image nor a product.

    Returns
    -------
    products : list of Path
        One path per PDS3 product: its data file, or its label when no data file of the same
        name is beside it (reading it then reports what is missing).
    plain : list of Path
        PNG/TIFF/JPEG/PGM files.
    rejected : list of QuarantineEntry
        Files that look like products but are not (a ``.IMG`` without a readable label is
        found later, by reading it).
    ignored : list of QuarantineEntry
        Files that are neither images nor products (notes, ``.json``, ``.npy``) and the
        simulator's ground-truth folders, with the reason: reported, not processed.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise BadInputError("not a folder", folder)
    data: list[Path] = []
    labels: list[Path] = []
    plain: list[Path] = []
    rejected: list[QuarantineEntry] = []
    ignored: list[QuarantineEntry] = []
    for dirpath, dirnames, filenames in os.walk(folder):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        if Path(dirpath) != folder and SIMULATOR_TRUTH_NAME in filenames:
            dirnames[:] = []
            ignored.append(
                QuarantineEntry(path=dirpath, reason="a simulator's ground truth (truth.json)")
            )
            continue
        for name in sorted(filenames):
            path = Path(dirpath) / name
            suffix = path.suffix.lower()
            if name.startswith(".") or (Path(dirpath) == folder and name == MANIFEST_NAME):
                continue
            if suffix in LABEL_SUFFIXES:
                labels.append(path)
            elif suffix in PDS_SUFFIXES:
                data.append(path)
            elif suffix in PLAIN_SUFFIXES:
                plain.append(path)
            else:
                ignored.append(
                    QuarantineEntry(
                        path=str(path),
                        reason=f"not an image or product (file type {suffix or 'none'!r}; "
                        "expected .IMG/.LBL, PNG, TIFF or JPEG)",
                    )
                )
    known = {p.resolve() for p in data}
    products = list(data)
    for label in labels:
        companion = data_file_for_label(label)
        if companion is None or companion.resolve() not in known:
            products.append(label)
    return sorted(products, key=str), plain, rejected, ignored


def scan_downlink(
    folder: str | Path,
    manifest: str | Path | None = None,
    check_pixels: bool = False,
) -> tuple[list[StackRecord], list[QuarantineEntry]]:
    """Read the labels of every file in a downlink folder and sort them into stacks.

    Parameters
    ----------
    folder : str or Path
        The inbox; searched recursively.
    manifest : str or Path, optional
        Stacks manifest for plain images (see `group_plain_images`); default
        ``folder/stacks.json`` if it exists.
    check_pixels : bool
        Also read and check every product's pixels (slower; labels-only reading already
        catches truncation and bad pointers).

    Returns
    -------
    stacks : list of StackRecord
        PDS3 stacks (by rover, sol, clock), then plain-image stacks.
    quarantine : list of QuarantineEntry
        Every file not in a stack, with the reason, sorted by path.

    Examples
    --------
    >>> import tempfile
    >>> from mitk_ops.simulate_downlink import write_synthetic_downlink
    >>> truth = write_synthetic_downlink(tempfile.mkdtemp(), seed=1, size=32)
    >>> stacks, quarantined = scan_downlink(truth.folder)
    >>> sorted(s.kind for s in stacks) == sorted(kind for kind, _ in truth.stacks)
    True
    >>> len(quarantined) == len(truth.quarantined)
    True
    """
    from mitk_ops.terrain import terrain_files

    folder = Path(folder)
    products, plain, quarantine, ignored = find_products(folder)
    # terrain meshes and their JSON are read by the 3-D branch (mitk_ops.terrain)
    _descriptors, claimed = terrain_files(folder)
    ignored = [entry for entry in ignored if Path(entry.path).resolve() not in claimed]
    # in a downlink a stray file is an anomaly: put aside (nothing is lost), with the reason
    quarantine += [entry for entry in ignored if Path(entry.path).is_file()]
    for entry in ignored:
        if not Path(entry.path).is_file():
            log.info("%s: ignored: %s", entry.path, entry.reason)
    if manifest is None and (folder / MANIFEST_NAME).is_file():
        manifest = folder / MANIFEST_NAME
    records: list[ProductRecord] = []
    failed: list[QuarantineEntry] = []
    for path in products:
        try:
            _pixels, record = read_product(path, labels_only=not check_pixels)
        except BadInputError as exc:
            log.info("%s: quarantined: %s", path, exc.problem)
            failed.append(QuarantineEntry(path=str(path), reason=exc.problem))
            continue
        records.append(record)
    # a data file named differently from its label is reached through the label
    read = {Path(r.path).resolve() for r in records}
    quarantine += [q for q in failed if Path(q.path).resolve() not in read]
    stacks, rejected = sort_downlink(records)
    quarantine += rejected
    try:
        plain_stacks, plain_rejected = group_plain_images(plain, root=folder, manifest=manifest)
    except BadInputError as exc:
        quarantine.append(QuarantineEntry(path=str(manifest), reason=exc.problem))
        plain_stacks, plain_rejected = group_plain_images(plain, root=folder)
    quarantine += plain_rejected
    return stacks + plain_stacks, sorted(quarantine, key=lambda q: q.path)
