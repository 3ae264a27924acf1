"""MER product names: the 27-character stem, base-36 site codes, sols from the clock."""

from __future__ import annotations

import pytest

from mitk_ops.errors import BadInputError
from mitk_ops.names import (
    decode_site,
    encode_site,
    format_filename,
    looks_like_mer_name,
    parse_filename,
    sol_from_sclk,
)


def test_real_mi_name_gives_every_field():
    name = parse_filename("tests/data/mer/1m581290805ilfd2fcp2907m2m1.img")
    assert name.rover == "opportunity"
    assert (name.camera_letter, name.camera) == ("M", "MI")
    assert name.sclk == 581290805
    assert name.product_type == "ILF"
    assert (name.site_code, name.site) == ("D2", 210)
    assert (name.position_code, name.position) == ("FC", 292)
    assert name.sequence_id == "p2907"
    assert (name.eye, name.filter, name.producer, name.version) == ("M", "2", "M", "1")
    assert name.product_id == "1M581290805ILFD2FCP2907M2M1"
    assert name.suffix == ""


def test_upper_and_lower_case_names_are_the_same_product():
    lower = parse_filename("1n579700548ffld2fcp1981l0m1.img")
    upper = parse_filename("1N579700548FFLD2FCP1981L0M1.IMG")
    assert lower.model_dump(exclude={"stem"}) == upper.model_dump(exclude={"stem"})
    assert (lower.camera, lower.eye, lower.filter) == ("NAVCAM", "L", "0")


def test_isis_cropped_names_keep_their_suffix():
    spirit = parse_filename("2M189392700EFFAL00P2977M2F1_cropped.IMG")
    assert spirit.rover == "spirit"
    assert (spirit.site, spirit.position) == (121, 0)  # AL, 00
    assert spirit.suffix == "_cropped"
    opportunity = parse_filename("1M189529263EFF64KCP2977M2F1_cropped.IMG")
    assert (opportunity.site, opportunity.position) == (64, 472)  # 64, KC


def test_hazcam_and_pancam_names():
    hazcam = parse_filename("1f581291004ednd2fcp1121r0m1.img")
    assert (hazcam.camera, hazcam.eye, hazcam.product_type) == ("FRONT_HAZCAM", "R", "EDN")
    pancam = parse_filename("1p581379812rsdd2fcp2398l2m1.img")
    assert (pancam.camera, pancam.eye, pancam.filter) == ("PANCAM", "L", "2")


@pytest.mark.parametrize(
    ("code", "value"),
    [("00", 0), ("07", 7), ("99", 99), ("A0", 100), ("AL", 121), ("D2", 210), ("FC", 292),
     ("KC", 472), ("ZZ", 1035)],
)
def test_site_codes_are_decimal_then_letter_and_base36(code, value):
    assert decode_site(code) == value
    assert decode_site(code.lower()) == value
    assert encode_site(value) == code


def test_every_site_code_round_trips():
    assert [decode_site(encode_site(v)) for v in range(1036)] == list(range(1036))


def test_a_digit_followed_by_a_letter_is_not_a_site_code():
    with pytest.raises(ValueError, match="digit cannot be followed by a letter"):
        decode_site("1A")


def test_unknown_camera_letter_is_named():
    with pytest.raises(BadInputError, match="unknown camera letter 'X'") as err:
        parse_filename("1X581290805ILFD2FCP2907M2M1.IMG")
    assert "1X581290805ILFD2FCP2907M2M1.IMG" in str(err.value)


@pytest.mark.parametrize(
    ("name", "problem"),
    [
        ("3M581290805ILFD2FCP2907M2M1.IMG", "rover digit '3'"),
        ("1M58129080XILFD2FCP2907M2M1.IMG", "SCLK field"),
        ("1M581290805IL1D2FCP2907M2M1.IMG", "product type"),
        ("1M581290805ILF1AFCP2907M2M1.IMG", "site/position"),
        ("1M581290805ILFD2FC22907M2M1.IMG", "sequence"),
    ],
)
def test_bad_fields_are_reported(name, problem):
    with pytest.raises(BadInputError, match=problem):
        parse_filename(name)


def test_names_that_are_not_mer_names():
    assert not looks_like_mer_name("mosaic_0001.IMG")
    assert not looks_like_mer_name("1M581290805ILFD2FCP2907M2M1X.IMG")  # 28 characters
    with pytest.raises(BadInputError, match="not a MER product name"):
        parse_filename("mosaic_0001.IMG")


@pytest.mark.parametrize(
    ("sclk", "rover", "sol"),
    [
        (581290805.246, "opportunity", 5104),  # the real MI frame's PLANET_DAY_NUMBER
        (581379812.871, "opportunity", 5105),
        (579700548.371, "opportunity", 5086),
        (189529263.621, "opportunity", 691),
        (189392700.246, "spirit", 710),
    ],
)
def test_sol_from_sclk_matches_the_real_labels(sclk, rover, sol):
    assert sol_from_sclk(sclk, rover) == sol


def test_sol_one_starts_at_the_clock_epoch():
    assert sol_from_sclk(128229003.0, "opportunity") == 1
    assert sol_from_sclk(128229002.9, "opportunity") == 0
    assert sol_from_sclk(126409039.0 + 88775.245728, "spirit") == 2


def test_format_filename_round_trips_through_parse():
    stem = format_filename(
        rover="spirit", camera="MI", sclk=189392700.246, product_type="EFF", site=121,
        position=0, sequence_id="p2977", eye="M", filter="2", producer="F", version="1",
    )
    assert stem == "2M189392700EFFAL00P2977M2F1"
    assert parse_filename(stem + ".IMG").product_id == stem
    assert format_filename(rover="opportunity", camera="N", sclk=1, upper=False).islower()
