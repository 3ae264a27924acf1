"""MER product file names and mission clock conventions.

A MER product name has a 27-character stem, e.g. ``1M581290805ILFD2FCP2907M2M1`` (see
`schemas.products.MerFilename` for the character positions; archives use either case).
Site and position are two characters each: ``00``-``99`` are decimal, and from 100 on the
first character is a letter and the second a base-36 digit, so ``A0`` = 100, ``D2`` = 210,
``ZZ`` = 1035.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

from mitk_ops.errors import BadInputError
from schemas.products import MerFilename

STEM_LENGTH = 27

ROVER_DIGITS = {"1": "opportunity", "2": "spirit"}
ROVER_DIGIT_OF = {rover: digit for digit, rover in ROVER_DIGITS.items()}
CAMERA_LETTERS = {
    "M": "MI",
    "P": "PANCAM",
    "N": "NAVCAM",
    "F": "FRONT_HAZCAM",
    "R": "REAR_HAZCAM",
    "E": "EDL",  # descent camera
}
CAMERA_LETTER_OF = {family: letter for letter, family in CAMERA_LETTERS.items()}

# NAIF MER local solar time kernels (SOURCES.md): sol 1 starts at T1, a sol lasts P seconds.
SOL_EPOCH_SCLK = {"opportunity": 128229003.0, "spirit": 126409039.0}
SOL_LENGTH_S = {"opportunity": 88775.244, "spirit": 88775.245728}

_BASE36 = "0123456789ABCDEFGHIJKLMNOPQRSTUVWXYZ"
_SITE_MAX = 100 + 26 * 36 - 1  # "ZZ"
_STEM_RE = re.compile(r"^[0-9A-Za-z]{27}(?=$|[_.\-])")


def decode_site(code: str) -> int:
    """Decode a 2-character MER site or position code.

    Parameters
    ----------
    code : str
        ``00``-``99``, or a letter followed by a base-36 digit (``A0`` = 100 ... ``ZZ`` = 1035).

    Returns
    -------
    value : int

    Raises
    ------
    ValueError
        Not a valid code (e.g. a digit followed by a letter).
    """
    code = code.upper()
    if len(code) != 2 or any(ch not in _BASE36 for ch in code):
        raise ValueError(f"site/position code {code!r} is not 2 characters of 0-9, A-Z")
    if code.isdigit():
        return int(code)
    if not code[0].isalpha():
        raise ValueError(f"site/position code {code!r}: a digit cannot be followed by a letter")
    return 100 + (ord(code[0]) - ord("A")) * 36 + _BASE36.index(code[1])


def encode_site(value: int) -> str:
    """Encode a site or position index (0 .. 1035) as its 2-character MER code."""
    if not 0 <= value <= _SITE_MAX:
        raise ValueError(f"site/position {value} outside 0..{_SITE_MAX}")
    if value < 100:
        return f"{value:02d}"
    high, low = divmod(value - 100, 36)
    return chr(ord("A") + high) + _BASE36[low]


def sol_from_sclk(sclk: float, rover: str) -> int:
    """Mission sol of a spacecraft clock time: ``floor((sclk - T1) / P) + 1``.

    Parameters
    ----------
    sclk : float
        Spacecraft clock (SPACECRAFT_CLOCK_START_COUNT), s.
    rover : {'opportunity', 'spirit'}

    Returns
    -------
    sol : int

    Examples
    --------
    >>> sol_from_sclk(581279073.0, "opportunity")
    5104
    """
    if rover not in SOL_EPOCH_SCLK:
        raise ValueError(f"no sol clock for rover {rover!r}")
    return math.floor((sclk - SOL_EPOCH_SCLK[rover]) / SOL_LENGTH_S[rover]) + 1


def sclk_in_sol(rover: str, sol: int, seconds: float) -> float:
    """The spacecraft clock time `seconds` into mission sol `sol` (inverse of `sol_from_sclk`).

    Examples
    --------
    >>> sol_from_sclk(sclk_in_sol("opportunity", 5104, 3600.0), "opportunity")
    5104
    """
    if rover not in SOL_EPOCH_SCLK:
        raise ValueError(f"no sol clock for rover {rover!r}")
    return SOL_EPOCH_SCLK[rover] + (sol - 1) * SOL_LENGTH_S[rover] + seconds


def looks_like_mer_name(name: str | Path) -> bool:
    """True if the file name starts with 27 letters/digits followed by the end, ``_`` or ``.``.

    A cheap test that says nothing about the fields; use `parse_filename` for those.
    """
    return _STEM_RE.match(Path(name).name) is not None


def parse_filename(name: str | Path) -> MerFilename:
    """Parse the 27-character stem of a MER product file name.

    Parameters
    ----------
    name : str or Path
        A file name or path such as ``1m581290805ilfd2fcp2907m2m1.img`` or
        ``1M189529263EFF64KCP2977M2F1_cropped.IMG``; anything after the 27 characters up to
        the extension is kept as `suffix`. Either case.

    Returns
    -------
    fields : MerFilename

    Raises
    ------
    BadInputError
        Not a MER name, naming the first field that is wrong (e.g. unknown camera letter).

    Examples
    --------
    >>> parsed = parse_filename("1M581279073EFF1234P2901M2M1.IMG")
    >>> parsed.rover, parsed.camera, parsed.sclk, parsed.site, parsed.sequence_id
    ('opportunity', 'MI', 581279073, 12, 'p2901')
    """
    base = Path(name).name
    match = _STEM_RE.match(base)
    if match is None:
        raise BadInputError(
            f"not a MER product name: expected {STEM_LENGTH} letters/digits, got {base!r}"
        )
    stem = base[:STEM_LENGTH]
    rest = base[STEM_LENGTH:]
    suffix = rest.split(".", 1)[0] if not rest.startswith(".") else ""
    up = stem.upper()

    def bad(problem: str) -> BadInputError:
        return BadInputError(f"not a valid MER product name ({problem})", name)

    if up[0] not in ROVER_DIGITS:
        raise bad(f"unknown rover digit {up[0]!r}, expected 1 (Opportunity) or 2 (Spirit)")
    if up[1] not in CAMERA_LETTERS:
        raise bad(f"unknown camera letter {up[1]!r}, expected one of {', '.join(CAMERA_LETTERS)}")
    if not up[2:11].isdigit():
        raise bad(f"SCLK field {stem[2:11]!r} is not 9 digits")
    if not up[11:14].isalpha():
        raise bad(f"product type {stem[11:14]!r} is not 3 letters")
    try:
        site = decode_site(up[14:16])
        position = decode_site(up[16:18])
    except ValueError as exc:
        raise bad(str(exc)) from None
    if not (up[18].isalpha() and up[19:23].isdigit()):
        raise bad(f"sequence {stem[18:23]!r} is not a letter and 4 digits")
    return MerFilename(
        stem=stem,
        suffix=suffix,
        rover=ROVER_DIGITS[up[0]],
        camera_letter=up[1],
        camera=CAMERA_LETTERS[up[1]],
        sclk=int(up[2:11]),
        product_type=up[11:14],
        site_code=up[14:16],
        site=site,
        position_code=up[16:18],
        position=position,
        sequence_id=up[18:23].lower(),
        eye=up[23],
        filter=up[24],
        producer=up[25],
        version=up[26],
    )


def format_filename(
    *,
    rover: str,
    camera: str,
    sclk: float,
    product_type: str = "EFF",
    site: int = 0,
    position: int = 0,
    sequence_id: str = "p2900",
    eye: str = "M",
    filter: str = "2",
    producer: str = "M",
    version: str = "1",
    upper: bool = True,
) -> str:
    """Build a 27-character MER product stem (no extension) from its fields.

    Parameters
    ----------
    rover : {'opportunity', 'spirit'}
    camera : str
        Camera family (``MI``, ``PANCAM``, ...) or its letter (``M``, ``P``, ...).
    sclk : float
        Spacecraft clock, s (the whole seconds are used).
    upper : bool
        Upper case as PDS archives write it; False for the lower-case form.

    Returns
    -------
    stem : str

    Examples
    --------
    >>> name = format_filename(rover="opportunity", camera="MI", sclk=581279073.0, site=12,
    ...                        position=34, sequence_id="p2901")
    >>> name
    '1M581279073EFF1234P2901M2M1'
    """
    letter = CAMERA_LETTER_OF.get(camera.upper(), camera.upper())
    if letter not in CAMERA_LETTERS:
        raise ValueError(f"unknown camera {camera!r}")
    if rover not in ROVER_DIGIT_OF:
        raise ValueError(f"MER names exist only for spirit and opportunity, not {rover!r}")
    if len(product_type) != 3 or len(sequence_id) != 5:
        raise ValueError("product_type has 3 characters and sequence_id 5")
    stem = (
        f"{ROVER_DIGIT_OF[rover]}{letter}{int(sclk):09d}{product_type}"
        f"{encode_site(site)}{encode_site(position)}{sequence_id}{eye}{filter}{producer}{version}"
    )
    return stem.upper() if upper else stem.lower()
