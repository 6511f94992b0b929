"""drrreg's exception types: what went wrong, so callers branch on the type, not the text.

Every error drrreg raises for bad input or an impossible request derives from
`DrrregError`; the command line turns each into ``drrreg: error: ...`` and
exit status 2.  Messages name the file and key at fault and say what to fix.

``InputError``
    A file or argument is malformed or out of range (a ``ValueError`` too).
``GeometryError``
    The geometry cannot be rendered or projected, e.g. the bone lies at or
    behind an X-ray source (a ``ValueError`` too).
``OutputError``
    An output cannot be written safely (an ``OSError`` too).
"""

from __future__ import annotations

__all__ = ["DrrregError", "GeometryError", "InputError", "OutputError"]


class DrrregError(Exception):
    """Base class of drrreg's errors."""


class InputError(DrrregError, ValueError):
    """A file, key or argument is malformed or out of range."""


class GeometryError(DrrregError, ValueError):
    """The geometry cannot be rendered or projected (e.g. bone behind the X-ray source)."""


class OutputError(DrrregError, OSError):
    """An output file cannot be written safely."""
