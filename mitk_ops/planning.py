"""Planning a focus stack: how many images, what step, and what it costs to downlink.

The MI has a fixed focus: the arm moves it along the target's normal and each image is sharp
only on a slab of the target around its plane of best focus. A point counts as **in focus**
when its defocus blur circle is at most ``blur_diameter_px`` pixels across (default one
12 um pixel). With the MI's optics (20.2 mm lens at f/15 focused at 69.8 mm, the simulator's
thin-lens model `mitk_ops.simulate.MICamera`) that slab reaches 1.50 mm nearer and 1.56 mm
farther than best focus: 3.06 mm, the MI's published 3 mm depth of field. One pixel is the
natural limit: defocus below the pixel pitch cannot be told from the in-focus PSF (0.6 px
Gaussian), which it widens by less than 10 %.

A plan puts ``n`` focus planes ``step`` apart, centred on the target's relief. The arm misses
each commanded position along the normal by a Gaussian error (``step_error_mm`` RMS per image,
``placement_error_mm`` RMS shared by the whole stack), which can open gaps between the slabs
or pull the first or last one off the relief. The probability that enough of the target is in
focus in at least one image (``coverage``: all of it by default) is estimated by Monte Carlo
over those errors: exact for any mix of the two errors and any depth distribution (a depth
map's), where the analytic answer exists only for special cases. The same error draws serve
every candidate step and count (common random numbers), so comparisons between candidates are
not blurred by sampling noise; the reported probability comes from a fresh, independent set
of draws, free of the selection's optimism, with its binomial standard error.

The plan is the smallest ``n`` (and, for it, the step maximising the probability) whose
probability reaches ``probability``.

References
----------
Herkenhoff, K. E. et al. (2003), Athena Microscopic Imager investigation, J. Geophys. Res.
108(E12), 8065: optics, 3 mm depth of field, 12-bit 1024 x 1024 frames.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from mitk_ops.errors import BadInputError
from mitk_ops.mi import MI_BITS_PER_PIXEL, MI_SHAPE
from mitk_ops.simulate import MICamera

DEFAULT_BLUR_DIAMETER_PX = 1.0
DEFAULT_PLACEMENT_ERROR_MM = 1.0
DEFAULT_STEP_ERROR_MM = 0.2
DEFAULT_PROBABILITY = 0.95
# every point: a relief figure says nothing of how the points spread over it
DEFAULT_COVERAGE = 1.0
DEFAULT_TRIALS = 4000
DEFAULT_EVALUATION_TRIALS = 20000
STEP_RESOLUTION_MM = 0.02
_COARSE_STEP_MM = 0.2
# Depth maps and range data have outliers: the relief is taken between these quantiles.
DEFAULT_TRIM_FRACTION = 0.005
_N_QUANTILES = 201


@dataclass(frozen=True)
class TargetRelief:
    """How a target's points are distributed in depth along the normal.

    Attributes
    ----------
    depth_quantiles_mm : (J,) float64
        Increasing depths below the target's highest point, ``[0] == 0`` and ``[-1]`` the
        relief, at evenly spaced fractions 0..1 of the target's points (J >= 2).
    source : str
        Where it came from (``"relief"``, ``"depth map"``, ``"xyz"``).
    """

    depth_quantiles_mm: np.ndarray
    source: str = "relief"

    @property
    def relief_mm(self) -> float:
        """Peak-to-valley relief (mm)."""
        return float(self.depth_quantiles_mm[-1])

    def cdf(self, depth_mm: np.ndarray) -> np.ndarray:
        """Fraction of the target's points at most `depth_mm` below its highest point."""
        q = self.depth_quantiles_mm
        if q.size == 2 and q[1] > 0:  # evenly spread: a clipped ramp, 5x faster than interp
            return np.clip(np.asarray(depth_mm, np.float64) / q[1], 0.0, 1.0)
        return np.interp(depth_mm, q, np.linspace(0.0, 1.0, q.size), left=0.0, right=1.0)

    @classmethod
    def uniform(cls, relief_mm: float) -> TargetRelief:
        """A target whose points spread evenly over `relief_mm` (all a relief figure says)."""
        if not np.isfinite(relief_mm) or relief_mm < 0:
            raise BadInputError(f"relief must be a finite number of mm >= 0, got {relief_mm}")
        return cls(np.array([0.0, float(relief_mm)]), "relief")


