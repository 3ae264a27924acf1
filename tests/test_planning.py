"""Stack planning against the simulator's ground truth: stacks taken as advised are in focus.

Tuning seeds (used while building the planner): 0-39. Validation seeds (never tuned on):
100-119 here. Figures of both are in docs/planning.md.
"""

import json

import cv2
import numpy as np
import pytest
import tifffile

from flows.cli import main
from mitk_ops.planning import (
    ArmErrorModel,
    TargetRelief,
    evaluate_plan,
    focus_plane_depths_mm,
    in_focus_fraction,
    in_focus_slab_mm,
    plan_stack,
    relief_from_depth_map,
    relief_from_xyz,
)
from mitk_ops.simulate import MICamera, simulate_stack, surface_depths_mm

VALIDATION_SEEDS = range(100, 120)
# Focus is about depth only: 64 x 64 px frames (binning 16) sample the same field of view
FOCUS_BINNING = 16


def in_focus_fractions(stack, blur_diameter_px: float = 1.0) -> tuple[float, float]:
    """Ground truth: fraction of reference pixels in focus (blur circle <= limit) in at least
    one image that sees them, over the stack's common field and over the whole frame."""
    camera = MICamera()  # full-resolution pixels: the criterion is the MI's 12 um pixel
    depths = surface_depths_mm(stack)
    common = np.all([np.isfinite(d) for d in depths], axis=0)
    sharp = np.zeros(common.shape, bool)
    for depth in depths:
        blur = camera.blur_diameter_px(np.nan_to_num(depth, nan=1e6))
        sharp |= np.isfinite(depth) & (blur <= blur_diameter_px)
    return float(sharp[common].mean()), float(sharp.mean())


def take_stack(relief_mm, n_images, step_mm, seed, step_error_mm=0.2, placement_error_mm=1.0):
    """The simulator placing the stack as commanded, with the arm's errors."""
    first = focus_plane_depths_mm(
        n_images, step_mm, TargetRelief.uniform(relief_mm), in_focus_slab_mm()
    )[0]
    return simulate_stack(
        n_images=n_images,
        relief_mm=relief_mm,
        step_mm=step_mm,
        first_focus_depth_mm=float(first),
        step_error_mm=step_error_mm,
        placement_error_mm=placement_error_mm,
        binning=FOCUS_BINNING,
        seed=seed,
    )


def test_one_pixel_blur_is_the_mis_3_mm_depth_of_field():
    camera = MICamera()
    near, far = in_focus_slab_mm(1.0)
    assert near + far == pytest.approx(3.06, abs=0.01)  # Herkenhoff et al. 2003: 3 mm
    focus = camera.focus_distance_mm
    np.testing.assert_allclose(camera.blur_diameter_px(np.array([focus - near, focus + far])), 1)
    assert far > near  # the far side is the deeper one
    # the limit scales with the allowed blur and does not depend on binning
    assert sum(in_focus_slab_mm(2.0)) == pytest.approx(2 * 3.06, rel=0.02)
    assert camera.binned(4).in_focus_depths_mm(0.25) == pytest.approx(
        camera.in_focus_depths_mm(1.0)
    )


def test_in_focus_fraction_is_the_measure_of_the_slabs_union():
    rng = np.random.default_rng(3)
    relief = TargetRelief.uniform(10.0)
    planes = rng.uniform(-2, 12, (40, 5))
    depths = np.linspace(0, 10, 20001)
    brute = [
        np.mean(np.any((depths[:, None] >= p - 1.5) & (depths[:, None] <= p + 1.56), axis=1))
        for p in planes
    ]
    np.testing.assert_allclose(in_focus_fraction(planes, relief, (1.5, 1.56)), brute, atol=1e-3)
    # a depth map's own distribution: points concentrated near the top
    skewed = relief_from_depth_map(70 + rng.exponential(1.0, (100, 100)), trim_fraction=0.0)
    assert in_focus_fraction(np.array([1.0]), skewed, (1.0, 1.0)) == pytest.approx(
        1 - np.exp(-2.0), abs=0.02
    )


