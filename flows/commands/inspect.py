"""``mitk inspect PRODUCT... [--json] [--stacks] [--pixels]``: show what mitk reads from products.

Each PRODUCT is a PDS3 product (``.IMG``, or its ``.LBL``) or a folder (searched recursively,
as a downlink). Every product's parsed record is printed: rover, sol, SCLK, camera, product
type, sequence, filter, exposure, camera model, arm pose; ``--stacks`` adds how the set would be
sorted into stacks. A product that cannot be read is reported on stderr and the others are
still shown; the exit status is then 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from mitk_ops.errors import BadInputError

# Keys every --json object carries (docs/design.md, command-line contract); the rest of the record
# follows them.
JSON_KEYS = (
    "path",
    "rover",
    "sol",
    "sclk",
    "camera",
    "product_type",
    "sequence_id",
    "filter",
    "camera_model",
)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``inspect`` sub-command."""
    parser = subparsers.add_parser(
        "inspect",
        description="Print what mitk reads from MER PDS3 products: rover, sol, SCLK, camera, "
        "product type, sequence, filter, exposure, camera model and arm pose. Folders are "
        "searched like a downlink. Unreadable products are reported and skipped (exit 2).",
    )
    parser.add_argument(
        "products",
        nargs="+",
        type=Path,
        metavar="PRODUCT",
        help="a .IMG product, its .LBL label, or a folder of them",
    )
    parser.add_argument("--json", action="store_true", help="print JSON instead of text")
    parser.add_argument(
        "--stacks",
        action="store_true",
        help="also show how the products would be sorted into stacks (and what is quarantined)",
    )
    parser.add_argument(
        "--pixels",
        action="store_true",
        help="also read the pixels (checks the data; shows the DN range)",
    )
    parser.set_defaults(func=run)


def _expand(
    paths: list[Path],
) -> tuple[list[Path], list[Path], list[tuple[Path, str]], list[tuple[Path, str]]]:
    """Products and plain images named on the command line (folders expanded), failures, and
    the files of folders that are neither (ignored, with the reason)."""
    from mitk_ops.imageio import PLAIN_SUFFIXES
    from mitk_ops.stacks import find_products

    products: list[Path] = []
    plain: list[Path] = []
    failures: list[tuple[Path, str]] = []
    ignored: list[tuple[Path, str]] = []
    for path in paths:
        if path.is_dir():
            found, images, rejected, skipped = find_products(path)
            products += found
            plain += images
            failures += [(Path(q.path), q.reason) for q in rejected]
            ignored += [(Path(q.path), q.reason) for q in skipped]
        elif path.suffix.lower() in PLAIN_SUFFIXES:
            plain.append(path)
        else:
            products.append(path)
    return products, plain, failures, ignored


def _json_record(record: Any, pixel_range: tuple[float, float] | None) -> dict[str, Any]:
    data = record.model_dump(mode="json")
    out = {key: data.pop(key) for key in JSON_KEYS}
    out.update(data)
    if pixel_range is not None:
        out["dn_min"], out["dn_max"] = pixel_range
    return out


