"""Where a stack's products live: ``<store>/<rover>/sol<NNNN>/<stack_id>/`` (docs/design.md).

Every component is validated, so a path built here can never leave the store root; the browser
relies on that when it maps URLs to files.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from mitk_ops.errors import BadInputError

__all__ = [
    "ROVERS",
    "CATALOG_FILENAME",
    "QUARANTINE_DIR",
    "HELD_DIR",
    "REPORTS_DIR",
    "held_dir",
    "held_images",
    "StackPaths",
    "validate_rover",
    "validate_sol",
    "validate_stack_id",
    "sol_dirname",
    "parse_sol_dirname",
    "stored_bytes",
]

ROVERS: tuple[str, ...] = ("spirit", "opportunity", "sim")
CATALOG_FILENAME = "catalog.sqlite"
#: ``<store>/quarantine/``: copies of files set aside, each beside a ``.json`` note of why.
QUARANTINE_DIR = "quarantine"
#: ``<store>/<rover>/sol<NNNN>/_held/``: lone images kept until the rest of their stack
#: arrives (not a valid stack id, so it never collides with a stack's folder).
HELD_DIR = "_held"
#: ``<store>/reports/``: the report of every pipeline run, ``<UTC stamp>-<flow>.json``.
REPORTS_DIR = "reports"

# Letters, digits, '.', '_', '-'; starting with a letter or digit so that no id is hidden
# ('.x'), relative ('..') or taken for an option ('-x') by a shell tool.
_STACK_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
_SOL_DIR = re.compile(r"^sol(\d{4,})$")


def validate_rover(rover: str) -> str:
    """Return `rover` if it is one of `ROVERS`, else raise `BadInputError`."""
    if rover not in ROVERS:
        raise BadInputError(f"unknown rover {rover!r} (expected one of {', '.join(ROVERS)})")
    return rover


def validate_sol(sol: int) -> int:
    """Return `sol` as an int if it is a non-negative integer, else raise `BadInputError`."""
    # bool is an int subclass, and True is no sol.
    if isinstance(sol, bool) or not isinstance(sol, int) or sol < 0:
        raise BadInputError(f"sol must be an integer >= 0, got {sol!r}")
    return int(sol)


def validate_stack_id(stack_id: str) -> str:
    """Return `stack_id` if it is made of safe characters only, else raise `BadInputError`.

    Safe: 1-128 of ``A-Z a-z 0-9 . _ -``, first one a letter or digit, no ``..``.
    """
    if not isinstance(stack_id, str) or not _STACK_ID.match(stack_id) or ".." in stack_id:
        raise BadInputError(
            f"unsafe stack id {stack_id!r} (use 1-128 of A-Z a-z 0-9 . _ -, "
            "starting with a letter or digit)"
        )
    return stack_id


def held_dir(root: str | Path, rover: str, sol: int) -> Path:
    """Folder of the images held for `rover`'s `sol` (`HELD_DIR`)."""
    return Path(root) / validate_rover(rover) / sol_dirname(validate_sol(sol)) / HELD_DIR


def held_images(root: str | Path, rover: str, sol: int) -> list[Path]:
    """The data files (``.IMG``) held for `rover`'s `sol` (`HELD_DIR`), by name."""
    folder = held_dir(root, rover, sol)
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.iterdir() if p.suffix.lower() == ".img")


def sol_dirname(sol: int) -> str:
    """Folder name of a sol: ``sol0042`` (at least four digits, zero padded)."""
    return f"sol{validate_sol(sol):04d}"


def parse_sol_dirname(name: str) -> int | None:
    """Inverse of `sol_dirname`: ``"sol0042" -> 42``; None for anything else."""
    match = _SOL_DIR.match(name)
    return int(match.group(1)) if match else None


def stored_bytes(folder: str | Path) -> int:
    """Bytes the files under `folder` take, each stored file once (hard links share one).

    Examples
    --------
    >>> stored_bytes("/no/such/folder")
    0
    """
    seen: set[tuple[int, int]] = set()
    total = 0
    for path in Path(folder).rglob("*"):
        st = path.lstat()
        if path.is_file() and not path.is_symlink() and (st.st_dev, st.st_ino) not in seen:
            seen.add((st.st_dev, st.st_ino))
            total += st.st_size
    return total


@dataclass(frozen=True)
class StackPaths:
    """Paths of one stack's folder in the store.

    Parameters
    ----------
    root : str or Path
        The store root.
    rover : str
        ``spirit``, ``opportunity`` or ``sim``.
    sol : int
        Mission sol, >= 0.
    stack_id : str
        Stable stack id, safe characters only (see `validate_stack_id`).

    Examples
    --------
    >>> p = StackPaths("/data/store", "sim", 7, "abc123")
    >>> p.manifest.as_posix()
    '/data/store/sim/sol0007/abc123/manifest.json'
    """

    root: Path
    rover: str
    sol: int
    stack_id: str

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))
        validate_rover(self.rover)
        validate_sol(self.sol)
        validate_stack_id(self.stack_id)

    @property
    def dir(self) -> Path:
        """The stack's folder."""
        return self.root / self.rover / sol_dirname(self.sol) / self.stack_id

    @property
    def raw(self) -> Path:
        """Copies of the input products."""
        return self.dir / "raw"

    @property
    def registered(self) -> Path:
        """Registered images ``registered_<i>.tif`` and the registration record."""
        return self.dir / "registered"

    @property
    def parallax(self) -> Path:
        """De-parallaxed images ``deparallaxed_<i>.tif``, ``parallax_magnitude.tif``, maps."""
        return self.dir / "parallax"

    @property
    def merge(self) -> Path:
        """``merged.tif``, ``depth_index.tif``, ``depth_mm.tif``."""
        return self.dir / "merge"

    @property
    def shadow(self) -> Path:
        """Shadow masks and corrected images."""
        return self.dir / "shadow"

    @property
    def stereo(self) -> Path:
        """Stereo products (later issues)."""
        return self.dir / "stereo"

    @property
    def plan(self) -> Path:
        """Planning products: ``compression.json`` and ``compression.png`` (the study of what
        lossy compression does to this stack's merge, made on demand by `flows.plan`)."""
        return self.dir / "plan"

    @property
    def previews(self) -> Path:
        """8-bit browser previews and ``previews.json``."""
        return self.dir / "previews"

    @property
    def versions(self) -> Path:
        """Superseded versions ``v<k>/`` of the stack's products (`store.versions`)."""
        return self.dir / "versions"

    @property
    def manifest(self) -> Path:
        """``manifest.json``: every product of the stack with its provenance."""
        return self.dir / "manifest.json"

    def relative(self, path: str | Path) -> str:
        """Return `path` (absolute, or relative to the store root) as a store-relative POSIX path.

        Raises
        ------
        BadInputError
            If `path` is not inside the store root.
        """
        path = Path(path)
        absolute = path if path.is_absolute() else self.root / path
        try:
            return absolute.relative_to(self.root).as_posix()
        except ValueError:
            raise BadInputError("not inside the store", path) from None
