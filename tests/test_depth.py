"""Depth from focus reads as topography: within a quarter step of the truth, no speckle, NaN
where nothing is sharp, and blind to the light (no shadow imprint).

The figures are measured on the zoo's *validation* split (`mitk_ops.zoo`) at the MI's full
resolution; bench/bench_depth.py prints them for both splits.
"""

import cv2
import numpy as np
import pytest

from bench.bench_depth import (
    depth_figures,
    imprint_ratios,
    shadowed_scenes,
    simulate_shadowed_stack,
)
from mitk_ops.merge import depth_from_focus, focal_section_merge
from mitk_ops.process import process_stack
from mitk_ops.zoo import simulate_zoo_stack, zoo_scenes

# the first rough stacks of the validation split (bench/bench_depth.py reports all 30 scenes)
N_VALIDATION_SCENES = 8


def _blurred_stack(texture, n=5, focus=2):
    """Images of `texture` in best focus in image `focus`, the others blurred by their
    distance from it; identity maps; 1 mm steps, 72 mm to 68 mm."""
    distances = [72.0 - k for k in range(n)]
    images = [cv2.GaussianBlur(texture, (0, 0), 0.3 + 0.8 * abs(k - focus)) for k in range(n)]
    size = texture.shape[0]
    identity = np.stack(np.meshgrid(np.arange(size), np.arange(size)), axis=-1).astype(np.float32)
    return images, [identity] * n, distances


def test_a_dimmed_image_does_not_move_the_depth():
    # one image of the stack sees a part of the target in shadow (a third of the light) and
    # another is vignetted: the depth stays where the focus puts it, not where the light is
    rng = np.random.default_rng(7)
    texture = cv2.GaussianBlur(rng.normal(2000, 400, (160, 160)).astype(np.float32), (0, 0), 0.7)
    images, maps, distances = _blurred_stack(texture)
    kwargs = dict(camera_distances_mm=distances, focus_distance_mm=70.0)
    plain = focal_section_merge(images, maps, [1.0] * 5, [0.0] * 5, **kwargs)
    dimmed = [image.copy() for image in images]
    dimmed[2][:, 80:] *= 0.35  # the sharpest image, in shadow over half the frame
    ys, xs = np.mgrid[0:160, 0:160]
    dimmed[1] *= (1.0 - 0.4 * ((xs - 80.0) ** 2 + (ys - 80.0) ** 2) / (2 * 80.0**2)).astype(
        np.float32
    )
    shadowed = focal_section_merge(dimmed, maps, [1.0] * 5, [0.0] * 5, **kwargs)
    inner = np.s_[20:-20, 20:-20]
    # the truth is 72 mm everywhere (image 2's focus plane); within 0.1 of the 1 mm step
    assert np.nanmax(np.abs(plain.depth_mm[inner] - 72.0)) < 0.1
    assert np.nanmax(np.abs(shadowed.depth_mm[inner] - 72.0)) < 0.1
    assert np.isfinite(shadowed.depth_mm[inner]).all()


def test_a_broad_focus_curve_is_read_from_its_whole_top_not_three_samples():
    # a stack stepping 1 mm through a focus curve several mm wide, its measure noisy: the
    # best image and its two neighbours alone leave the peak to the noise of three samples
    # (0.27 mm off at worst here); the curve's top fitted over every image within reach is
    # within 0.1 mm everywhere
    rng = np.random.default_rng(3)
    distances = [80.0 - k for k in range(9)]
    peak_mm = 76.3  # camera distance of best focus
    measure = np.stack(
        [np.full((120, 120), -(((d - peak_mm) / 3.0) ** 2), np.float32) for d in distances]
    )
    measure += rng.normal(0, 0.6, measure.shape).astype(np.float32)
    depth, confidence = depth_from_focus(measure, distances, 70.0, 0)
    truth = distances[0] - peak_mm + 70.0
    inner = np.s_[10:-10, 10:-10]
    assert np.isfinite(depth[inner]).all()
    assert np.max(np.abs(depth[inner] - truth)) < 0.1
    assert np.median(confidence[inner]) > 0.5


def test_the_shadow_boundary_band_has_no_say_in_the_depth():
    # a hard edge printed into one defocused image (a shadow boundary that the correction
    # left): with zero weight on its band the depth there is its neighbours'
    rng = np.random.default_rng(8)
    texture = cv2.GaussianBlur(rng.normal(2000, 400, (160, 160)).astype(np.float32), (0, 0), 0.7)
    images, maps, distances = _blurred_stack(texture)
    images[4] = images[4].copy()
    images[4][:, 80:] += 1500.0  # a step edge at x = 80 in the most blurred image
    weights = [None] * 5
    band = np.ones((160, 160), np.float32)
    band[:, 72:89] = 0.0
    weights[4] = band
    kwargs = dict(camera_distances_mm=distances, focus_distance_mm=70.0)
    merge = focal_section_merge(images, maps, [1.0] * 5, [0.0] * 5, weights_ref=weights, **kwargs)
    assert np.nanmax(np.abs(merge.depth_mm[20:-20, 60:100] - 72.0)) < 0.15


