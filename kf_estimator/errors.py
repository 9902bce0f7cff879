"""The one root of every user-facing error of kf_estimator.

Every error a user can act on (a bad file, parameter, channel, model or option) derives from
:class:`KfEstimatorError`. The command-line tools and the nodes catch only this class and print
its message as one line; any other exception is a bug and keeps its traceback.
"""
from __future__ import annotations


class KfEstimatorError(ValueError):
    """A problem with what the user gave (file, parameter, data, option), not a bug.

    The message names the key or file, the expected shape or type, and what was found.
    It derives from :class:`ValueError` so that callers of the library that catch
    ``ValueError`` keep working.
    """