def test_relief_from_depth_map_and_xyz_ignore_outliers_and_tilt():
    rng = np.random.default_rng(4)
    ys, xs = np.mgrid[0:200, 0:200]
    bump = 6.0 * np.exp(-((xs - 100) ** 2 + (ys - 100) ** 2) / (2 * 40.0**2))
    depth = 75.0 - bump + rng.normal(0, 0.05, bump.shape)
    depth[0, :20] = 300.0  # outliers of depth from focus
    assert relief_from_depth_map(depth).relief_mm == pytest.approx(bump.max() - bump.min(), 0.05)
    # the same bump 1 m from the origin on a 20-degree tilted plane, in metres
    tilt = np.deg2rad(20)
    u, v, h = xs * 1e-4, ys * 1e-4, bump * 1e-3
    xyz = np.dstack([u, v * np.cos(tilt) - h * np.sin(tilt), 1.0 + v * np.sin(tilt) + h])
    xyz[5, 5] = np.nan
    relief = relief_from_xyz(xyz.astype(np.float32))
    assert relief.relief_mm == pytest.approx(bump.max() - bump.min(), rel=0.1)


@pytest.mark.slow
def test_plan_is_the_smallest_count_reaching_the_probability():
    plan = plan_stack(12.0)
    assert plan.meets_target and plan.in_focus_probability >= 0.95
    by_count = {o.n_images: o for o in plan.options}
    assert by_count[plan.n_images - 1].in_focus_probability < 0.95
    # more relief, more images; a smaller arm error, fewer
    assert plan_stack(20.0).n_images > plan.n_images > plan_stack(2.0).n_images
    assert plan_stack(12.0, placement_error_mm=0.3).n_images < plan.n_images
    # the independent estimate agrees with a fresh one of another seed
    again, se = evaluate_plan(
        plan.n_images,
        plan.step_mm,
        TargetRelief.uniform(12.0),
        slab_mm=in_focus_slab_mm(),
        arm=ArmErrorModel(0.2, 1.0),
        coverage=1.0,
        seed=7,
    )
    assert abs(again - plan.in_focus_probability) < 4 * se + 4 * plan.probability_standard_error
    assert plan.downlink_uncompressed_mbit == pytest.approx(plan.n_images * 12.582912)


@pytest.mark.slow
def test_stacks_taken_as_advised_are_in_focus_and_one_image_fewer_fails_more():
    """The issue's target on validation seeds: >= 95 % of the (common-field) reference pixels
    in focus in >= 95 % of seeds at 2, 6, 12, 20 mm; the frame fraction as predicted. The
    planner's own goal (every point: here >= 99.9 % of the pixels, tilt and lateral error
    being outside its model) is met as often as it says, and one image fewer fails it
    noticeably more often. (At the 95 % criterion one image fewer fails only 1 in 80 seeds:
    what it loses are the deepest or highest points, and few pixels lie there.)"""
    report = []
    goal = {"advised": [], "fewer": []}
    for relief_mm in (2.0, 6.0, 12.0, 20.0):
        plan = plan_stack(relief_mm)
        fewer = plan.options[plan.n_images - 2]
        advised = np.array(
            [
                in_focus_fractions(take_stack(relief_mm, plan.n_images, plan.step_mm, seed))
                for seed in VALIDATION_SEEDS
            ]
        )
        one_less = np.array(
            [
                in_focus_fractions(take_stack(relief_mm, fewer.n_images, fewer.step_mm, seed))[0]
                for seed in VALIDATION_SEEDS
            ]
        )
        common, frame = advised[:, 0], advised[:, 1]
        passed = float(np.mean(common >= 0.95))
        goal["advised"] += list(common >= 0.999)
        goal["fewer"] += list(one_less >= 0.999)
        report.append(
            f"{relief_mm:4.0f} mm: {plan.n_images} x {plan.step_mm:.2f} mm: >=95 % in "
            f"{passed:.2f} of seeds (min {common.min():.3f}), goal in "
            f"{np.mean(common >= 0.999):.2f} (P {plan.in_focus_probability:.3f}); "
            f"{fewer.n_images} images: >=95 % in {np.mean(one_less >= 0.95):.2f}, goal in "
            f"{np.mean(one_less >= 0.999):.2f} (P {fewer.in_focus_probability:.3f}); "
            f"frame {np.median(frame):.3f} predicted {plan.frame_in_focus_fraction:.3f}"
        )
        assert passed >= 0.95, report[-1]
        assert np.median(frame) == pytest.approx(plan.frame_in_focus_fraction, abs=0.03)
    print("\n".join(report))
    failures_advised = goal["advised"].count(False)
    failures_fewer = goal["fewer"].count(False)
    assert failures_advised <= 0.05 * len(goal["advised"]), report
    assert failures_fewer >= failures_advised + 3, (failures_advised, failures_fewer, report)


