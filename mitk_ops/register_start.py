"""Starting points for registration: several hypotheses, never one.

The LM of `mitk_ops.register` converges from within a few pixels of the answer. Where to start
is the hard part on the textures a single phase-correlation peak gets wrong: a periodic pattern
(bricks, laminae, a weave) has many near-equal peaks a period apart, and a scene whose quadrants
differ has none that dominates. This module proposes several candidate homographies
(reference -> image) for the LM to refine and the robust cost to choose between:

- the strongest distinct peaks of phase correlation over a grid of scales and rotations, on
  locally contrast-normalised coarse images (blind to exposure and to cast shadows);
- a feature-based estimate: SIFT keypoints matched with Lowe's ratio test and a homography
  fitted by MAGSAC++ (OpenCV's USAC), which sees the non-periodic detail the coarse levels lose.

References
----------
.. [1] Kuglin, C. D. and Hines, D. C., "The phase correlation image alignment method",
       Proc. IEEE Conf. Cybernetics and Society, 1975.
.. [2] Lowe, D. G., "Distinctive image features from scale-invariant keypoints", IJCV 60, 2004.
.. [3] Barath, D. et al., "MAGSAC++, a fast, reliable and accurate robust estimator", CVPR 2020.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import cv2
import numpy as np


@dataclass(frozen=True)
class StartHypothesis:
    """One candidate start for the LM.

    Attributes
    ----------
    homography_ref_to_img : (3, 3) float64
        In the pixel coordinates of the images it was found on.
    source : str
        "phase" (phase-correlation peak), "features", "given" or "neighbour".
    score : float
        The proposer's own evidence (peak response, or inlier count): for ordering only.
    """

    homography_ref_to_img: np.ndarray
    source: str
    score: float


def local_contrast_normalise(image: np.ndarray, sigma_px: float = 4.0) -> np.ndarray:
    """``(I - local mean) / local std`` with Gaussian windows: invariant to local gain/offset.

    Parameters
    ----------
    image : (H, W) array
    sigma_px : float
        Window standard deviation (px).

    Returns
    -------
    normalised : (H, W) float32
    """
    image = np.asarray(image, np.float32)
    mean = cv2.GaussianBlur(image, (0, 0), sigma_px)
    centred = image - mean
    std = np.sqrt(cv2.GaussianBlur(centred * centred, (0, 0), sigma_px))
    return centred / (std + 1e-3 * float(std.mean()) + 1e-6)


def similarity_about_centre(scale: float, angle_rad: float, shape: tuple[int, int]) -> np.ndarray:
    """The similarity scaling by `scale` and rotating by `angle_rad` about the frame centre."""
    rows, cols = shape
    c, s = scale * np.cos(angle_rad), scale * np.sin(angle_rad)
    cx, cy = (cols - 1) / 2, (rows - 1) / 2
    return np.array([[c, -s, cx - c * cx + s * cy], [s, c, cy - s * cx - c * cy], [0, 0, 1.0]])


def _correlation_peaks(surface: np.ndarray, n_peaks: int) -> list[tuple[float, float, float]]:
    """The `n_peaks` highest local maxima of a (circular) correlation surface.

    Returns (response, dx, dy) with subpixel positions from a 3x3 weighted centroid, shifts in
    -N/2..N/2.
    """
    rows, cols = surface.shape
    wrapped = np.pad(surface, 1, mode="wrap")
    dilated = cv2.dilate(wrapped, np.ones((3, 3), np.uint8))[1:-1, 1:-1]
    ys, xs = np.nonzero(surface >= dilated)
    order = np.argsort(surface[ys, xs])[::-1][:n_peaks]
    peaks = []
    for y, x in zip(ys[order], xs[order], strict=True):
        patch_y = (np.arange(y - 1, y + 2) % rows)[:, None]
        patch_x = (np.arange(x - 1, x + 2) % cols)[None, :]
        patch = np.clip(surface[patch_y, patch_x], 0, None)
        total = float(patch.sum()) + 1e-12
        fy = float((patch.sum(axis=1) * np.array([-1, 0, 1])).sum()) / total
        fx = float((patch.sum(axis=0) * np.array([-1, 0, 1])).sum()) / total
        dx = (x + fx + cols / 2) % cols - cols / 2
        dy = (y + fy + rows / 2) % rows - rows / 2
        peaks.append((float(surface[y, x]), dx, dy))
    return peaks


def phase_correlation_starts(
    reference: np.ndarray,
    image: np.ndarray,
    *,
    n_hypotheses: int = 4,
    peaks_per_pose: int = 3,
    scales: np.ndarray | None = None,
    angles_deg: np.ndarray | None = None,
    min_separation_px: float = 3.0,
) -> list[StartHypothesis]:
    """The strongest distinct phase-correlation peaks over a grid of scales and rotations.

    For every candidate similarity ``S`` (scale x rotation about the centre) the image is
    resampled as ``image(S x)`` and phase-correlated with the reference; the peaks of every
    pose compete together and the best `n_hypotheses` that differ by more than
    `min_separation_px` at the frame centre are returned, best first (neighbouring poses of
    one peak are one hypothesis; the LM refines scale and rotation).

    Parameters
    ----------
    reference, image : (H, W) float32
        Small (coarse pyramid level) images of equal shape, in DN.
    n_hypotheses : int
        How many distinct starts to return.
    peaks_per_pose : int
        Peaks kept per scale/rotation (a periodic texture has several near-equal ones).
    scales, angles_deg : 1-D arrays, optional
        Candidate scale factors and rotations of ``H`` (ref -> img); by default 0.75-1.33
        and -5..5 degrees.
    min_separation_px : float
        Hypotheses that send the frame centre closer than this (pixels of these images) are
        one.

    Returns
    -------
    list of StartHypothesis
        Homographies in these images' pixel coordinates, strongest first.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> ref = cv2.GaussianBlur(rng.normal(1000, 200, (64, 64)).astype(np.float32), (0, 0), 1)
    >>> img = np.roll(ref, (3, 5), axis=(0, 1))    # image(x + 5, y + 3) = ref(x, y)
    >>> best = phase_correlation_starts(ref, img, n_hypotheses=1)[0].homography_ref_to_img
    >>> np.round(best[:2, 2]).tolist()
    [5.0, 3.0]
    """
    if scales is None:
        scales = np.exp(np.linspace(np.log(0.75), np.log(1.33), 29))
    if angles_deg is None:
        angles_deg = np.arange(-5.0, 5.01, 1.0)
    shape = reference.shape
    window = cv2.createHanningWindow((shape[1], shape[0]), cv2.CV_32F)
    # Local contrast normalisation makes the search blind to exposure and to cast shadows
    # (a local gain change), which would otherwise dominate the correlation with their edges.
    ref = local_contrast_normalise(reference)
    ref_spectrum = np.fft.rfft2((ref - ref.mean()) * window)
    image_lcn = local_contrast_normalise(image)
    poses = [
        similarity_about_centre(scale, np.deg2rad(angle), shape)
        for scale in scales
        for angle in angles_deg
    ]
    # all poses' warps in one array, so that their FFTs run as one batch (the images are
    # small: per-call overhead would dominate)
    windowed = np.empty((len(poses),) + shape, np.float32)
    for k, similarity in enumerate(poses):
        warped = cv2.warpPerspective(
            image_lcn,
            similarity,
            (shape[1], shape[0]),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REFLECT,
        )
        windowed[k] = (warped - warped.mean()) * window
    cross = np.fft.rfft2(windowed) * np.conj(ref_spectrum)
    stack = np.fft.irfft2(cross / (np.abs(cross) + 1e-9), s=shape).astype(np.float32)
    surfaces = [
        (float(stack[k].max()), similarity, stack[k]) for k, similarity in enumerate(poses)
    ]
    # peaks of the strongest poses only: the rest would lose to them anyway
    surfaces.sort(key=lambda item: -item[0])
    candidates: list[tuple[float, np.ndarray]] = []
    for _, similarity, surface in surfaces[: 2 * n_hypotheses]:
        for response, dx, dy in _correlation_peaks(surface, peaks_per_pose):
            # warped(x) = image(S x) matches ref(x - d): ref(x) = image(S (x + d))
            shift = np.array([[1, 0, dx], [0, 1, dy], [0, 0, 1.0]])
            candidates.append((response, similarity @ shift))
    candidates.sort(key=lambda c: -c[0])
    chosen: list[StartHypothesis] = []
    centre = np.array([(shape[1] - 1) / 2, (shape[0] - 1) / 2, 1.0])
    seen: list[np.ndarray] = []
    for response, homography in candidates:
        homography = homography / homography[2, 2]
        mapped = homography @ centre
        mapped = mapped[:2] / mapped[2]
        if all(np.hypot(*(mapped - other)) > min_separation_px for other in seen):
            seen.append(mapped)
            chosen.append(StartHypothesis(homography, "phase", float(response)))
            if len(chosen) == n_hypotheses:
                break
    return chosen


def lattice_vectors(
    reference: np.ndarray,
    *,
    n_vectors: int = 4,
    min_correlation: float = 0.2,
    min_length_px: float = 3.0,
) -> list[np.ndarray]:
    """Shifts under which the reference looks like itself: the lattice of a periodic texture.

    Peaks of the reference's autocorrelation (of its locally contrast-normalised image, Hann
    windowed) away from zero. A registration ``H`` on such a texture has equally plausible
    rivals ``H T(v)`` a lattice vector away; they are the runner-ups a start must beat.

    Parameters
    ----------
    reference : (H, W) float32
        One pyramid level of the reference (DN).
    n_vectors : int
        Most vectors returned (one of each +-v pair).
    min_correlation : float
        Autocorrelation (1 at zero shift) a peak needs to count.
    min_length_px : float
        Shorter shifts are the central peak's shoulder.

    Returns
    -------
    list of (2,) float64
        ``(dx, dy)`` in this level's pixels, strongest first.

    Examples
    --------
    >>> x = np.arange(128, dtype=np.float32)
    >>> stripes = np.tile(1000 + 300 * np.sin(2 * np.pi * x / 16), (128, 1))
    >>> [abs(round(v[0])) for v in lattice_vectors(stripes, n_vectors=1)]
    [16]
    """
    shape = reference.shape
    window = cv2.createHanningWindow((shape[1], shape[0]), cv2.CV_32F)
    lcn = local_contrast_normalise(reference)
    centred = (lcn - lcn.mean()) * window
    spectrum = np.fft.rfft2(centred)
    auto = np.fft.irfft2(np.abs(spectrum) ** 2, s=shape).astype(np.float32)
    auto /= max(float(auto[0, 0]), 1e-12)
    vectors: list[np.ndarray] = []
    for response, dx, dy in _correlation_peaks(auto, 8 * n_vectors):
        if response < min_correlation:
            break
        v = np.array([dx, dy])
        if np.hypot(*v) < min_length_px:
            continue
        if any(np.hypot(*(v - w)) < 2 or np.hypot(*(v + w)) < 2 for w in vectors):
            continue
        vectors.append(v)
        if len(vectors) == n_vectors:
            break
    return vectors


def corner_distance(h_a: np.ndarray, h_b: np.ndarray, shape: tuple[int, int]) -> float:
    """Largest distance (px) between where two homographies send the corners of a frame."""
    rows, cols = shape
    corners = np.array([[0, cols - 1, cols - 1, 0], [0, 0, rows - 1, rows - 1], [1, 1, 1, 1.0]])
    a = h_a @ corners
    b = h_b @ corners
    return float(np.max(np.hypot(*(a[:2] / a[2] - b[:2] / b[2]))))


@dataclass
class ImageFeatures:
    """SIFT keypoints and descriptors of one image (computed once per reference)."""

    points: np.ndarray  # (N, 2) float32 pixel coordinates
    descriptors: np.ndarray | None  # (N, 128) float32


@dataclass
class SharedFeatures:
    """The reference's features, computed once by whichever image needs them first.

    Images of a stack are registered in threads and only those in doubt need features: the
    first one computes the reference's, the others reuse them.
    """

    _value: ImageFeatures | None = None
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def get(self, reference: np.ndarray) -> ImageFeatures:
        """The features of `reference` (computed on the first call)."""
        with self._lock:
            if self._value is None:
                self._value = image_features(reference)
            return self._value


def _to_uint8(image: np.ndarray) -> np.ndarray:
    """Robust 8-bit stretch (1st-99th percentile) for the feature detector."""
    image = np.asarray(image, np.float32)
    low, high = np.percentile(image[::4, ::4], [1, 99])
    return np.clip((image - low) * (255.0 / max(high - low, 1e-6)), 0, 255).astype(np.uint8)


def image_features(image: np.ndarray, *, max_features: int = 2000) -> ImageFeatures:
    """SIFT keypoints and descriptors of a DN image.

    Parameters
    ----------
    image : (H, W) array
        Any real dtype (DN); stretched to 8 bits for the detector.
    max_features : int

    Returns
    -------
    ImageFeatures
    """
    sift = cv2.SIFT_create(nfeatures=max_features)
    keypoints, descriptors = sift.detectAndCompute(_to_uint8(image), None)
    points = np.array([k.pt for k in keypoints], np.float32).reshape(-1, 2)
    return ImageFeatures(points, descriptors)


def feature_start(
    reference: ImageFeatures | np.ndarray,
    image: np.ndarray,
    *,
    ratio: float = 0.8,
    threshold_px: float = 2.0,
    min_inliers: int = 12,
) -> tuple[StartHypothesis, float] | None:
    """Homography from SIFT matches fitted by MAGSAC++, or None when too few agree.

    Parameters
    ----------
    reference : ImageFeatures or (H, W) array
        The reference (its features, when several images are matched to it).
    image : (H, W) array
        Same pixel scale as the reference.
    ratio : float
        Lowe's ratio test.
    threshold_px : float
        Inlier threshold of the robust fit.
    min_inliers : int
        Fewer inliers than this: no hypothesis.

    Returns
    -------
    (StartHypothesis, inlier_fraction) or None
        ``score`` is the inlier count; the inlier fraction is over the ratio-test matches.
    """
    ref_features = reference if isinstance(reference, ImageFeatures) else image_features(reference)
    img_features = image_features(image)
    if (
        ref_features.descriptors is None
        or img_features.descriptors is None
        or len(ref_features.points) < min_inliers
        or len(img_features.points) < min_inliers
    ):
        return None
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    pairs = matcher.knnMatch(ref_features.descriptors, img_features.descriptors, k=2)
    good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < ratio * p[1].distance]
    if len(good) < min_inliers:
        return None
    src = ref_features.points[[m.queryIdx for m in good]]
    dst = img_features.points[[m.trainIdx for m in good]]
    homography, inliers = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, threshold_px)
    if homography is None or inliers is None or int(inliers.sum()) < min_inliers:
        return None
    n_inliers = int(inliers.sum())
    hypothesis = StartHypothesis(homography / homography[2, 2], "features", float(n_inliers))
    return hypothesis, n_inliers / len(good)
