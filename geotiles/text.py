"""Names and labels a user gives (district names, titles): printable text on one line."""

from __future__ import annotations

import unicodedata

from .errors import InvalidParameter

#: The longest name or label accepted, in characters.
MAX_LABEL = 200


def check_label(value: str, what: str = "name") -> str:
    """``value`` if it is printable text of at most :data:`MAX_LABEL` characters on one line, else
    :class:`~geotiles.errors.InvalidParameter`: a control character (a newline, a tab, an escape)
    would break every listing, table and report that prints it."""
    if not isinstance(value, str) or not value.strip():
        raise InvalidParameter(f"{what} must be a non-empty text, got {value!r}")
    bad = [c for c in value if unicodedata.category(c) in ("Cc", "Cf", "Cs", "Zl", "Zp")]
    if bad:
        raise InvalidParameter(f"{what} {value!r} holds a control character ({bad[0]!r}): use printable text")
    if len(value) > MAX_LABEL:
        raise InvalidParameter(f"{what} is {len(value)} characters long: at most {MAX_LABEL}")
    return value
