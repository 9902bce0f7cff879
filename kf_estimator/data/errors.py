"""The error every data reader and preprocessing step raises for bad user data."""
from __future__ import annotations

from ..errors import KfEstimatorError


class DataError(KfEstimatorError):
    """A data file, topic, column or record that cannot be used as given.

    The message names the thing (file, topic, column, rows) and what exists instead, so
    that the ``identify`` command can print it as one line.
    """