@pytest.mark.slow
def test_plan_holds_when_the_arm_errs_independently_at_every_image():
    """1 mm RMS at every image, nothing shared: small steps, more images, still in focus."""
    plan = plan_stack(6.0, step_error_mm=1.0, placement_error_mm=0.0)
    assert plan.step_mm < 1.5 and plan.meets_target
    fractions = [
        in_focus_fractions(take_stack(6.0, plan.n_images, plan.step_mm, seed, 1.0, 0.0))[0]
        for seed in VALIDATION_SEEDS
    ]
    assert np.mean(np.array(fractions) >= 0.95) >= 0.95


@pytest.mark.slow
def test_simulated_arm_error_is_along_the_normal_and_leaves_other_draws_alone():
    plain = simulate_stack(n_images=3, binning=16, seed=5)
    zero = simulate_stack(n_images=3, binning=16, seed=5, step_error_mm=0.0)
    assert all(np.array_equal(a, b) for a, b in zip(plain.images, zero.images, strict=True))
    errors = []
    for seed in range(25):
        stack = simulate_stack(n_images=8, binning=16, seed=seed, step_mm=2.0, step_error_mm=0.5)
        commanded = stack.camera_distances_mm[0] - 2.0 * np.arange(8)
        errors.append(np.diff(np.asarray(stack.camera_distances_mm) - commanded))
    # differences of two independent 0.5 mm errors: 0.71 mm RMS
    assert np.std(errors) == pytest.approx(0.5 * np.sqrt(2), rel=0.15)


def test_plan_stack_cli_writes_plan_and_plot(tmp_path, capsys):
    assert main(["plan", "stack", "--relief-mm", "6", "--out", str(tmp_path)]) == 0
    table = capsys.readouterr().out
    assert "advice: 5 images" in table and "Mbit" in table
    plan = json.loads((tmp_path / "plan.json").read_text())
    assert plan["n_images"] == 5 and plan["in_focus_probability"] >= 0.95
    assert plan["step_mm"] > 0 and plan["input"] == {"relief_mm": 6.0}
    chart = cv2.imread(str(tmp_path / "plan_coverage.png"))
    assert chart.shape == (480, 720, 3) and chart.std() > 10


def test_plan_stack_cli_from_a_depth_map_and_bad_inputs(tmp_path, capsys):
    depth = (70 + np.random.default_rng(1).uniform(0, 8, (64, 64))).astype(np.float32)
    tifffile.imwrite(tmp_path / "depth.tif", depth)
    out = tmp_path / "out"
    assert (
        main(["plan", "stack", "--depth-mm", str(tmp_path / "depth.tif"), "--out", str(out)]) == 0
    )
    plan = json.loads((out / "plan.json").read_text())
    assert plan["relief_source"] == "depth map" and plan["relief_mm"] == pytest.approx(7.9, 0.02)
    assert len(plan["input"]["sha256"]) == 64
    capsys.readouterr()
    tifffile.imwrite(tmp_path / "flat.tif", np.zeros((8, 8, 2), np.float32))
    assert main(["plan", "stack", "--xyz", str(tmp_path / "flat.tif")]) == 2
    assert "flat.tif" in capsys.readouterr().err
    assert main(["plan", "stack", "--depth-mm", str(tmp_path / "missing.tif")]) == 2
    assert "missing.tif" in capsys.readouterr().err
    assert main(["plan", "stack", "--relief-mm", "-3"]) == 2
    assert main(["plan", "stack", "--relief-mm", "3", "--blur-px", "500"]) == 2
    assert main(["plan", "stack", "--relief-mm", "3", "--blur-px", "0"]) == 2
    assert "blur diameter" in capsys.readouterr().err
    assert not (tmp_path / "plan.json").exists()