def _from_depths(depths_mm: np.ndarray, trim_fraction: float, source: str) -> TargetRelief:
    depths = np.asarray(depths_mm, np.float64)
    depths = depths[np.isfinite(depths)]
    if depths.size < 16:
        raise BadInputError(f"the {source} has {depths.size} valid points: too few for a relief")
    fractions = np.linspace(trim_fraction, 1.0 - trim_fraction, _N_QUANTILES)
    quantiles = np.quantile(depths, fractions)
    return TargetRelief(quantiles - quantiles[0], source)


def relief_from_depth_map(
    depth_mm: np.ndarray, *, trim_fraction: float = DEFAULT_TRIM_FRACTION
) -> TargetRelief:
    """The relief of a depth-from-focus map (`mitk merge --depth-mm`).

    Parameters
    ----------
    depth_mm : (H, W) float array
        Distance from the camera along its axis (mm), NaN where unknown. The MI looks along
        the normal, so the axis depth is the depth along the normal.
    trim_fraction : float
        Fraction of the points ignored at each end as outliers.

    Returns
    -------
    TargetRelief

    Examples
    --------
    >>> depth = 70.0 + np.linspace(0.0, 4.0, 10000).reshape(100, 100)
    >>> round(relief_from_depth_map(depth, trim_fraction=0.0).relief_mm, 3)
    4.0
    """
    depth_mm = np.asarray(depth_mm)
    if depth_mm.ndim != 2:
        raise BadInputError(f"a depth map is a 2-D array, got shape {depth_mm.shape}")
    return _from_depths(depth_mm, trim_fraction, "depth map")


