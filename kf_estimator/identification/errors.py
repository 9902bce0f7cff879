"""Errors raised by the identification methods."""
from __future__ import annotations


class IdentificationError(ValueError):
    """Identification cannot run on the given data / settings (the message says why and what to change)."""
