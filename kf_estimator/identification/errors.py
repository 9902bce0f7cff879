"""Errors raised by the identification methods."""
from __future__ import annotations

from ..errors import KfEstimatorError


class IdentificationError(KfEstimatorError):
    """Identification cannot run on the given data / settings (the message says why and what to change)."""
