"""``mitk plan stack`` and ``mitk plan compression``: the planning aid.

- ``mitk plan stack (--relief-mm R | --depth-mm PATH | --xyz PATH) [--out DIR]``: how many
  images and what step keep the target in focus with a stated probability, and the downlink
  volume; ``DIR/plan.json`` and ``DIR/plan_coverage.png``.
- ``mitk plan compression IMG... [--rates 0.5,1,2,4,8] [--out DIR]``: what JPEG 2000 (the
  rovers' ICER's kind of wavelet codec) and JPEG at each rate do to registration, the
  correspondence maps and the merge; ``DIR/plan.json`` and ``DIR/plan_compression.png``.

- ``mitk plan sol --store STORE --rover R --sol N``: the compression study of every stack of
  a sol of the product store (the `flows.plan` Prefect flow), for the MI Browser's plan page.

They print a table on stdout. Heavy modules are imported inside the commands.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from mitk_ops.errors import BadInputError
from store.layout import ROVERS


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "plan",
        description="Planning aid for MI stacks: `plan stack` advises the number of images and "
        "the step; `plan compression` measures what lossy compression does to the merge.",
    )
    plan_commands = parser.add_subparsers(dest="plan_command", metavar="WHAT")
    plan_commands.required = True
    _register_stack(plan_commands)
    _register_compression(plan_commands)
    _register_sol(plan_commands)


def _register_stack(plan_commands: argparse._SubParsersAction) -> None:
    parser = plan_commands.add_parser(
        "stack",
        description="From the target's relief, the MI's optics (f/15, 69.8 mm best focus, "
        "in focus = blur circle of at most --blur-px pixels) and the arm's error along the "
        "normal, the smallest stack (and its step) that keeps --coverage of the target in "
        "focus in at least one image with probability --probability (Monte Carlo over the "
        "arm's errors), and its downlink volume.",
    )
    relief = parser.add_mutually_exclusive_group(required=True)
    relief.add_argument("--relief-mm", type=float, metavar="R", help="peak-to-valley relief")
    relief.add_argument(
        "--depth-mm",
        type=Path,
        metavar="PATH",
        help="depth-from-focus map of an earlier stack (float TIFF, mm; `mitk merge --depth-mm`)",
    )
    relief.add_argument(
        "--xyz",
        type=Path,
        metavar="PATH",
        help="xyz product (float TIFF (H, W, 3), metres) of a stereo pair or range data",
    )
    parser.add_argument("--out", type=Path, metavar="DIR", help="write DIR/plan.json and a plot")
    parser.add_argument("--probability", type=float, default=0.95)
    parser.add_argument(
        "--coverage",
        type=float,
        default=None,
        help="fraction of the target's points that must be in focus (default 1 = every point)",
    )
    parser.add_argument(
        "--blur-px",
        type=float,
        default=None,
        help="largest defocus blur circle (MI pixels) counted as in focus (default 1)",
    )
    parser.add_argument(
        "--placement-error-mm",
        type=float,
        default=None,
        help="RMS error along the normal of the stack's placement, shared by its images "
        "(default 1)",
    )
    parser.add_argument(
        "--step-error-mm",
        type=float,
        default=None,
        help="RMS error along the normal of each image's own position (default 0.2)",
    )
    parser.add_argument(
        "--bits-per-pixel",
        type=float,
        default=None,
        help="compressed rate for the downlink volume (default 12 = uncompressed)",
    )
    parser.add_argument("--max-images", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0, help="seed of the Monte Carlo draws")
    parser.set_defaults(func=run_stack)


def _read_depth_map(path: Path):
    from mitk_ops.imageio import read_image

    return read_image(path)


def _read_xyz(path: Path):
    import numpy as np
    import tifffile

    if not path.is_file():
        raise BadInputError("no such file", path)
    try:
        xyz = tifffile.imread(path)
    except Exception as exc:  # tifffile raises many kinds for a file that is not a TIFF
        raise BadInputError(f"not a readable TIFF ({exc})", path) from exc
    if xyz.ndim != 3 or xyz.shape[2] != 3:
        raise BadInputError(f"an xyz product is (H, W, 3), got shape {xyz.shape}", path)
    return np.asarray(xyz, np.float64)


def _target(args: argparse.Namespace):
    """The TargetRelief and a provenance record of where it came from."""
    from mitk_ops.files import sha256_file
    from mitk_ops.planning import TargetRelief, relief_from_depth_map, relief_from_xyz

    if args.relief_mm is not None:
        return TargetRelief.uniform(args.relief_mm), {"relief_mm": args.relief_mm}
    path = args.depth_mm if args.depth_mm is not None else args.xyz
    try:
        if args.depth_mm is not None:
            relief = relief_from_depth_map(_read_depth_map(path))
        else:
            relief = relief_from_xyz(_read_xyz(path))
    except BadInputError as exc:
        if exc.path is None:  # name the file
            raise BadInputError(exc.problem, path) from exc
        raise
    return relief, {"path": str(path), "sha256": sha256_file(path)}


def _stack_options(args: argparse.Namespace) -> dict:
    from mitk_ops import planning
    from mitk_ops.mi import MI_BITS_PER_PIXEL

    return {
        "probability": args.probability,
        "coverage": planning.DEFAULT_COVERAGE if args.coverage is None else args.coverage,
        "blur_diameter_px": planning.DEFAULT_BLUR_DIAMETER_PX
        if args.blur_px is None
        else args.blur_px,
        "placement_error_mm": planning.DEFAULT_PLACEMENT_ERROR_MM
        if args.placement_error_mm is None
        else args.placement_error_mm,
        "step_error_mm": planning.DEFAULT_STEP_ERROR_MM
        if args.step_error_mm is None
        else args.step_error_mm,
        "bits_per_pixel": MI_BITS_PER_PIXEL
        if args.bits_per_pixel is None
        else args.bits_per_pixel,
        "max_images": args.max_images,
        "seed": args.seed,
    }


def stack_table(plan) -> str:
    """The text `mitk plan stack` prints."""
    near, far = plan.in_focus_slab_mm
    lines = [
        f"target relief {plan.relief_mm:.2f} mm (from {plan.relief_source}); in focus = blur "
        f"circle <= {plan.blur_diameter_px:g} px = {near:.2f} mm nearer to {far:.2f} mm "
        "farther than best focus",
        f"arm error along the normal: {plan.placement_error_mm:g} mm RMS placement, "
        f"{plan.step_error_mm:g} mm RMS each image; goal: {plan.coverage:.0%} of the target "
        f"in focus with probability {plan.target_probability:g}",
        "",
        f"{'images':>7} {'step_mm':>8} {'P(goal)':>8} {'mean in focus':>14}",
    ]
    for option in plan.options:
        mark = "*" if option.n_images == plan.n_images else " "
        lines.append(
            f"{mark}{option.n_images:>6} {option.step_mm:>8.2f} "
            f"{option.in_focus_probability:>8.3f} {option.mean_in_focus_fraction:>14.4f}"
        )
    verdict = "" if plan.meets_target else "  NOT MET: more images than --max-images needed"
    lines += [
        "",
        f"advice: {plan.n_images} images {plan.step_mm:.2f} mm apart, the first (reference, "
        f"farthest) focused {abs(plan.first_focus_depth_mm):.2f} mm "
        f"{'below' if plan.first_focus_depth_mm >= 0 else 'above'} the highest point; "
        f"P = {plan.in_focus_probability:.3f} +- {plan.probability_standard_error:.3f} "
        f"({plan.trials} independent trials){verdict}",
        f"downlink: {plan.n_images} x 1024^2 px at {plan.bits_per_pixel:g} bits/px = "
        f"{plan.downlink_mbit:.1f} Mbit (uncompressed 12-bit: "
        f"{plan.downlink_uncompressed_mbit:.1f} Mbit)",
        f"field: about {plan.frame_in_focus_fraction:.0%} of the reference frame can be in "
        "focus (the near images see only its centre); the goal is over the common field",
    ]
    return "\n".join(lines)


def run_stack(args: argparse.Namespace) -> int:
    from mitk_ops import __version__
    from mitk_ops.planning import coverage_chart, plan_stack

    relief, source = _target(args)
    options = _stack_options(args)
    plan = plan_stack(relief, **options)
    print(stack_table(plan))
    if not plan.meets_target:
        print(
            f"mitk plan stack: warning: probability {plan.target_probability:g} not reached "
            f"with {args.max_images} images",
            file=sys.stderr,
        )
    if args.out is not None:
        document = plan.to_dict() | {
            "input": source,
            "parameters": options,
            "mitk_version": __version__,
        }
        _write_outputs(args.out, document, {"plan_coverage.png": coverage_chart(plan)})
    return 0


def _write_outputs(folder: Path, document: dict, charts: dict) -> None:
    """plan.json and the charts, each written atomically (everything computed beforehand)."""
    import cv2

    from mitk_ops.files import atomic_write_bytes
    from mitk_ops.imageio import write_png

    if folder.exists() and not folder.is_dir():
        raise BadInputError("--out must be a folder", folder)
    folder.mkdir(parents=True, exist_ok=True)
    for name, chart in charts.items():
        write_png(folder / name, cv2.cvtColor(chart, cv2.COLOR_RGB2BGR))
    atomic_write_bytes(folder / "plan.json", json.dumps(document, indent=2).encode())


def _rates(text: str) -> list[float]:
    try:
        rates = [float(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a list of numbers: {text!r}") from None
    if not rates or min(rates) <= 0:
        raise argparse.ArgumentTypeError(f"rates must be > 0 bits per pixel: {text!r}")
    return rates


def _register_compression(plan_commands: argparse._SubParsersAction) -> None:
    from flows.commands._common import add_stack_inputs

    parser = plan_commands.add_parser(
        "compression",
        description="Compress every image with JPEG 2000 (a wavelet codec like the rovers' "
        "ICER) and JPEG at each rate, run register -> parallax -> merge on the decompressed "
        "stack and compare with the uncompressed run: registration difference (px), map "
        "end-point difference (px), merge PSNR (dB), loss of the finest detail; recommend "
        "the lowest rate within the tolerances.",
    )
    add_stack_inputs(parser)
    parser.add_argument(
        "--rates",
        type=_rates,
        default=None,
        metavar="R1,R2,...",
        help="target bits per pixel (default 0.5,1,2,4,8)",
    )
    parser.add_argument(
        "--codecs",
        default="jpeg2000,jpeg",
        help="codecs to study, comma-separated: jpeg2000 (always), jpeg",
    )
    parser.add_argument("--max-registration-diff-px", type=float, default=None)
    parser.add_argument("--min-psnr-db", type=float, default=None)
    parser.add_argument("--no-parallax", action="store_true", help="homography-only path")
    parser.add_argument("--no-shadow", action="store_true", help="no cast-shadow handling")
    parser.add_argument("--out", type=Path, metavar="DIR", help="write DIR/plan.json and a plot")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    parser.set_defaults(func=run_compression)


def compression_table(study) -> str:
    """The text `mitk plan compression` prints."""
    header = (
        f"{'codec':<9} {'target':>6} {'bpp':>6} {'reg_diff_px':>11} {'map_epe_px':>10} "
        f"{'merge_dB':>8} {'hf_loss':>7} {'image_dB':>8}  ok"
    )
    lines = [header]
    for r in study.rates + study.jpeg:
        lines.append(
            f"{r.codec:<9} {r.target_bits_per_pixel:>6g} {r.bits_per_pixel:>6.3f} "
            f"{r.registration_diff_px:>11.4f} {r.map_epe_diff_px:>10.4f} "
            f"{r.merge_psnr_db:>8.1f} {r.high_frequency_loss:>7.3f} {r.image_psnr_db:>8.1f}  "
            f"{'yes' if r.within_tolerances else 'no'}{' (lossless)' if r.lossless else ''}"
        )
    tolerances = (
        f"registration <= {study.max_registration_diff_px:g} px, merge >= "
        f"{study.min_psnr_db:g} dB against the uncompressed run"
    )
    if study.recommended_bits_per_pixel is None:
        lines.append(
            f"recommended: none of the rates tried is within the tolerances ({tolerances})"
        )
    else:
        lower = " (the lowest rate tried: a lower one may do)" if study.lowest_rate_passes else ""
        lines.append(
            f"recommended: JPEG 2000 at {study.recommended_bits_per_pixel:g} bits/pixel"
            f"{lower} ({tolerances}); "
            f"downlink {study.recommended_bits_per_pixel * 1.048576:.2f} Mbit per 1024^2 frame "
            "instead of 12.58"
        )
    if study.jpeg:
        jpeg = study.jpeg_recommended_bits_per_pixel
        lines.append(f"JPEG would need: {'none of the rates' if jpeg is None else f'{jpeg:g} bpp'}")
    if study.borderline:
        below = max(
            r.target_bits_per_pixel
            for r in study.rates
            if r.target_bits_per_pixel < study.recommended_bits_per_pixel
        )
        lines.append(
            f"borderline: {below:g} bpp misses the tolerances only narrowly; on other "
            "targets the recommendation may move by one rate"
        )
    if not study.baseline_converged:
        lines.append("warning: the uncompressed run did not converge for every image")
    return "\n".join(lines)


def run_compression(args: argparse.Namespace) -> int:
    from flows.commands._common import StageProgress
    from mitk_ops import __version__
    from mitk_ops import compression as codec_study
    from mitk_ops.files import sha256_file
    from mitk_ops.stackio import load_stack

    progress = StageProgress("plan compression", enabled=not args.quiet)
    codecs = [c.strip() for c in args.codecs.split(",") if c.strip()]
    stack = load_stack(args.images, args.reference)
    progress("read", len(stack.images), len(stack.images))
    options = {
        "rates": args.rates or list(codec_study.DEFAULT_RATES),
        "codecs": codecs,
        "max_registration_diff_px": codec_study.DEFAULT_MAX_REGISTRATION_DIFF_PX
        if args.max_registration_diff_px is None
        else args.max_registration_diff_px,
        "min_psnr_db": codec_study.DEFAULT_MIN_PSNR_DB
        if args.min_psnr_db is None
        else args.min_psnr_db,
        "parallax": not args.no_parallax,
        "shadow": not args.no_shadow,
    }
    study = codec_study.compression_study(
        stack.images,
        stack.reference_index,
        names=stack.names,
        progress=lambda line: progress(line),
        **options,
    )
    print(compression_table(study))
    if args.out is not None:
        document = study.to_dict() | {
            "reference": stack.reference_index,
            "inputs": [{"path": str(p), "sha256": sha256_file(p)} for p in stack.paths],
            "parameters": options,
            "mitk_version": __version__,
        }
        _write_outputs(args.out, document, {"plan_compression.png": codec_study.study_chart(study)})
    return 0


def _register_sol(plan_commands: argparse._SubParsersAction) -> None:
    parser = plan_commands.add_parser(
        "sol",
        description="Run the compression-study flow: `plan compression` on each stack of the "
        "sol from its raw/ copies, written to the stack's plan/ folder for the MI Browser's "
        "plan page. A study made under the same inputs, parameters and algorithm versions "
        "is kept unless --force.",
    )
    parser.add_argument("--store", required=True, type=Path, help="the product store folder")
    parser.add_argument("--catalog", metavar="URL", help="SQLAlchemy URL of the catalog")
    parser.add_argument("--rover", required=True, choices=ROVERS)
    parser.add_argument("--sol", required=True, type=int)
    parser.add_argument("--stack", action="append", metavar="ID", help="only these stacks")
    parser.add_argument("--rates", type=_rates, default=None, metavar="R1,R2,...")
    parser.add_argument("--codecs", default="jpeg2000,jpeg")
    parser.add_argument("--force", action="store_true", help="redo studies already made")
    parser.set_defaults(func=run_sol)


def run_sol(args: argparse.Namespace) -> int:
    from flows.plan import compression_study_flow
    from flows.runners import settle_embedded_run, start_embedded_server
    from store.catalog import Catalog

    # an unknown store is bad input: say so before a flow run is made
    with Catalog(args.catalog or args.store, create=False):
        pass
    start_embedded_server()
    state = compression_study_flow(
        store=str(args.store),
        rover=args.rover,
        sol=args.sol,
        stack_ids=args.stack,
        rates=args.rates,
        codecs=[c.strip() for c in args.codecs.split(",") if c.strip()],
        force=args.force,
        catalog_url=args.catalog,
        return_state=True,
    )
    settle_embedded_run(state)
    result = state.result(raise_on_failure=False)
    if isinstance(result, BadInputError):
        raise result
    if not isinstance(result, dict):
        print(f"mitk plan sol: the flow run ended {state.type.value}: {result}", file=sys.stderr)
        return 1
    for stack_id, outcome in result.items():
        if "error" in outcome:
            print(f"{stack_id}: failed: {outcome['error']}")
        else:
            kept = " (kept: same inputs and versions)" if outcome["reused"] else ""
            print(
                f"{stack_id}: recommended {outcome['recommended_bits_per_pixel']} bpp; "
                f"{outcome['study']}{kept}"
            )
    return 1 if any("error" in o for o in result.values()) else 0
