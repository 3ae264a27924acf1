"""Reading MER PDS3 products: the real files in tests/data/mer, written fixtures, bad input."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pvl
import pytest

from mitk_ops import pds
from mitk_ops.errors import BadInputError
from mitk_ops.imageio import read_image
from mitk_ops.pds import find_label, parse_label, read_label, read_product
from mitk_ops.pds_write import mi_like_camera_model, write_product

DATA = Path(__file__).parent / "data" / "mer"
MI = DATA / "1m581290805ilfd2fcp2907m2m1.img"
PANCAM = DATA / "1p581379812rsdd2fcp2398l2m1.img"
NAVCAM = DATA / "1n579700548ffld2fcp1981l0m1.img"
HAZCAM = DATA / "1f581291004ednd2fcp1121r0m1.img"
CROPPED_OPPORTUNITY = DATA / "1M189529263EFF64KCP2977M2F1_cropped.IMG"
CROPPED_SPIRIT = DATA / "2M189392700EFFAL00P2977M2F1_cropped.IMG"
REAL_FRAMES = [MI, PANCAM, NAVCAM, HAZCAM]
SCLK = 581290805.246  # Opportunity, sol 5104


@pytest.fixture(scope="module")
def mi_frame():
    return read_product(MI)


# --- the real MI frame ------------------------------------------------------------------------
def test_real_mi_frame_is_1024_square_12_bit_dn(mi_frame):
    pixels, _record = mi_frame
    assert pixels.shape == (1024, 1024)
    assert pixels.dtype == np.float32
    assert pixels.min() == 0 and pixels.max() == 4094  # the label's MINIMUM and MAXIMUM
    assert pixels.mean() == pytest.approx(1037.4, abs=0.05)  # the label's MEAN
    assert np.median(pixels) == 854.0  # MEDIAN


def test_real_mi_frame_record(mi_frame):
    _pixels, record = mi_frame
    assert (record.rover, record.sol, record.sol_source) == ("opportunity", 5104, "label")
    assert record.sclk == pytest.approx(581290805.246)
    assert (record.camera, record.camera_family, record.eye) == ("MI", "MI", "M")
    assert record.sequence_id == "p2907"
    assert (record.filter, record.dust_cover, record.filter_number) == ("MI_OPEN", "open", 2)
    assert record.exposure == pytest.approx(163.84)  # ms
    assert record.product_id == "1M581290805ILFD2FCP2907M2M1"
    assert record.product_type == "ILF"
    assert (record.site, record.position) == (210, 292)
    assert record.rover_motion_counter == {"SITE": 210, "DRIVE": 292, "IDD": 237, "PMA": 245,
                                           "HGA": 582}
    assert record.idd_joint_angles == pytest.approx([-0.118274, -0.11152, 1.76557, 3.12383,
                                                     -1.56463])
    assert record.idd_potentiometer_angles[0] == pytest.approx(-0.122235)
    assert record.solar_elevation == pytest.approx(80.0577)
    assert (record.lines, record.samples, record.sample_bits) == (1024, 1024, 16)
    assert (record.sample_type, record.sample_bit_mask) == ("MSB_INTEGER", 4095)
    assert record.data_offset == 20 * 2048  # ^IMAGE = 21 records of 2048 bytes
    model = record.camera_model
    assert model.type == "CAHVOR" and model.reference_frame == "ROVER_FRAME"
    assert model.C == [0.877059, -0.0972851, 0.222004]
    assert model.R == [0.001715, 0.070042, -0.724357]
    assert model.reference_index == [210, 292, 237, 245, 582]
    assert record.filename.sclk == 581290805
    assert record.warnings == [] and record.conflicts == [] and record.data_problems == []
    assert len(record.sha256) == 64 and record.label_path == record.path


def test_attached_detached_and_label_path_read_the_same_product(mi_frame):
    pixels, attached = mi_frame
    from_label_pixels, from_label = read_product(MI.with_name(MI.name + ".lbl"))
    assert np.array_equal(pixels, from_label_pixels)
    assert from_label.path == str(MI) and from_label.label_path.endswith(".img.lbl")
    assert from_label.label_sha256 is not None
    same = {"rover", "sol", "sclk", "camera", "sequence_id", "filter", "camera_model", "sha256"}
    assert from_label.model_dump(include=same) == attached.model_dump(include=same)


def test_detached_label_is_found_beside_the_data_in_any_case(tmp_path, mi_frame):
    pixels, _record = mi_frame
    data = tmp_path / "1M581290805ILFD2FCP2907M2M1.IMG"
    body = MI.read_bytes()[20 * 2048 :]  # pixels only: no attached label
    data.write_bytes(b"\0" * (20 * 2048) + body)  # ^IMAGE = 21 still points at the pixels
    shutil.copyfile(MI.with_name(MI.name + ".lbl"), tmp_path / "1m581290805ilfd2fcp2907m2m1.LBL")
    label_path, _data_path, attached = find_label(data)
    assert label_path.name == "1m581290805ilfd2fcp2907m2m1.LBL" and not attached
    got, record = read_product(data)
    assert np.array_equal(got, pixels) and record.path == str(data)


def test_read_image_takes_pds_products_for_register_and_merge(mi_frame):
    image = read_image(MI)
    assert image.shape == (1024, 1024) and image.dtype == np.float32
    assert np.array_equal(image, mi_frame[0])


def test_labels_only_skips_the_pixels_but_hashes_the_file(mi_frame):
    pixels, record = read_product(MI, labels_only=True)
    assert pixels is None
    assert record.sha256 == mi_frame[1].sha256
    assert record.lines == 1024


# --- the other real cameras -------------------------------------------------------------------
@pytest.mark.parametrize(
    ("path", "camera", "model_type", "sol", "filter_name", "shape"),
    [
        (PANCAM, "PANCAM_LEFT", "CAHVOR", 5105, "PANCAM_L2_753NM", (1024, 1024)),
        (NAVCAM, "NAVCAM_LEFT", "CAHV", 5086, "NONE", (1024, 1024)),
        (HAZCAM, "FRONT_HAZCAM_RIGHT", "CAHVORE", 5104, "NONE", (512, 512)),
    ],
)
def test_pancam_navcam_and_hazcam_labels_and_models_parse(
    path, camera, model_type, sol, filter_name, shape
):
    pixels, record = read_product(path)
    assert pixels.shape == shape and 0 <= pixels.min() and pixels.max() <= 4095
    assert (record.camera, record.camera_model.type) == (camera, model_type)
    assert (record.rover, record.sol, record.filter) == ("opportunity", sol, filter_name)
    assert record.dust_cover is None
    assert record.conflicts == [] and record.warnings == []
    if model_type == "CAHVORE":
        assert (record.camera_model.T, record.camera_model.P) == (3, 0.37)
        assert record.camera_model.E == [0.001158, 0.001904, 0.000674]


@pytest.mark.parametrize("path", REAL_FRAMES + [CROPPED_OPPORTUNITY, CROPPED_SPIRIT])
def test_the_label_subset_parses_exactly_like_the_full_label(path):
    text = pds.read_label_text(path)
    full = parse_label(text)
    subset = parse_label(text, full=False)
    assert set(subset.keys()) <= set(full.keys())
    for key, value in subset.items():
        if hasattr(value, "items"):
            for inner, inner_value in value.items():
                assert full[key][inner] == inner_value, (key, inner)
        else:
            assert full[key] == value, key
    assert {"^IMAGE", "PRODUCT_ID", "IMAGE", "GEOMETRIC_CAMERA_MODEL"} <= set(subset.keys())


def test_read_label_gives_every_key():
    label = read_label(MI)
    assert label["COMPRESSION_PARMS"]["INST_CMPRS_RATIO"] == pytest.approx(17.205)
    assert label["IMAGE"]["SAMPLE_BIT_MASK"] == 4095  # 2#0000111111111111#


# --- the damaged ISIS products ----------------------------------------------------------------
@pytest.mark.parametrize("path", [CROPPED_OPPORTUNITY, CROPPED_SPIRIT])
def test_cropped_isis_products_name_the_file_and_the_problem(path):
    with pytest.raises(BadInputError) as err:
        read_product(path)
    message = str(err.value)
    assert path.name in message
    assert "lies inside the label" in message and "truncated or cropped" in message


def test_cropped_isis_products_give_label_only_records():
    _none, opportunity = read_product(CROPPED_OPPORTUNITY, labels_only=True)
    assert (opportunity.rover, opportunity.sol, opportunity.sequence_id) == (
        "opportunity", 691, "p2977")
    assert opportunity.exposure == pytest.approx(153.6)
    assert opportunity.camera_model.H == [192.202, -2409.32, 231.39]
    assert opportunity.filename.suffix == "_cropped" and opportunity.conflicts == []
    assert len(opportunity.data_problems) == 2
    _none, spirit = read_product(CROPPED_SPIRIT, labels_only=True)
    assert (spirit.rover, spirit.sol, spirit.site, spirit.position) == ("spirit", 710, 121, 0)
    assert spirit.sclk == pytest.approx(189392700.246)


# --- written products -------------------------------------------------------------------------
def _pixels(size: int = 32, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 4096, (size, size)).astype(np.uint16)


def _write(path: Path, **kw) -> Path:
    defaults = dict(
        rover="opportunity", sclk=SCLK, sequence_id="p2907", site=210, position=292,
        camera_model=mi_like_camera_model([0.9, -0.1, 0.2], size=32,
                                          reference_index=[210, 292, 0, 0, 0]),
        idd_joint_angles=[0.1, -0.2, 1.7, 3.1, -1.5],
    )
    defaults.update(kw)
    return write_product(path, defaults.pop("pixels", _pixels()), **defaults)


def test_written_product_reads_back_exactly(tmp_path):
    pixels = _pixels()
    path = _write(tmp_path / "1M581290805EFFD2FCP2907M2M1.IMG", pixels=pixels)
    got, record = read_product(path)
    assert np.array_equal(got, pixels.astype(np.float32))
    assert (record.rover, record.sol, record.sequence_id, record.product_type) == (
        "opportunity", 5104, "p2907", "EFF")
    assert record.idd_joint_angles == pytest.approx([0.1, -0.2, 1.7, 3.1, -1.5])
    assert record.camera_model.type == "CAHVOR"
    assert record.conflicts == [] and record.warnings == []


def test_written_label_is_real_pds3(tmp_path):
    path = _write(tmp_path / "1M581290805EFFD2FCP2907M2M1.IMG")
    label = pvl.load(path)  # pvl's own defaults, not mitk's parser
    blob = path.read_bytes()
    assert label["PDS_VERSION_ID"] == "PDS3"
    assert len(blob) == label["FILE_RECORDS"] * label["RECORD_BYTES"]
    assert label["^IMAGE"] == label["LABEL_RECORDS"] + 1
    assert b"GROUP = GEOMETRIC_CAMERA_MODEL" in blob and b"OBJECT = IMAGE\r\n" in blob
    assert label["INSTRUMENT_HOST_NAME"] == "MARS EXPLORATION ROVER 1"
    assert b'"MARS EXPLORATION ROVER 1"' in blob  # text in double quotes, as PDS3 wants


@pytest.mark.parametrize("label_name", ["X.LBL", "x.img.lbl", "X.IMG.LBL"])
def test_written_detached_products_read_back(tmp_path, label_name):
    pixels = _pixels()
    data = tmp_path / "X.IMG"
    _write(data, pixels=pixels, detached=True, label_path=tmp_path / label_name)
    assert data.stat().st_size == pixels.size * 2  # pixels only
    for given in (data, tmp_path / label_name):
        got, record = read_product(given)
        assert np.array_equal(got, pixels) and record.path == str(data)


@pytest.mark.parametrize("sample_type", ["IEEE_REAL", "PC_REAL"])
def test_float_rdr_products_read_as_float_dn(tmp_path, sample_type):
    pixels = np.random.default_rng(1).normal(1000, 200, (32, 32)).astype(np.float32)
    path = _write(tmp_path / "f.IMG", pixels=pixels, sample_type=sample_type, product_type="RAD")
    got, record = read_product(path)
    assert np.array_equal(got, pixels) and record.sample_bits == 32


@pytest.mark.parametrize("sample_type", ["LSB_INTEGER", "MSB_UNSIGNED_INTEGER"])
def test_integer_byte_orders(tmp_path, sample_type):
    pixels = _pixels()
    got, _record = read_product(_write(tmp_path / "i.IMG", pixels=pixels, sample_type=sample_type))
    assert np.array_equal(got, pixels)


def test_line_prefix_bytes_are_skipped(tmp_path):
    stored = np.random.default_rng(2).integers(0, 4096, (32, 34)).astype(np.uint16)
    path = _write(tmp_path / "p.IMG", pixels=stored,
                  image_extra={"LINE_SAMPLES": 32, "LINE_PREFIX_BYTES": 4})
    got, record = read_product(path)
    assert record.samples == 32 and np.array_equal(got, stored[:, 2:])


def test_start_time_is_read_from_plain_and_quoted_labels(mi_frame):
    assert mi_frame[1].start_time.isoformat().startswith("2018-06-03T09:42:50.162")
    _none, isis = read_product(CROPPED_OPPORTUNITY, labels_only=True)
    assert isis.start_time.isoformat().startswith("2006-01-03T02:59:18.555")


def test_sol_comes_from_the_clock_when_the_label_has_none(tmp_path):
    _px, record = read_product(_write(tmp_path / "a.IMG", planet_day_number=False))
    assert (record.sol, record.sol_source) == (5104, "sclk")


def test_sol_disagreeing_with_the_clock_is_a_warning(tmp_path):
    _px, record = read_product(_write(tmp_path / "a.IMG", sol=5000))
    assert record.sol == 5000
    assert record.warnings == ["PLANET_DAY_NUMBER 5000 but the SCLK gives sol 5104"]


def test_file_name_disagreeing_with_the_label_is_reported(tmp_path):
    path = _write(tmp_path / "1M581290999EFFD2FCP2907M2M1.IMG")  # name SCLK != label SCLK
    _px, record = read_product(path)
    assert any("SCLK 581290999" in c and "581290805" in c for c in record.conflicts)


def test_missing_camera_model_is_a_warning(tmp_path):
    _px, record = read_product(_write(tmp_path / "a.IMG", camera_model=None))
    assert record.camera_model is None
    assert record.warnings == ["no camera model (GEOMETRIC_CAMERA_MODEL) in the label"]


# --- bad input --------------------------------------------------------------------------------
def _problem(path: Path) -> str:
    with pytest.raises(BadInputError) as err:
        read_product(path)
    assert str(path) in str(err.value)
    return err.value.problem


def test_truncated_image_data(tmp_path):
    path = _write(tmp_path / "t.IMG")
    path.write_bytes(path.read_bytes()[:-100])
    assert "truncated: the image needs bytes" in _problem(path)
    _none, record = read_product(path, labels_only=True)
    assert "100 missing" in record.data_problems[0]


def test_label_pointing_past_the_end(tmp_path):
    path = _write(tmp_path / "p.IMG", extra={"^IMAGE": 5000})
    assert "points past the end of the file" in _problem(path)


def test_wrong_sample_bits(tmp_path):
    path = _write(tmp_path / "b.IMG", image_extra={"SAMPLE_BITS": 12})
    assert "SAMPLE_BITS 12 is impossible for MSB_INTEGER" in _problem(path)


def test_unknown_sample_type(tmp_path):
    path = _write(tmp_path / "b.IMG", image_extra={"SAMPLE_TYPE": "VAX_REAL"})
    assert "unsupported SAMPLE_TYPE 'VAX_REAL'" in _problem(path)


def test_pixels_outside_the_bit_mask_are_corrupt(tmp_path):
    pixels = _pixels()
    pixels[3, 4] = 49085  # as UTF-8 replacement bytes EF BF BD leave in a 16-bit word
    path = _write(tmp_path / "c.IMG", pixels=pixels)
    assert "1 of 1024 pixels lie outside 0..4095" in _problem(path)


def test_not_a_mer_product(tmp_path):
    path = _write(tmp_path / "o.IMG", extra={"INSTRUMENT_HOST_ID": "MRO"})
    assert "not a MER product: INSTRUMENT_HOST_ID 'MRO'" in _problem(path)


def test_unknown_instrument(tmp_path):
    path = _write(tmp_path / "u.IMG", extra={"INSTRUMENT_ID": "CHEMCAM"})
    assert "unknown camera: INSTRUMENT_ID 'CHEMCAM'" in _problem(path)


def test_file_without_any_label(tmp_path):
    path = tmp_path / "noise.IMG"
    path.write_bytes(np.random.default_rng(0).bytes(5000))
    assert "no PDS3 label: neither attached" in _problem(path)
    vicar = tmp_path / "vicar.IMG"
    vicar.write_bytes(b"LBLSIZE=1024   FORMAT='HALF'" + b" " * 2000)
    assert "a VICAR file without PDS3 label" in _problem(vicar)


def test_overwritten_label_bytes(tmp_path):
    path = _write(tmp_path / "g.IMG")
    blob = bytearray(path.read_bytes())
    blob[300:310] = b"\x00\x01\x02\x03\x04\x05\x06\x07\x08\x0e"
    path.write_bytes(bytes(blob))
    assert "label corrupt: binary byte 0x00 at offset 300" in _problem(path)


def test_label_without_end(tmp_path):
    path = tmp_path / "e.IMG"
    path.write_bytes(b"PDS_VERSION_ID = PDS3\r\nRECORD_BYTES = 10\r\n")
    assert "no END statement" in _problem(path)


def test_label_that_is_not_pvl(tmp_path):
    path = tmp_path / "s.IMG"
    path.write_bytes(b"PDS_VERSION_ID = PDS3\r\nGROUP = X\r\nA = (1, 2\r\nEND\r\n")
    assert "label is not valid PDS3/ODL" in _problem(path)


def test_detached_label_whose_data_file_is_missing(tmp_path):
    data = _write(tmp_path / "D.IMG", detached=True)
    data.unlink()
    expected = r"D.LBL: data file 'D.IMG' named by the label's \^IMAGE not found"
    with pytest.raises(BadInputError, match=expected):
        read_product(tmp_path / "D.LBL")


def test_missing_file():
    with pytest.raises(BadInputError, match="no such file"):
        read_product(DATA / "nothing.IMG")
