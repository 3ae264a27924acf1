"""Exceptions shared by every mitk_ops module.

``BadInputError`` is the one users see: it names the file (when there is one) and the
problem in a single line, and the CLI turns it into exit status 2.
"""

from __future__ import annotations

from pathlib import Path


class MitkError(Exception):
    """Base class of every error raised by mitk."""


class BadInputError(MitkError, ValueError):
    """An input file or array is unusable.

    Parameters
    ----------
    problem : str
        What is wrong, in words a user can act on.
    path : str or Path, optional
        The offending file; included first in the message.
    """

    def __init__(self, problem: str, path: str | Path | None = None):
        self.problem = problem
        self.path = None if path is None else str(path)
        super().__init__(f"{self.path}: {problem}" if self.path else problem)


class RegistrationError(BadInputError):
    """Registration of an image to the reference failed (no overlap, no texture, diverged).

    A subclass of `BadInputError`: for the user, images that cannot be registered are bad input.
    """
