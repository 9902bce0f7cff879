"""The validation step of ``identify``: fits, residual tests, coherence and stability of the model."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..data.dataset import IOData
from ..model.statespace import StateSpaceModel
from . import metrics
from .errors import IdentificationError
from .identify_data import Records
from .identify_options import IdentifyOptions, Progress
from .result import IdentResult
from .validation import (
    Coherence,
    Comparison,
    ResidualAnalysis,
    Stability,
    coherence,
    compare,
    merge_comparisons,
    resid,
    stability,
)


@dataclass
class Validation:
    """The validation of a model: MATLAB ``compare`` fits on the estimation (``ce``) and validation
    (``cv``) data at horizon ``k`` samples, residual tests (``re``, ``rv``), the estimation data's
    coherence, stability, FPE and the per-output MSE of the estimation residuals."""

    k: int
    ce: Comparison
    cv: Comparison | None
    re: ResidualAnalysis
    rv: ResidualAnalysis | None
    coh: Coherence | None
    stab: Stability
    fpe: float
    mse: list[float]


def _fpe_mse(result: IdentResult, est: IOData) -> tuple[float, list[float]]:
    e = result.residuals
    if e is None:
        raise IdentificationError("the identification result has no residuals")
    e = np.asarray(e, dtype=float).reshape(len(e), -1)
    fpe = result.model.provenance.get("fpe")
    if fpe is None:
        fpe = metrics.fpe(e, len(result.theta) if result.theta is not None else 0)
    return float(fpe), np.mean(e ** 2, axis=0).tolist()


def validate(model: StateSpaceModel, result: IdentResult, rec: Records, opts: IdentifyOptions,
             say: Progress) -> Validation:
    """Fits, residual tests, coherence and stability of ``model`` on the records."""
    est, val = rec.est, rec.val
    k = int(opts.k_step)
    say("validating (simulation, 1-step and k-step prediction)")
    ce = merge_comparisons([compare(model, d, k=k) for d in rec.experiments])
    cv = compare(model, val, k=k) if val is not None else None
    re_ = resid(model, est, max_lag=opts.max_lag, e=result.residuals if result.residuals is not None
                and len(result.residuals) == est.N else None)
    rv = resid(model, val, max_lag=opts.max_lag) if val is not None else None
    coh = coherence(est) if est.m else None
    stab = stability(model)
    fpe, mse = _fpe_mse(result, est)
    return Validation(k=k, ce=ce, cv=cv, re=re_, rv=rv, coh=coh, stab=stab, fpe=fpe, mse=mse)
