"""Cast shadows on bimodal grains, in one frame and across a stack's frames.

Light grains in a dark matrix give the histogram two modes of their own; an arm's shadow on
them is found by `detect_shadow`'s looks at texture scale, and a shadow the per-image check
misses is still reported by `process_stack` (a region dimmed against the other frames,
`mitk_ops.shadow.stack_check`).
"""

from __future__ import annotations

from functools import cache

import cv2
import numpy as np
import pytest

import mitk_ops.shadow
from mitk_ops.process import process_stack
from mitk_ops.pyramid import sample_through_map
from mitk_ops.shadow.detection import detect_shadow
from mitk_ops.shadow.stack_check import dimmed_regions
from mitk_ops.simulate import simulate_stack
from mitk_ops.simulate_shadow import zoo_shadow_scene
from tests.conftest import blinded_shadow_result


@cache
def grains_stack(shadowed: tuple[int, ...] = (1,), seed: int = 14):
    """A rough grains target at 512 px; the arm's shadow (a fifth of the frame) on `shadowed`."""
    return simulate_stack(n_images=4, relief_mm=8.0, seed=seed, binning=2, texture="grains",
                          shadow_images=shadowed)


def _iou(a, b):
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_the_grains_histogram_alone_hides_the_shadow():
    """The first look's two modes are the grains and the matrix: once grains are absorbed
    no region is left; the look at texture scale finds the shadow."""
    detection = detect_shadow(grains_stack().images[1])
    assert detection.has_shadow, detection.reason
    assert detection.evidence["first_look"]["reason"].startswith("no lit region")
    assert detection.evidence["texture_px"] >= 16.0
    assert detection.evidence["contrast_ratio"] < 0.5  # the simulator's transmission: 0.35


def test_a_cast_shadow_on_grains_is_found_and_corrected():
    """Found in exactly the shadowed image; the mask's IoU with the truth 0.976 when
    measured (0.90 and 0.88 with seeds 3 and 21: the outline fit followed grain edges there,
    and the band matte replaced it)."""
    stack = grains_stack()
    result = process_stack(stack.images, 0)
    assert [r.has_shadow for r in result.shadows.results] == [False, True, False, False]
    assert _iou(result.shadows.results[1].mask, stack.shadow_mattes[1] >= 0.5) >= 0.95
    assert result.cautions() == {}


def test_a_shadow_free_grains_stack_is_not_flagged():
    stack = grains_stack(shadowed=())
    result = process_stack(stack.images, 0)
    assert not any(r.has_shadow for r in result.shadows.results)
    assert all("no shadow" in r.params["reason"] for r in result.shadows.results)
    assert result.shadow_cautions == {} and result.cautions() == {}


def test_a_shadow_the_single_image_check_misses_is_a_caution(monkeypatch):
    """With the per-image check blinded, the stack's frames still tell: image 1 is dimmed
    where the shadow is (0.35 of the light, on top of the sensor's offset), the others not."""
    stack = grains_stack()

    def blind(image, **_):
        return blinded_shadow_result(image)

    monkeypatch.setattr(mitk_ops.shadow, "remove_shadow", blind)
    result = process_stack(stack.images, 0)
    assert sorted(result.shadow_cautions) == [1]
    assert "possible cast shadow left uncorrected" in result.cautions()[1]


def test_the_stack_corrects_a_shadow_the_single_image_check_misses(monkeypatch):
    """The per-image check blinded, the region the stack's frames show dimmed is corrected
    (`remove_shadow` with it as labels): mask IoU 0.98 against the truth when measured
    (seeds 3 and 21: 0.93 and 0.85)."""
    stack = grains_stack()
    real = mitk_ops.shadow.remove_shadow

    def blind_alone(image, **options):
        if options.get("labels") is not None:
            return real(image, **options)
        return blinded_shadow_result(image)

    monkeypatch.setattr(mitk_ops.shadow, "remove_shadow", blind_alone)
    result = process_stack(stack.images, 0)
    found = result.shadows.results
    assert [r.has_shadow for r in found] == [False, True, False, False]
    assert found[1].params["detection"]["labels_from"].startswith("stack: ")
    assert _iou(found[1].mask, stack.shadow_mattes[1] >= 0.5) >= 0.9
    assert result.cautions() == {}


def test_dimmed_regions_finds_the_shadowed_frame_and_its_region():
    stack = grains_stack(shadowed=(2,), seed=3)
    found = dimmed_regions(stack.images, stack.homographies_ref_to_img, stack.gains,
                           stack.offsets)
    assert [f is not None for f in found] == [False, False, True, False]
    region = found[2]
    # the true shadow on the same binned reference grid (IoU 0.89 when measured; seeds 14
    # and 21: 0.90)
    b = region.binning
    matte = np.nan_to_num(sample_through_map(stack.shadow_mattes[2], stack.correspondence_maps[2]))
    truth = cv2.resize(matte, (512 // b, 512 // b), interpolation=cv2.INTER_AREA) >= 0.5
    compared = region.compared
    assert _iou(region.mask & compared, truth & compared) >= 0.85
    assert region.ratio < 0.6


def test_dimmed_regions_needs_two_frames():
    assert dimmed_regions([grains_stack().images[0]], [np.eye(3)]) == [None]


VALIDATION_SHADOWS = range(100, 140)


@pytest.mark.slow
def test_zoo_shadows_on_grains_and_bricks_are_detected():
    """Validation shadows (512 px) on bimodal grains and bricks backgrounds, where the
    histogram's modes are the texture's: all found when measured (before the looks at texture
    scale: none of the 7)."""
    found = {}
    for seed in VALIDATION_SHADOWS:
        scene = zoo_shadow_scene(seed, (512, 512))
        if scene.description["background"] in ("grains", "bricks"):
            found[seed] = detect_shadow(scene.observed).has_shadow
    print(found)
    assert len(found) == 7 and all(found.values())
