"""What lossy compression costs the register -> parallax -> merge path, rate by rate.

The rovers compressed MI frames with ICER, a wavelet codec; JPEG 2000 (OpenJPEG through
OpenCV) is the closest codec at hand: a wavelet transform with embedded, rate-controlled
bit-plane coding that takes the 12-bit data in a 16-bit container. JPEG (8-bit DCT) is the
comparison; 12-bit DN go to 8 bits through a square-root table first, as the MER cameras'
onboard 12-to-8-bit tables did (the step then grows like the shot noise).

Each image of a stack is compressed to a target rate (bits per pixel of the compressed
stream), decompressed, and the whole stack is processed again with
`mitk_ops.process.process_stack`. Against the run on the uncompressed stack, per rate:

- ``registration_diff_px``: for the worst image, the RMS distance over the reference frame
  between where the two homographies send each pixel;
- ``map_epe_diff_px``: mean end-point difference of the correspondence maps (homography +
  parallax), averaged over the non-reference images;
- ``merge_psnr_db``: PSNR of the merged image against the uncompressed run's merge (12-bit
  peak);
- ``high_frequency_loss``: the fraction of the uncompressed merge's finest detail (spatial
  frequencies 0.25-0.5 cycles/pixel) that the compressed merge no longer carries (its
  coherent part: compression noise in that band does not count as detail).

The recommended rate is the lowest one that, with every higher rate, stays within the
tolerances (registration within ``max_registration_diff_px`` and merge PSNR at least
``min_psnr_db``).

References
----------
Kiely, A. and Klimesh, M. (2003), The ICER progressive wavelet image compressor, IPN Progress
Report 42-155.
Bell, J. F. III et al. (2003), Mars Exploration Rover Athena Panoramic Camera (Pancam)
investigation, J. Geophys. Res. 108(E12), 8063 (12-to-8-bit square-root tables).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field

import cv2
import numpy as np

from mitk_ops.errors import BadInputError
from mitk_ops.metrics import homography_error_rms, psnr
from mitk_ops.mi import MI_MAX_DN
from mitk_ops.parallel import map_in_threads

# Bump when the results change for the same inputs (the on-demand study's cache keys on it,
# together with the versions of the steps it runs).
ALGORITHM_VERSION = "compression-1.0"

CODECS = ("jpeg2000", "jpeg")
DEFAULT_RATES = (0.5, 1.0, 2.0, 4.0, 8.0)
DEFAULT_MAX_REGISTRATION_DIFF_PX = 0.05
DEFAULT_MIN_PSNR_DB = 40.0
# A rate missing the PSNR tolerance by less than this, or the registration one by less than
# this fraction of it, is a near miss: the next target may well pass (or the recommended fail).
NEAR_MISS_DB = 0.5
NEAR_MISS_FRACTION = 0.1
# OpenCV hands JPEG 2000 a compression ratio of 1000 / X1000 against the 16-bit container
_J2K_CONTAINER_BITS = 16
_HIGH_BAND_CYCLES_PER_PX = (0.25, 0.5)


@dataclass
class Compressed:
    """One image through a codec.

    Attributes
    ----------
    decoded : (H, W) float32
        The decompressed image in DN.
    bits_per_pixel : float
        Size of the compressed stream over the pixel count.
    lossless : bool
        The decoded image equals the input.
    setting : int
        The codec's parameter that was used (JPEG 2000 X1000, JPEG quality).
    """

    decoded: np.ndarray
    bits_per_pixel: float
    lossless: bool
    setting: int


def as_integer_dn(image: np.ndarray, name: str = "image") -> np.ndarray:
    """The image as uint16 DN; refuses fractional or out-of-range values (codecs need them)."""
    image = np.asarray(image)
    if image.ndim != 2:
        raise BadInputError(f"{name}: a 2-D image is needed, got shape {image.shape}")
    values = np.asarray(image, np.float64)
    if not np.all(np.isfinite(values)) or values.min() < 0 or values.max() > 65535:
        raise BadInputError(f"{name}: DN must be finite and within 0..65535 to compress")
    if not np.array_equal(values, np.rint(values)):
        raise BadInputError(f"{name}: DN are not integers (compress the raw 12-bit frames)")
    return values.astype(np.uint16)


def _encode(image: np.ndarray, suffix: str, params: list[int]) -> np.ndarray:
    ok, stream = cv2.imencode(suffix, image, params)
    if not ok:
        raise RuntimeError(f"OpenCV could not encode {suffix}")
    return stream


def compress_jpeg2000(image: np.ndarray, bits_per_pixel: float) -> Compressed:
    """Compress with JPEG 2000 at (at most) `bits_per_pixel` and decompress.

    OpenCV's ``IMWRITE_JPEG2000_COMPRESSION_X1000`` sets the ratio against the 16-bit
    container, so X1000 = 1000 * bpp / 16 hits the rate to within 0.016 bpp (checked here:
    one step down when the stream comes out above the target). The 5/3 wavelet is reversible:
    where the rate allows the whole stream, the image comes back exactly.

    Parameters
    ----------
    image : (H, W) integer DN (uint16 or integer-valued)
    bits_per_pixel : float > 0

    Returns
    -------
    Compressed

    Examples
    --------
    >>> ramp = np.tile(np.arange(256, dtype=np.uint16) * 16, (64, 1))
    >>> compress_jpeg2000(ramp, 12.0).lossless
    True
    """
    pixels = as_integer_dn(image)
    setting = int(np.clip(np.floor(1000 * bits_per_pixel / _J2K_CONTAINER_BITS), 1, 1000))
    while True:
        stream = _encode(pixels, ".jp2", [cv2.IMWRITE_JPEG2000_COMPRESSION_X1000, setting])
        achieved = stream.size * 8 / pixels.size
        if achieved <= bits_per_pixel or setting == 1:
            break
        setting -= 1
    decoded = cv2.imdecode(stream, cv2.IMREAD_UNCHANGED)
    return Compressed(
        decoded.astype(np.float32), achieved, bool(np.array_equal(decoded, pixels)), setting
    )


def _companding_peak(pixels: np.ndarray) -> int:
    """Full scale of the data: 8, 12 or 16 bits."""
    top = int(pixels.max())
    return 255 if top <= 255 else MI_MAX_DN if top <= MI_MAX_DN else 65535


def compress_jpeg(image: np.ndarray, bits_per_pixel: float) -> Compressed:
    """Compress with 8-bit JPEG at the highest quality within `bits_per_pixel`; decompress.

    12-bit DN go to 8 bits by ``round(255 sqrt(DN / peak))`` and back by its inverse (the
    MER cameras' square-root table): this alone loses about as much as the shot noise. The
    quality is found by bisection (1..100); when even quality 1 is too large, quality 1 is
    used and the rate is above the target (see the returned rate).

    Parameters
    ----------
    image : (H, W) integer DN
    bits_per_pixel : float > 0

    Returns
    -------
    Compressed

    Examples
    --------
    >>> noise = np.random.default_rng(0).integers(0, 4096, (64, 64))
    >>> compress_jpeg(noise, 2.0).bits_per_pixel <= 2.0
    True
    """
    pixels = as_integer_dn(image)
    peak = _companding_peak(pixels)
    eight_bit = np.rint(255.0 * np.sqrt(pixels / peak)).astype(np.uint8)

    def encode(quality: int) -> np.ndarray:
        return _encode(eight_bit, ".jpg", [cv2.IMWRITE_JPEG_QUALITY, quality])

    low, high = 1, 100  # invariant: quality `low` fits, or nothing does
    best = encode(low)
    if best.size * 8 / pixels.size <= bits_per_pixel:
        while low < high:
            middle = (low + high + 1) // 2
            stream = encode(middle)
            if stream.size * 8 / pixels.size <= bits_per_pixel:
                low, best = middle, stream
            else:
                high = middle - 1
    decoded8 = cv2.imdecode(best, cv2.IMREAD_UNCHANGED).astype(np.float32)
    decoded = np.rint(peak * (decoded8 / 255.0) ** 2).astype(np.float32)
    return Compressed(
        decoded, best.size * 8 / pixels.size, bool(np.array_equal(decoded, pixels)), low
    )


COMPRESSORS: dict[str, Callable[[np.ndarray, float], Compressed]] = {
    "jpeg2000": compress_jpeg2000,
    "jpeg": compress_jpeg,
}


def high_frequency_loss(image: np.ndarray, reference: np.ndarray) -> float:
    """Fraction of `reference`'s finest detail (0.25-0.5 cycles/px) missing from `image`.

    The coherent part of `image` in that band, ``Re sum(F_img conj(F_ref)) / sum(|F_ref|^2)``
    (a Hann window against edge leakage), is the detail kept; added noise or blocking in the
    band does not count. 0 = all kept; 1 = none.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> detail = rng.normal(2000, 100, (128, 128)).astype(np.float32)
    >>> round(high_frequency_loss(detail, detail), 6)
    0.0
    >>> blurred = cv2.GaussianBlur(detail, (0, 0), 2.0)
    >>> high_frequency_loss(blurred, detail) > 0.9
    True
    """
    a = np.asarray(image, np.float64)
    b = np.asarray(reference, np.float64)
    valid = np.isfinite(a) & np.isfinite(b)
    fill_a, fill_b = a[valid].mean(), b[valid].mean()
    a = np.where(valid, a, fill_a) - fill_a
    b = np.where(valid, b, fill_b) - fill_b
    window = np.outer(np.hanning(a.shape[0]), np.hanning(a.shape[1]))
    fa, fb = np.fft.rfft2(a * window), np.fft.rfft2(b * window)
    fy = np.fft.fftfreq(a.shape[0])[:, None]
    fx = np.fft.rfftfreq(a.shape[1])[None, :]
    radius = np.hypot(fx, fy)
    band = (radius >= _HIGH_BAND_CYCLES_PER_PX[0]) & (radius <= _HIGH_BAND_CYCLES_PER_PX[1])
    power = float(np.sum(np.abs(fb[band]) ** 2))
    if power == 0:
        return 0.0
    kept = float(np.sum((fa[band] * np.conj(fb[band])).real)) / power
    return float(1.0 - kept)


@dataclass
class RateResult:
    """One codec at one rate (see the module docstring for the measures)."""

    codec: str
    target_bits_per_pixel: float
    bits_per_pixel: float
    lossless: bool
    image_psnr_db: float
    registration_diff_px: float
    map_epe_diff_px: float
    merge_psnr_db: float
    high_frequency_loss: float
    within_tolerances: bool


@dataclass
class CompressionStudy:
    """The study of one stack (`compression_study`).

    Attributes
    ----------
    rates : list of RateResult
        JPEG 2000 (the ICER-like codec), in increasing rate.
    jpeg : list of RateResult
        JPEG at the same targets.
    recommended_bits_per_pixel : float or None
        Lowest JPEG 2000 target rate that, with all higher ones, meets the tolerances; None
        when none does (then no tested rate is safe).
    jpeg_recommended_bits_per_pixel : float or None
    lowest_rate_passes : bool
        The lowest rate tried already meets the tolerances: a lower one may too.
    borderline : bool
        The recommendation's confidence is low: the next lower rate misses the tolerances
        narrowly (`NEAR_MISS_DB`, `NEAR_MISS_FRACTION`), so on another target of the same kind
        it may pass, and the recommended rate may fail where the margin is as small.
    baseline_converged : bool
        Every image of the uncompressed run converged; when False the comparison describes
        an unreliable registration and should not be trusted.
    n_runs : int
        Runs of the path made: one per distinct decoded stack (a rate whose stack decodes
        to pixels already run, e.g. a lossless one, reuses that run).
    """

    rates: list[RateResult]
    jpeg: list[RateResult]
    recommended_bits_per_pixel: float | None
    jpeg_recommended_bits_per_pixel: float | None
    lowest_rate_passes: bool
    borderline: bool
    baseline_converged: bool
    max_registration_diff_px: float
    min_psnr_db: float
    shape: tuple[int, int]
    n_images: int
    timings_s: dict = field(default_factory=dict)
    n_runs: int = 0

    def to_dict(self) -> dict:
        """JSON-ready study (the ``plan.json`` of ``mitk plan compression``)."""
        return asdict(self)


def compare_runs(baseline, result, reference_index: int) -> dict:
    """Registration, map and merge differences of `result` from `baseline` (StackResults).

    Returns
    -------
    dict with ``registration_diff_px``, ``map_epe_diff_px``, ``merge_psnr_db``,
    ``high_frequency_loss`` (see the module docstring).
    """
    shape = baseline.merge.merged.shape
    others = [i for i in range(len(baseline.registrations)) if i != reference_index]
    registration = [
        homography_error_rms(
            result.registrations[i].homography_ref_to_img,
            baseline.registrations[i].homography_ref_to_img,
            shape,
        )
        for i in others
    ]
    epe = []
    for i in others:
        difference = np.linalg.norm(
            result.correspondence_maps[i] - baseline.correspondence_maps[i], axis=-1
        )
        epe.append(float(np.mean(difference[np.isfinite(difference)])))
    merged, base = result.merge.merged, baseline.merge.merged
    valid = np.isfinite(merged) & np.isfinite(base)
    return {
        "registration_diff_px": float(max(registration)),
        "map_epe_diff_px": float(np.mean(epe)),
        "merge_psnr_db": psnr(merged, base, valid),
        "high_frequency_loss": high_frequency_loss(merged, base),
    }


def near_miss(result: RateResult, max_registration_diff_px: float, min_psnr_db: float) -> bool:
    """A rate outside the tolerances by a small margin only."""
    if result.within_tolerances:
        return False
    psnr_close = result.merge_psnr_db >= min_psnr_db - NEAR_MISS_DB
    registration_close = result.registration_diff_px <= max_registration_diff_px * (
        1 + NEAR_MISS_FRACTION
    )
    return bool(psnr_close and registration_close)


def recommend(results: Sequence[RateResult]) -> float | None:
    """Lowest target rate that, with every higher one, is within the tolerances."""
    chosen = None
    for result in sorted(results, key=lambda r: r.target_bits_per_pixel, reverse=True):
        if not result.within_tolerances:
            break
        chosen = result.target_bits_per_pixel
    return chosen


def _content_key(images: Sequence[np.ndarray]) -> str:
    digest = hashlib.sha256()
    for image in images:
        digest.update(repr((image.shape, image.dtype.str)).encode())
        digest.update(np.ascontiguousarray(image).data)
    return digest.hexdigest()


def compression_study(
    images: Sequence[np.ndarray],
    reference_index: int = 0,
    *,
    rates: Sequence[float] = DEFAULT_RATES,
    codecs: Sequence[str] = CODECS,
    max_registration_diff_px: float = DEFAULT_MAX_REGISTRATION_DIFF_PX,
    min_psnr_db: float = DEFAULT_MIN_PSNR_DB,
    parallax: bool = True,
    shadow: bool = True,
    names: Sequence[str] | None = None,
    progress: Callable[[str], None] | None = None,
) -> CompressionStudy:
    """Run the stack uncompressed and at every codec and rate; measure what changes.

    Parameters
    ----------
    images : sequence of (H, W) integer DN arrays
        One stack (raw frames: 12-bit DN in uint16 or integer-valued float).
    reference_index : int
    rates : sequence of float
        Target bits per pixel.
    codecs : sequence of str
        Any of ``"jpeg2000"`` (always studied: the recommendation is about it) and
        ``"jpeg"``.
    max_registration_diff_px, min_psnr_db : float
        Tolerances for the recommendation.
    parallax, shadow : bool
        As in `mitk_ops.process.process_stack`.
    names : sequence of str, optional
        File names for messages.
    progress : callable(str), optional
        Called with a line after each run.

    Returns
    -------
    CompressionStudy

    Examples
    --------
    >>> from mitk_ops.simulate import simulate_stack
    >>> stack = simulate_stack(n_images=3, relief_mm=6.0, binning=4, seed=1)
    >>> study = compression_study(stack.images, rates=[2.0, 8.0], codecs=["jpeg2000"])
    >>> study.rates[-1].registration_diff_px < study.rates[0].registration_diff_px
    True
    """
    import time

    from mitk_ops.process import process_stack

    names = list(names) if names is not None else [f"image {i}" for i in range(len(images))]
    unknown = sorted(set(codecs) - set(CODECS))
    if unknown:
        raise BadInputError(f"unknown codec(s) {unknown}: choose from {list(CODECS)}")
    rates = sorted({float(r) for r in rates})
    if not rates or rates[0] <= 0:
        raise BadInputError(f"rates must be > 0 bits per pixel, got {rates}")
    pixels = [as_integer_dn(im, nm) for im, nm in zip(images, names, strict=True)]
    timings = {"compress": 0.0, "process": 0.0}
    runs: dict[str, object] = {}  # decoded stack's content -> its run

    def run(stack_images):
        # the path is deterministic: a stack decoded to the same pixels as one already run
        # (a lossless rate; JPEG at its top quality for two targets) gives the same result
        stack_images = [np.asarray(im, np.float32) for im in stack_images]
        key = _content_key(stack_images)
        if key not in runs:
            start = time.perf_counter()
            runs[key] = process_stack(
                stack_images, reference_index, parallax=parallax, shadow=shadow, names=names
            )
            timings["process"] += time.perf_counter() - start
        return runs[key]

    baseline = run(pixels)
    if progress is not None:
        progress("uncompressed run done")
    studied: dict[str, list[RateResult]] = {"jpeg2000": [], "jpeg": []}
    for codec in ["jpeg2000"] + [c for c in codecs if c != "jpeg2000"]:
        for rate in rates:
            start = time.perf_counter()
            compressed = map_in_threads(
                lambda i, rate=rate, codec=codec: COMPRESSORS[codec](pixels[i], rate),
                list(range(len(pixels))),
            )
            timings["compress"] += time.perf_counter() - start
            ordered = [compressed[i] for i in range(len(pixels))]
            result = run([c.decoded for c in ordered])
            measures = compare_runs(baseline, result, reference_index)
            image_psnr = float(
                np.mean([psnr(c.decoded, p) for c, p in zip(ordered, pixels, strict=True)])
            )
            within = (
                measures["registration_diff_px"] <= max_registration_diff_px
                and measures["merge_psnr_db"] >= min_psnr_db
            )
            studied[codec].append(
                RateResult(
                    codec=codec,
                    target_bits_per_pixel=rate,
                    bits_per_pixel=float(np.mean([c.bits_per_pixel for c in ordered])),
                    lossless=all(c.lossless for c in ordered),
                    image_psnr_db=image_psnr,
                    within_tolerances=bool(within),
                    **measures,
                )
            )
            if progress is not None:
                r = studied[codec][-1]
                progress(
                    f"{codec} {rate:g} bpp: registration {r.registration_diff_px:.4f} px, "
                    f"merge {r.merge_psnr_db:.1f} dB"
                )
    j2k = studied["jpeg2000"]
    recommended = recommend(j2k)
    below = [r for r in j2k if recommended is not None and r.target_bits_per_pixel < recommended]
    borderline = bool(below) and near_miss(below[-1], max_registration_diff_px, min_psnr_db)
    return CompressionStudy(
        rates=j2k,
        jpeg=studied["jpeg"],
        recommended_bits_per_pixel=recommended,
        jpeg_recommended_bits_per_pixel=recommend(studied["jpeg"]) if studied["jpeg"] else None,
        lowest_rate_passes=recommended is not None and recommended == rates[0],
        borderline=borderline,
        baseline_converged=all(r.converged for r in baseline.registrations),
        max_registration_diff_px=max_registration_diff_px,
        min_psnr_db=min_psnr_db,
        shape=tuple(pixels[0].shape),
        n_images=len(pixels),
        timings_s=timings,
        n_runs=len(runs),
    )


def study_chart(study: CompressionStudy) -> np.ndarray:
    """RGB uint8 chart: registration difference and merge PSNR against the rate, both codecs
    (the PNG of ``mitk plan compression``)."""
    from mitk_ops.chart import Series, line_chart

    def curves(attribute):
        out = []
        for name, results in (("JPEG 2000", study.rates), ("JPEG", study.jpeg)):
            if results:
                out.append(
                    Series(
                        [r.target_bits_per_pixel for r in results],
                        [getattr(r, attribute) for r in results],
                        name,
                        dashed=name == "JPEG",
                    )
                )
        return out

    registration_curves = curves("registration_diff_px")
    highest = max(max(s.y) for s in registration_curves)
    registration = line_chart(
        registration_curves,
        title="Registration difference vs uncompressed",
        x_label="bits per pixel",
        y_label="px (worst image)",
        x_log=True,
        y_range=(0.0, 1.1 * max(highest, study.max_registration_diff_px)),
        guides=[(study.max_registration_diff_px, f"{study.max_registration_diff_px:g} px")],
        size=(420, 560),
    )
    psnr_curves = curves("merge_psnr_db")
    top = max(max(s.y) for s in psnr_curves)
    merge = line_chart(
        psnr_curves,
        title="Merged image PSNR vs uncompressed merge",
        x_label="bits per pixel",
        y_label="dB",
        x_log=True,
        y_range=(min(20.0, min(min(s.y) for s in psnr_curves)), min(top, 100.0) + 2),
        guides=[(study.min_psnr_db, f"{study.min_psnr_db:g} dB")],
        size=(420, 560),
    )
    return np.hstack([registration, merge])
