"""The one way an error message shows a value the user gave: a bounded repr.

A file or option can hold a huge value (a long string, a 10^6-entry list, deep nesting);
formatting it whole into a one-line message would cost memory and time and hide the point of
the message. :mod:`reprlib` bounds the work (items per container, nesting levels, string
length), and the result is cut to :data:`FOUND_LIMIT` characters.
"""
from __future__ import annotations

import reprlib
from typing import Any

#: characters of a found value's repr shown in an error message
FOUND_LIMIT = 80

_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxstring, _REPR.maxother, _REPR.maxlong = 3, FOUND_LIMIT, FOUND_LIMIT, 40
_REPR.maxtuple = _REPR.maxlist = _REPR.maxarray = _REPR.maxset = _REPR.maxfrozenset = _REPR.maxdeque = 8
_REPR.maxdict = 6


def found_repr(value: Any, limit: int = FOUND_LIMIT) -> str:
    """A repr of ``value`` of at most about ``limit`` characters (``...`` marks a cut).

    Its cost is bounded whatever the size of ``value``.
    """
    try:
        text = _REPR.repr(value)
    except ValueError:   # an int beyond Python's digit limit for str()
        text = f"<{type(value).__name__} holding an integer too large to show>"
    return text if len(text) <= limit else text[:limit - 3] + "..."
