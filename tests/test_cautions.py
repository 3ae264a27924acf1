"""Images that stay in the products but carry a flag (a registration predicted less precise
than the toolkit's target) are named wherever a result is reported: `mitk merge`'s warnings,
the downlink report's lines and its Markdown summary. Never a silent caveat."""

import numpy as np
import pytest
import tifffile

from flows.cli import main
from flows.commands.downlink import print_unchanged
from flows.downlink import summary_markdown
from mitk_ops.process import process_stack
from mitk_ops.simulate import simulate_stack
from schemas.pipeline import RunReport, StackOutcome


@pytest.fixture(scope="module")
def dust_stack():
    """Flat low-texture dust at 128 px: noise alone leaves > 0.01 px in each homography."""
    return simulate_stack(n_images=3, relief_mm=0.0, binning=8, seed=3, texture="dust")


@pytest.mark.slow
def test_a_noise_limited_registration_is_merged_with_a_caution(dust_stack):
    result = process_stack(dust_stack.images, 0)
    assert result.excluded == []
    cautions = result.cautions()
    assert sorted(cautions) == [1, 2]
    for i in (1, 2):
        predicted = result.registrations[i].predicted_error_px
        assert predicted > 0.01
        assert f"{predicted:.3f} px" in cautions[i]


@pytest.mark.slow
def test_mitk_merge_warns_of_each_cautioned_image(dust_stack, tmp_path, capsys):
    paths = []
    for i, image in enumerate(dust_stack.images):
        paths.append(str(tmp_path / f"image_{i}.tif"))
        tifffile.imwrite(paths[-1], np.asarray(image, np.float32))
    assert main(["merge", *paths, "--out", str(tmp_path / "merged.tif")]) == 0
    err = capsys.readouterr().err
    assert err.count("merged with a caution") == 2
    assert "image_1.tif: merged with a caution (low texture" in err


def _report() -> RunReport:
    stack = StackOutcome(stack_id="mi-5104-p2907", rover="opportunity", sol=5104,
                         status="done", n_images=5,
                         flagged_images={3: "another target"},
                         caution_images={1: "low texture: predicted 0.020 px"})
    return RunReport(flow="downlink", store="/store", stacks=[stack])


def test_the_run_summary_lists_left_out_and_cautioned_images_apart():
    text = summary_markdown(_report(), "downlink")
    left_out = text.index("## Flagged images")
    caution = text.index("## Images merged with a caution")
    assert "`mi-5104-p2907` image 3: another target" in text[left_out:caution]
    assert "`mi-5104-p2907` image 1: low texture: predicted 0.020 px" in text[caution:]


def test_the_run_summary_lists_a_mosaics_low_confidence_meshes():
    mosaic = StackOutcome(stack_id="mi-5104-p2952-mosaic", rover="opportunity", sol=5104,
                          status="done", n_images=4,
                          flagged_meshes={2: "predicted 9.1 um along the overlap"})
    report = RunReport(flow="downlink", store="/store", stacks=[mosaic])
    text = summary_markdown(report, "downlink")
    section = text.index("## Low-confidence meshes")
    assert "`mi-5104-p2952-mosaic` mesh 2: predicted 9.1 um along the overlap" in text[section:]
    assert "## Flagged images" not in text and "merged with a caution" not in text


def test_the_cli_report_prints_a_caution_line(capsys):
    print_unchanged(_report())
    out = capsys.readouterr().out
    assert "FLAGGED image 3 left out of the products: another target" in out
    assert "CAUTION image 1 merged with a flag: low texture: predicted 0.020 px" in out