@pytest.fixture(scope="module")
def validation_depth():
    rows = []
    for scene in zoo_scenes("validation", N_VALIDATION_SCENES * 2):
        if scene.flat or len(rows) == N_VALIDATION_SCENES:
            continue
        stack = simulate_zoo_stack(scene, binning=1)
        result = process_stack(
            stack.images,
            0,
            shadow=False,
            camera_distances_mm=stack.camera_distances_mm,
            focus_distance_mm=stack.focus_distance_mm,
        )
        rows.append((scene.name, depth_figures(stack, result.merge.depth_mm)))
    return rows


@pytest.mark.slow
def test_depth_error_on_validation_rough_stacks_is_within_a_quarter_step(validation_depth):
    medians = [figures["median_step"] for _, figures in validation_depth]
    assert len(medians) == N_VALIDATION_SCENES
    # the median over stacks of each stack's median error
    assert np.median(medians) <= 0.25, validation_depth


@pytest.mark.slow
def test_depth_on_validation_rough_stacks_is_decided(validation_depth):
    for name, figures in validation_depth:
        assert figures["decided"] > 0.9, (name, figures)


@pytest.mark.slow
def test_depth_on_validation_rough_stacks_has_no_speckle(validation_depth):
    for name, figures in validation_depth:
        assert figures["beyond_step"] < 0.01, (name, figures)


@pytest.fixture(scope="module")
def shadowed_validation():
    rows = []
    for scene in shadowed_scenes("validation", 6):
        stack = simulate_shadowed_stack(scene, binning=1)
        result = process_stack(
            stack.images,
            0,
            camera_distances_mm=stack.camera_distances_mm,
            focus_distance_mm=stack.focus_distance_mm,
        )
        figures = imprint_ratios(stack, result.merge)
        figures.update(
            shadowed=list(stack.parameters["shadow_images"]),
            found=[i for i, r in enumerate(result.shadows.results) if r.has_shadow],
            cautioned=sorted(result.shadow_cautions),
        )
        rows.append((scene.name, figures))
    return rows


@pytest.mark.slow
def test_shadowed_stacks_have_every_shadow_found_and_no_caution(shadowed_validation):
    """Rock, grains, mosaic, dust and glint textures: the shadows found are the shadowed
    images, none left to a caution (before the looks at texture scale and the stack's
    comparison, the grains stack's two shadows and one of the mosaic's were missed)."""
    for name, figures in shadowed_validation:
        assert figures["found"] == figures["shadowed"], name
        assert figures["cautioned"] == [], name


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    reason="target <= 1.2; measured (bench/bench_depth.py --split validation --shadowed 6, "
    "merge-1.5, shadow-1.5) depth error in the shadow and its band over elsewhere 0.86-3.76, "
    "median 1.26 (merge-1.3: median 1.34): the corrected shadow's amplified noise still moves "
    "the depth where fewer than three images see it lit (rock: 0.057 vs 0.015 step, small "
    "in absolute terms but four times the lit part's)",
)
def test_shadowed_stacks_leave_no_imprint_in_the_depth_map(shadowed_validation):
    ratios = [r["depth_ratio"] for _, r in shadowed_validation]
    assert max(ratios) <= 1.2, shadowed_validation


@pytest.mark.slow
def test_shadowed_stacks_leave_no_imprint_in_the_winning_image_map(shadowed_validation):
    """Measured (bench/bench_depth.py --split validation --shadowed 6): the winning image's
    distance from the oracle's in the shadow and its band over elsewhere 0.00-1.07, median
    0.96 (0.00-1.32 before the grains stack's two shadows were found)."""
    ratios = [r["index_ratio"] for _, r in shadowed_validation]
    assert max(ratios) <= 1.2, shadowed_validation


def test_a_shadow_in_every_image_keeps_its_depth():
    # the arm's shadow falls on the same part of the target in every image (corrected, with
    # the merge's shadow discount as weights): the depth there is still told, not NaN
    rng = np.random.default_rng(9)
    texture = cv2.GaussianBlur(rng.normal(2000, 400, (160, 160)).astype(np.float32), (0, 0), 0.7)
    images, maps, distances = _blurred_stack(texture)
    discount = np.ones((160, 160), np.float32)
    discount[:, 60:] = 0.2
    discount[:, 52:60] = 0.0  # the boundary band
    merge = focal_section_merge(
        images,
        maps,
        [1.0] * 5,
        [0.0] * 5,
        weights_ref=[discount] * 5,
        camera_distances_mm=distances,
        focus_distance_mm=70.0,
    )
    shade = merge.depth_mm[20:-20, 70:-20]
    assert np.isfinite(shade).all()
    assert np.max(np.abs(shade - 72.0)) < 0.1