def _text_record(record: Any, pixel_range: tuple[float, float] | None) -> str:
    lines = [
        f"{record.path}"
        + (f"  (label {record.label_path})" if record.label_path != record.path else "")
    ]
    sol_from = "PLANET_DAY_NUMBER" if record.sol_source == "label" else "from SCLK"
    lines.append(
        f"  {record.rover} sol {record.sol} ({sol_from})  SCLK {record.sclk:.3f}  "
        f"{record.camera}  product {record.product_id or '?'} ({record.product_type or '?'})"
    )
    exposure = f"{record.exposure:g} ms" if record.exposure is not None else "?"
    cover = f" (dust cover {record.dust_cover})" if record.dust_cover else ""
    lines.append(
        f"  sequence {record.sequence_id or '?'}  filter {record.filter or '?'}{cover}"
        f"  exposure {exposure}  site {record.site} position {record.position}"
    )
    if record.lines is not None:
        dn = f"  DN {pixel_range[0]:g}..{pixel_range[1]:g}" if pixel_range else ""
        mask = f" mask {record.sample_bit_mask}" if record.sample_bit_mask else ""
        lines.append(
            f"  image {record.samples}x{record.lines} {record.sample_type} "
            f"{record.sample_bits}-bit{mask}{dn}"
        )
    if record.camera_model is not None:
        from mitk_ops.camera import from_record

        model = from_record(record.camera_model)
        hc, vc = model.principal_point
        frame = record.camera_model.reference_frame or "?"
        lines.append(
            f"  camera model {record.camera_model.type} in {frame}: C = "
            f"({', '.join(f'{c:.4f}' for c in model.C)}) m, f = {model.focal_length_px:.1f} px, "
            f"principal point ({hc:.1f}, {vc:.1f})"
        )
    if record.idd_joint_angles:
        lines.append(
            "  IDD joints (rad): " + ", ".join(f"{a:.4f}" for a in record.idd_joint_angles)
        )
    for note in record.warnings:
        lines.append(f"  warning: {note}")
    for note in record.conflicts:
        lines.append(f"  CONFLICT: {note}")
    for note in record.data_problems:
        lines.append(f"  DATA PROBLEM: {note}")
    return "\n".join(lines)


def _text_stacks(stacks: list, quarantine: list) -> str:
    out = [f"{len(stacks)} stack(s), {len(quarantine)} quarantined"]
    for stack in stacks:
        where = f"{stack.rover} sol {stack.sol}" if stack.rover else stack.source
        out.append(f"{stack.kind:7s} {stack.stack_id}  ({where}, {len(stack.members)} image(s))")
        for k, member in enumerate(stack.members):
            mark = "*" if k == stack.reference else " "
            extra = ""
            if stack.axis_distance_mm is not None:
                extra = f"  {stack.axis_distance_mm[k]:+.2f} mm along the axis"
            out.append(f"   {mark} {member}{extra}")
    for entry in quarantine:
        out.append(f"quarantined {entry.path}: {entry.reason}")
    return "\n".join(out)


def run(args: argparse.Namespace) -> int:
    """Print the records (and stacks); returns 2 if any product could not be read."""
    from mitk_ops.pds import read_product

    products, plain, failures, ignored = _expand(args.products)
    records = []
    shown: list[Any] = []
    for path in products:
        try:
            pixels, record = read_product(path, labels_only=not args.pixels)
        except BadInputError as exc:
            failures.append((path, exc.problem))
            continue
        if record.data_problems:
            failures.append((path, "; ".join(record.data_problems)))
        pixel_range = None if pixels is None else (float(pixels.min()), float(pixels.max()))
        records.append(record)
        shown.append((record, pixel_range))
    for path, reason in ignored:
        print(f"mitk inspect: ignored {path}: {reason}", file=sys.stderr)
    if not records and not plain and not failures:
        raise BadInputError("no products found in " + ", ".join(map(str, args.products)))

    stacks, quarantine = [], []
    if args.stacks:
        from mitk_ops.stacks import group_plain_images, sort_downlink

        stacks, quarantine = sort_downlink(records)
        plain_stacks, plain_rejected = group_plain_images(plain)
        stacks += plain_stacks
        quarantine += plain_rejected

    if args.json:
        products_json = [_json_record(r, rng) for r, rng in shown]
        if args.stacks:
            payload: Any = {
                "products": products_json,
                "stacks": [s.model_dump(mode="json", exclude={"records"}) for s in stacks],
                "quarantine": [q.model_dump(mode="json") for q in quarantine],
            }
        else:
            payload = products_json
        print(json.dumps(payload, indent=2))
    else:
        if shown:
            print("\n\n".join(_text_record(r, rng) for r, rng in shown))
        if args.stacks:
            print(("\n" if shown else "") + _text_stacks(stacks, quarantine))

    for path, problem in failures:
        print(f"mitk inspect: error: {path}: {problem}", file=sys.stderr)
    return 2 if failures else 0
