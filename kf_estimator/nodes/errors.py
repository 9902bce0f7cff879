"""The start-up error of the nodes.

Every error a user can act on when a node starts derives from
:class:`kf_estimator.errors.KfEstimatorError`: :class:`StartupError` (here),
:class:`~kf_estimator.nodes.params.ParameterError`, :class:`~kf_estimator.nodes.messages.MessageTypeError`
and :class:`~kf_estimator.nodes.executor.ExecutorChoiceError`. The runner catches only that root.
"""
from __future__ import annotations

from ..errors import KfEstimatorError


class StartupError(KfEstimatorError):
    """The node cannot start (params file, model file, channels, estimator options); the message
    is one line a user can act on."""