def relief_from_xyz(xyz_m: np.ndarray, *, trim_fraction: float = DEFAULT_TRIM_FRACTION):
    """The relief of an xyz product (stereo or range data) along its mean surface normal.

    The normal is the least-squares plane's (the MI is placed along it); it is oriented away
    from the frame's origin, the side the cameras that made the xyz product looked from, so
    depths grow away from the instrument.

    Parameters
    ----------
    xyz_m : (H, W, 3) float array
        Points in metres (DESIGN: NaN where nothing was reconstructed).
    trim_fraction : float
        Fraction of the points ignored at each end as outliers.

    Returns
    -------
    TargetRelief

    Examples
    --------
    >>> ys, xs = np.mgrid[0:50, 0:50]
    >>> bumps = 0.002 * ((xs + ys) % 2)  # 2 mm up and down, 1 m away
    >>> xyz = np.dstack([xs * 1e-3, ys * 1e-3, 1.0 + bumps])
    >>> round(relief_from_xyz(xyz, trim_fraction=0.0).relief_mm, 3)
    2.0
    >>> ramp = np.dstack([xs * 1e-3, ys * 1e-3, 1.0 + 0.002 * xs / 49])  # a tilted plane
    >>> round(relief_from_xyz(ramp, trim_fraction=0.0).relief_mm, 3)
    0.0
    """
    xyz = np.asarray(xyz_m, np.float64)
    if xyz.ndim != 3 or xyz.shape[2] != 3:
        raise BadInputError(f"an xyz product is (H, W, 3), got shape {xyz.shape}")
    points = xyz.reshape(-1, 3)
    points = points[np.all(np.isfinite(points), axis=1)]
    if points.shape[0] < 16:
        raise BadInputError(f"the xyz product has {points.shape[0]} valid points: too few")
    centroid = points.mean(axis=0)
    sample = points[:: max(1, points.shape[0] // 200000)]
    normal = np.linalg.svd(sample - centroid, full_matrices=False)[2][-1]
    if normal @ centroid < 0:
        normal = -normal
    return _from_depths((points - centroid) @ normal * 1000.0, trim_fraction, "xyz")


def in_focus_slab_mm(
    blur_diameter_px: float = DEFAULT_BLUR_DIAMETER_PX, camera: MICamera | None = None
) -> tuple[float, float]:
    """How far nearer and farther than best focus a point stays in focus (mm, both > 0).

    Examples
    --------
    >>> near, far = in_focus_slab_mm(1.0)
    >>> round(near, 2), round(far, 2)
    (1.5, 1.56)
    """
    camera = camera or MICamera()
    near, far = camera.in_focus_depths_mm(blur_diameter_px)
    focus = camera.focus_distance_mm
    return focus - near, far - focus


def downlink_mbit(n_images: int, bits_per_pixel: float, shape: tuple[int, int] = MI_SHAPE) -> float:
    """Downlink volume (megabits, 10^6 bits) of `n_images` frames at `bits_per_pixel`.

    Examples
    --------
    >>> round(downlink_mbit(5, 12), 2)  # five uncompressed 12-bit MI frames
    62.91
    """
    return n_images * shape[0] * shape[1] * bits_per_pixel / 1e6


@dataclass(frozen=True)
class ArmErrorModel:
    """Positioning error of the arm along the target's normal (Gaussian, RMS mm)."""

    step_error_mm: float = DEFAULT_STEP_ERROR_MM
    placement_error_mm: float = DEFAULT_PLACEMENT_ERROR_MM

    def draws(self, n_trials: int, n_images: int, seed: int, stream: int = 0) -> np.ndarray:
        """(n_trials, n_images) errors (mm, + = camera farther): the first k columns of a
        draw are the errors of a k-image stack, so every count sees the same arm. Streams
        0 (choosing) and 1 (reporting) of one seed are independent."""
        rng = np.random.default_rng([seed, stream])
        common = rng.standard_normal((n_trials, 1))
        own = rng.standard_normal((n_trials, n_images))
        return self.placement_error_mm * common + self.step_error_mm * own


def focus_plane_depths_mm(
    n_images: int, step_mm: float, relief: TargetRelief, slab_mm: tuple[float, float]
) -> np.ndarray:
    """Commanded focus-plane depths below the highest point (mm), image 0 (farthest) first.

    The slabs' union is centred on the relief (the far side of a slab is the deeper one).
    """
    near, far = slab_mm
    middle = 0.5 * relief.relief_mm + 0.5 * (near - far)
    return middle + (np.arange(n_images) - 0.5 * (n_images - 1)) * step_mm


def in_focus_fraction(
    plane_depths_mm: np.ndarray, relief: TargetRelief, slab_mm: tuple[float, float]
) -> np.ndarray:
    """Fraction of the target's points in focus in at least one image.

    Parameters
    ----------
    plane_depths_mm : (..., n) float array
        Actual focus-plane depths below the highest point, any order along the last axis.
    relief : TargetRelief
    slab_mm : (near, far)
        `in_focus_slab_mm`.

    Returns
    -------
    fraction : (...) float64
        The union of the slabs ``[p - near, p + far]`` measured with the target's depth
        distribution.
    """
    near, far = slab_mm
    planes = np.sort(np.asarray(plane_depths_mm, np.float64), axis=-1)
    covered_to = relief.cdf(planes + far)  # sorted too: every slab has the same width
    # each slab adds what lies between its near edge (or the previous slab's far edge, if
    # that is deeper) and its far edge
    starts = planes - near
    np.maximum(starts[..., 1:], planes[..., :-1] + far, out=starts[..., 1:])
    gained = covered_to - relief.cdf(starts)
    return np.sum(np.clip(gained, 0.0, None, out=gained), axis=-1)


def frame_in_focus_fraction(
    relief: TargetRelief, first_focus_depth_mm: float, camera: MICamera | None = None
) -> float:
    """Fraction of the reference frame that any image can show in focus.

    The reference is the farthest image and sees the widest field; the image that focuses
    a point ``d`` below the highest point is nearer and sees, at that point, only the central
    ``focus / Z`` of the reference's field in each direction (``Z`` the point's distance from
    the reference camera). However many images are taken, the deep parts of the reference
    frame's rim stay out of focus: of the frame, the fraction ``E[min(1, focus / Z)^2]`` over
    the target's depths can be sharp (lateral arm error and tilt ignored).

    Parameters
    ----------
    relief : TargetRelief
    first_focus_depth_mm : float
        The reference's focus plane below the highest point (`StackPlan`).
    camera : MICamera, optional

    Returns
    -------
    fraction : float in (0, 1]

    Examples
    --------
    >>> round(frame_in_focus_fraction(TargetRelief.uniform(0.0), 0.0), 3)
    1.0
    """
    camera = camera or MICamera()
    focus = camera.focus_distance_mm
    depths = relief.depth_quantiles_mm
    if depths.size == 2:  # evenly spread
        depths = np.linspace(depths[0], depths[1], _N_QUANTILES)
    distance = focus - first_focus_depth_mm + depths
    return float(np.mean(np.minimum(1.0, focus / distance) ** 2))


@dataclass(frozen=True)
class CountOption:
    """The best step for one image count and how well it does."""

    n_images: int
    step_mm: float
    in_focus_probability: float
    mean_in_focus_fraction: float


@dataclass
class StackPlan:
    """Advice for a focus stack (see `plan_stack`).

    Attributes
    ----------
    n_images : int
    step_mm : float
        Arm step along the normal between images.
    first_focus_depth_mm : float
        Where image 0 (the farthest, the reference) should focus: this far below the target's
        highest point (negative: above it).
    in_focus_probability : float
        Probability that ``coverage`` of the target is in focus in at least one image, from
        trials independent of those the plan was chosen on.
    probability_standard_error : float
        Its binomial standard error.
    meets_target : bool
        False when even `max_images` images do not reach the asked probability: then the plan
        is the best count tried and must not be trusted to cover the target.
    options : list of CountOption
        Every count tried, 1..n_images (+2 beyond, to show what more images buy).
    frame_in_focus_fraction : float
        The part of the reference frame any image can show in focus (`frame_in_focus_fraction`):
        the probability and the coverage are about the stack's common field, the part every
        image sees.
    downlink_mbit, downlink_uncompressed_mbit : float
    """

    n_images: int
    step_mm: float
    first_focus_depth_mm: float
    in_focus_probability: float
    probability_standard_error: float
    meets_target: bool
    target_probability: float
    coverage: float
    relief_mm: float
    relief_source: str
    blur_diameter_px: float
    in_focus_slab_mm: tuple[float, float]
    step_error_mm: float
    placement_error_mm: float
    frame_in_focus_fraction: float
    bits_per_pixel: float
    downlink_mbit: float
    downlink_uncompressed_mbit: float
    trials: int
    options: list[CountOption] = field(default_factory=list)

    def to_dict(self) -> dict:
        """JSON-ready plan (the ``plan.json`` of ``mitk plan stack``)."""
        return asdict(self)


def _success(fractions: np.ndarray, coverage: float) -> np.ndarray:
    return fractions >= coverage - 1e-9


def _best_step(
    n_images: int,
    relief: TargetRelief,
    slab_mm: tuple[float, float],
    errors: np.ndarray,
    coverage: float,
) -> CountOption:
    """The step that maximises the probability for `n_images` (coarse grid, then fine)."""
    if n_images == 1:
        steps = np.zeros(1)
    else:
        # beyond one slab width plus three sigma of two images' error difference, gaps are
        # nearly certain; a wider search only costs time
        spread = float(np.std(errors[:, 1] - errors[:, 0])) if errors.shape[1] > 1 else 0.0
        widest = sum(slab_mm) + 3.0 * spread
        steps = np.arange(0.0, widest + _COARSE_STEP_MM, _COARSE_STEP_MM)
    scores = _score_steps(n_images, steps, relief, slab_mm, errors, coverage)
    best = _best_of(scores)
    if n_images > 1:
        fine = np.arange(
            max(steps[best] - _COARSE_STEP_MM, 0.0),
            steps[best] + _COARSE_STEP_MM + 1e-9,
            STEP_RESOLUTION_MM,
        )
        fine_scores = _score_steps(n_images, fine, relief, slab_mm, errors, coverage)
        fine_best = _best_of(fine_scores)
        if (fine_scores[0][fine_best], fine_scores[1][fine_best]) >= (
            scores[0][best],
            scores[1][best],
        ):
            steps, scores, best = fine, fine_scores, fine_best
    return CountOption(
        n_images, float(round(steps[best], 6)), float(scores[0][best]), float(scores[1][best])
    )


def _best_of(scores: tuple[np.ndarray, np.ndarray]) -> int:
    """Index of the highest probability; ties go to the larger mean in-focus fraction."""
    probability, mean_fraction = scores
    return int(np.lexsort((mean_fraction, probability))[-1])


def _score_steps(
    n_images: int,
    steps: np.ndarray,
    relief: TargetRelief,
    slab_mm: tuple[float, float],
    errors: np.ndarray,
    coverage: float,
    chunk: int = 8,
) -> tuple[np.ndarray, np.ndarray]:
    """Probability of success and mean in-focus fraction of each step (the same draws)."""
    probability, mean_fraction = [], []
    arm = errors[:, :n_images]
    for start in range(0, steps.size, chunk):
        block = steps[start : start + chunk]
        commanded = np.stack([focus_plane_depths_mm(n_images, s, relief, slab_mm) for s in block])
        # a camera farther than commanded focuses nearer: shallower below the top
        actual = commanded[:, None, :] - arm[None, :, :]
        fractions = in_focus_fraction(actual, relief, slab_mm)
        probability.append(_success(fractions, coverage).mean(axis=1))
        mean_fraction.append(fractions.mean(axis=1))
    return np.concatenate(probability), np.concatenate(mean_fraction)


def evaluate_plan(
    n_images: int,
    step_mm: float,
    relief: TargetRelief,
    *,
    slab_mm: tuple[float, float],
    arm: ArmErrorModel,
    coverage: float = DEFAULT_COVERAGE,
    trials: int = DEFAULT_EVALUATION_TRIALS,
    seed: int = 0,
) -> tuple[float, float]:
    """Probability (and its standard error) that a stack as commanded covers the target.

    Uses the reporting stream of `seed`'s draws, independent of those plans are chosen on.
    """
    errors = arm.draws(trials, n_images, seed, stream=1)
    probability = float(
        _score_steps(n_images, np.array([step_mm]), relief, slab_mm, errors, coverage)[0][0]
    )
    return probability, float(np.sqrt(max(probability * (1 - probability), 1e-12) / trials))


def plan_for_count(
    n_images: int,
    relief: TargetRelief,
    *,
    blur_diameter_px: float = DEFAULT_BLUR_DIAMETER_PX,
    arm: ArmErrorModel | None = None,
    coverage: float = DEFAULT_COVERAGE,
    trials: int = DEFAULT_TRIALS,
    seed: int = 0,
    camera: MICamera | None = None,
) -> CountOption:
    """The best step (and its probability) for a given number of images.

    Parameters and the probability are as in `plan_stack`.
    """
    arm = arm or ArmErrorModel()
    slab = in_focus_slab_mm(blur_diameter_px, camera)
    return _best_step(n_images, relief, slab, arm.draws(trials, n_images, seed), coverage)


def plan_stack(
    relief: TargetRelief | float,
    *,
    probability: float = DEFAULT_PROBABILITY,
    coverage: float = DEFAULT_COVERAGE,
    blur_diameter_px: float = DEFAULT_BLUR_DIAMETER_PX,
    step_error_mm: float = DEFAULT_STEP_ERROR_MM,
    placement_error_mm: float = DEFAULT_PLACEMENT_ERROR_MM,
    bits_per_pixel: float = MI_BITS_PER_PIXEL,
    max_images: int = 40,
    trials: int = DEFAULT_TRIALS,
    evaluation_trials: int = DEFAULT_EVALUATION_TRIALS,
    seed: int = 0,
    camera: MICamera | None = None,
) -> StackPlan:
    """The smallest focus stack that keeps the target in focus with a stated probability.

    Parameters
    ----------
    relief : TargetRelief or float
        The target (`relief_from_depth_map`, `relief_from_xyz`) or its relief in mm.
    probability : float
        Required probability, over the arm's errors, that ``coverage`` of the target is in
        focus in at least one image.
    coverage : float
        Fraction of the target's points that must be in focus (1 = every point). With a bare
        relief figure the points are taken as spread evenly over it.
    blur_diameter_px : float
        Largest defocus blur circle (MI pixels) that counts as in focus.
    step_error_mm, placement_error_mm : float
        RMS arm error along the normal: independent per image, and shared by the stack.
    bits_per_pixel : float
        Compressed rate for the downlink volume (12 = uncompressed).
    max_images : int
        Largest stack considered.
    trials, evaluation_trials, seed : int
        Monte Carlo trials the plan is chosen on, trials its probability is then estimated
        on (independent ones), and the seed of both (same arguments, same plan).
    camera : MICamera, optional
        Optics (default: the MI's).

    Returns
    -------
    StackPlan

    Examples
    --------
    >>> plan = plan_stack(6.0, trials=4000)
    >>> plan.n_images, plan.meets_target
    (5, True)
    """
    if isinstance(relief, int | float):
        relief = TargetRelief.uniform(float(relief))
    if not 0 < probability < 1:
        raise BadInputError(f"probability must be in (0, 1), got {probability}")
    if not 0 < coverage <= 1:
        raise BadInputError(f"coverage must be in (0, 1], got {coverage}")
    if step_error_mm < 0 or placement_error_mm < 0:
        raise BadInputError("arm errors are RMS values: they must be >= 0")
    if bits_per_pixel <= 0:
        raise BadInputError(f"bits per pixel must be > 0, got {bits_per_pixel}")
    if max_images < 1 or trials < 1 or evaluation_trials < 1:
        raise BadInputError("max_images, trials and evaluation_trials must be >= 1")
    try:
        slab = in_focus_slab_mm(blur_diameter_px, camera)
    except ValueError as exc:
        raise BadInputError(str(exc)) from None
    if min(slab) <= 0:
        raise BadInputError(f"blur diameter must be > 0 px, got {blur_diameter_px}")
    arm = ArmErrorModel(step_error_mm, placement_error_mm)
    errors = arm.draws(trials, max_images + 2, seed)
    options: list[CountOption] = []
    chosen = None
    for n in range(1, max_images + 1):
        options.append(_best_step(n, relief, slab, errors, coverage))
        if options[-1].in_focus_probability >= probability:
            chosen = options[-1]
            break
    meets = chosen is not None
    if chosen is None:
        chosen = max(options, key=lambda o: o.in_focus_probability)
    for n in range(options[-1].n_images + 1, options[-1].n_images + 3):  # what more would buy
        options.append(_best_step(n, relief, slab, errors, coverage))
    reported, standard_error = evaluate_plan(
        chosen.n_images,
        chosen.step_mm,
        relief,
        slab_mm=slab,
        arm=arm,
        coverage=coverage,
        trials=evaluation_trials,
        seed=seed,
    )
    first_focus = float(focus_plane_depths_mm(chosen.n_images, chosen.step_mm, relief, slab)[0])
    return StackPlan(
        n_images=chosen.n_images,
        step_mm=chosen.step_mm,
        first_focus_depth_mm=first_focus,
        in_focus_probability=reported,
        probability_standard_error=standard_error,
        meets_target=meets,
        target_probability=probability,
        coverage=coverage,
        relief_mm=relief.relief_mm,
        relief_source=relief.source,
        blur_diameter_px=blur_diameter_px,
        in_focus_slab_mm=slab,
        step_error_mm=step_error_mm,
        placement_error_mm=placement_error_mm,
        frame_in_focus_fraction=frame_in_focus_fraction(relief, first_focus, camera),
        bits_per_pixel=bits_per_pixel,
        downlink_mbit=downlink_mbit(chosen.n_images, bits_per_pixel),
        downlink_uncompressed_mbit=downlink_mbit(chosen.n_images, MI_BITS_PER_PIXEL),
        trials=evaluation_trials,
        options=options,
    )


def coverage_chart(plan: StackPlan) -> np.ndarray:
    """RGB uint8 chart of the probability and the mean in-focus fraction against the count
    of images (the PNG of ``mitk plan stack``)."""
    from mitk_ops.chart import Series, line_chart

    counts = [o.n_images for o in plan.options]
    return line_chart(
        [
            Series(counts, [o.in_focus_probability for o in plan.options], "P(goal)"),
            Series(counts, [o.mean_in_focus_fraction for o in plan.options], "mean in focus"),
        ],
        title=f"In-focus coverage, {plan.relief_mm:.1f} mm relief "
        f"(advice: {plan.n_images} images, {plan.step_mm:.2f} mm step)",
        x_label="number of images",
        y_label="probability / fraction",
        y_range=(0.0, 1.0),
        guides=[(plan.target_probability, f"P = {plan.target_probability:g}")],
    )
