"""What a user waits for: ``mitk merge`` of 5 x 1024x1024 stacks in a fresh process, against
Hugin's ``align_image_stack`` + ``enfuse`` on the same stacks in the same run.

    .venv/bin/python bench/bench_cli.py [--repeats 5] [--seed 21] [--compare CHECKOUT]

Simulates a rough rock and a flat target (5 x 1024x1024, 12-bit, written as TIFF to a
temporary folder), then, per stack and repeat, runs ``mitk merge IMG... --out M.tif`` as a new
process (``python -m flows.cli``, this checkout; shadow check and parallax on, as a user runs
it) and the peer: ``align_image_stack -m -a`` (Hugin's focus-stack alignment: homographies
and magnification) then ``enfuse`` with contrast weighting only and a hard mask (its focus
stack recipe). The two alternate so that they share the machine's load. Prints per stack the
median and min wall time, the median CPU time (user + system: less sensitive than wall time
to other work on a shared machine), the ratios of the medians, the peak RSS of every process
(GNU time) and the PSNR of both products against the true sharp image (enfuse does not match
the images' exposures, mitk does); and the wall time of ``mitk merge --help``. Targets
(2 cores): median <= 1.5 s, <= 0.6x the peer, peak RSS <= 600 MB, ``--help`` <= 0.3 s. The
peer is skipped with a message when its tools are not installed (Debian packages hugin-tools
and enfuse; not needed by mitk or its tests).
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import tifffile

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mitk_ops.metrics import psnr  # noqa: E402
from mitk_ops.simulate import simulate_stack  # noqa: E402

PEER_TOOLS = ("align_image_stack", "enfuse")
# the project's packages (pyproject.toml)
PACKAGES = ("mitk_ops", "schemas", "store", "tasks", "flows", "deployments", "browser")
GNU_TIME = "/usr/bin/time" if Path("/usr/bin/time").exists() else None


def timed_process(argv: list[str], cwd: Path) -> tuple[float, float, float]:
    """Run `argv` to completion; its wall time (s), CPU time (user + system, s) and peak RSS
    (MB).

    CPU and RSS come from GNU time (``/usr/bin/time``) when present: a child forked straight
    from this process would inherit this process's resident memory (the simulated stacks) in
    its peak RSS. Otherwise from ``wait4``.
    """
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "time.txt"
        errors_path = Path(tmp) / "stderr.txt"
        wrapped = [GNU_TIME, "-f", "%U %S %M", "-o", str(report), *argv] if GNU_TIME else argv
        with errors_path.open("wb") as errors:
            start = time.perf_counter()
            process = subprocess.Popen(wrapped, cwd=cwd, stdout=subprocess.DEVNULL, stderr=errors)
            _, status, usage = os.wait4(process.pid, 0)
            wall = time.perf_counter() - start
        code = os.waitstatus_to_exitcode(status)
        if code != 0:
            message = errors_path.read_text(errors="replace")[-2000:]
            raise RuntimeError(f"{' '.join(argv[:4])}... exit {code}: {message}")
        if GNU_TIME:
            user, system, rss_kb = report.read_text().split()[-3:]
            return wall, float(user) + float(system), float(rss_kb) / 1024
    return wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024


def compile_checkout(root: Path) -> None:
    """Byte-compile a checkout's packages (as an install does: ``make install`` runs the same),
    so that no timed run pays for compiling them where ``PYTHONDONTWRITEBYTECODE`` is set."""
    packages = [str(root / name) for name in PACKAGES if (root / name).is_dir()]
    subprocess.run([sys.executable, "-m", "compileall", "-q", *packages], check=True,
                   stdout=subprocess.DEVNULL)


def run_mitk(images: list[Path], out: Path, root: Path = ROOT) -> tuple[float, float, float]:
    """``mitk merge`` of the checkout at `root` (``python -m flows.cli`` run from there)."""
    argv = [sys.executable, "-m", "flows.cli", "merge", *map(str, images), "--out", str(out)]
    return timed_process([*argv, "--quiet"], root)


def run_peer(images: list[Path], work: Path, out: Path) -> tuple[float, float, float]:
    """``align_image_stack`` + ``enfuse``: total wall and CPU time and the larger peak RSS."""
    for old in work.glob("aligned_*.tif"):
        old.unlink()
    align = ["align_image_stack", "-m", "-a", str(work / "aligned_"), *map(str, images)]
    wall_a, cpu_a, rss_a = timed_process(align, work)
    aligned = sorted(work.glob("aligned_*.tif"))
    fuse = [
        "enfuse",
        "--exposure-weight=0",
        "--saturation-weight=0",
        "--contrast-weight=1",
        "--hard-mask",
        f"--output={out}",
        *map(str, aligned),
    ]
    wall_f, cpu_f, rss_f = timed_process(fuse, work)
    return wall_a + wall_f, cpu_a + cpu_f, max(rss_a, rss_f)


def write_stack(folder: Path, relief_mm: float, seed: int):
    """Simulate a 5-image full-frame stack into `folder`; returns (paths, stack)."""
    folder.mkdir()
    stack = simulate_stack(n_images=5, relief_mm=relief_mm, seed=seed)
    paths = [folder / f"image_{i}.tif" for i in range(len(stack.images))]
    for path, image in zip(paths, stack.images, strict=True):
        tifffile.imwrite(path, image)
    return paths, stack


def product_psnr(path: Path, stack) -> float:
    """PSNR (dB) of a merged product against the true sharp image, inside the common view."""
    image = tifffile.imread(path).astype(np.float32)
    if image.ndim == 3:  # enfuse may add an alpha channel
        image = image[..., 0]
    seen = np.all([np.isfinite(m[..., 0]) for m in stack.correspondence_maps], axis=0)
    seen[:16], seen[-16:], seen[:, :16], seen[:, -16:] = False, False, False, False
    return psnr(image, stack.sharp_reference, seen)


def describe(label: str, runs: list[tuple[float, float, float]], psnr_db: float) -> str:
    """One line: median (min) wall time, median CPU time, peak RSS and product PSNR."""
    wall = [r[0] for r in runs]
    return (
        f"  {label:27s} wall median {statistics.median(wall):5.2f} s (min {min(wall):.2f}), "
        f"CPU median {statistics.median(r[1] for r in runs):5.2f} s, peak RSS "
        f"{max(r[2] for r in runs):4.0f} MB, PSNR {psnr_db:.2f} dB"
    )


def help_time(repeats: int) -> float:
    """Median wall time (s) of ``mitk merge --help`` in a fresh process."""
    argv = [sys.executable, "-m", "flows.cli", "merge", "--help"]
    return statistics.median(timed_process(argv, ROOT)[0] for _ in range(repeats))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=21)
    parser.add_argument(
        "--compare",
        type=Path,
        metavar="CHECKOUT",
        help="also time the mitk merge of another checkout (e.g. an older commit's export), "
        "interleaved with this one's",
    )
    args = parser.parse_args()
    missing = [tool for tool in PEER_TOOLS if shutil.which(tool) is None]
    if missing:
        print(
            f"peer skipped: {', '.join(missing)} not found (Debian: apt-get install hugin-tools "
            "enfuse)"
        )
    for root in (ROOT, *([args.compare] if args.compare is not None else [])):
        compile_checkout(root)
    print(f"mitk merge --help: median {help_time(args.repeats):.2f} s (target <= 0.3 s)")
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for label, relief in (("rough", 10.0), ("flat", 0.0)):
            paths, stack = write_stack(work / label, relief, args.seed)
            ours, peer, other = [], [], []
            for _ in range(args.repeats):
                ours.append(run_mitk(paths, work / f"{label}_mitk.tif"))
                if not missing:
                    peer.append(run_peer(paths, work, work / f"{label}_peer.tif"))
                if args.compare is not None:
                    other.append(run_mitk(paths, work / f"{label}_other.tif", args.compare))
            line = f"{label:5s} 5 x 1024x1024, {args.repeats} fresh runs each\n" + describe(
                "mitk merge", ours, product_psnr(work / f"{label}_mitk.tif", stack)
            )
            if other:
                line += "\n" + describe(
                    f"mitk merge of {args.compare.name}",
                    other,
                    product_psnr(work / f"{label}_other.tif", stack),
                )
            if peer:
                line += "\n" + describe(
                    "align_image_stack + enfuse",
                    peer,
                    product_psnr(work / f"{label}_peer.tif", stack),
                )
                wall_ratio = statistics.median(r[0] for r in ours) / statistics.median(
                    r[0] for r in peer
                )
                cpu_ratio = statistics.median(r[1] for r in ours) / statistics.median(
                    r[1] for r in peer
                )
                line += (
                    f"\n  ratio mitk / peer (medians): wall {wall_ratio:.2f}x, CPU {cpu_ratio:.2f}x"
                )
            print(line, flush=True)
    print("targets: median <= 1.5 s, <= 0.6x the peer, peak RSS <= 600 MB")


if __name__ == "__main__":
    main()
